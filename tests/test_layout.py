"""The source tree's rules (docs/ARCHITECTURE.md §2), checked by scanning the sources with ``ast`` (nothing under test
is imported, except in the last test, which imports a config module in a fresh interpreter).

* the library (gem3d_jax/, envs/) never imports experiments/;
* no import cycle between modules (module-level imports);
* no file over 450 lines in gem3d_jax/ or envs/;
* one definition each of the quaternion helpers (gem3d_jax/geometry/quaternion.py), of the bounds conversion
  (gem3d_jax/geometry/bounds.py), of TrainState and of PSNR / SSIM (gem3d_jax/metrics.py);
* the splatting package depends on gem3d_jax.geometry only, its kernels never import the dispatcher, and library
  code keeps no global state;
* every document the code cites is in docs/, with the cited section; no machine-local paths.
"""

from __future__ import annotations

import ast
import functools
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("gem3d_jax", "envs")
MAX_LINES = 450
QUATERNION_MODULE = "gem3d_jax/geometry/quaternion.py"
BOUNDS_MODULE = "gem3d_jax/geometry/bounds.py"
METRICS_MODULE = "gem3d_jax/metrics.py"

def _files(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts)


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


@functools.lru_cache(maxsize=None)
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _split(violations: list[tuple[str, str]]) -> list[str]:
    """The violations as 'path: message' lines."""
    return [f"{p}: {m}" for p, m in violations]


def _imported_modules(node: ast.AST) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom) and node.module and not node.level:
        return [node.module]
    return []


# ---------------------------------------------------------------------------------------------- the command line


@functools.lru_cache(maxsize=None)
def _experiments_imports() -> list[str]:
    bad = []
    for f in _files(*LIBRARY):
        for node in ast.walk(_tree(f)):
            for mod in _imported_modules(node):
                if mod == "experiments" or mod.startswith("experiments."):
                    bad.append((_rel(f), f"line {node.lineno} imports {mod}"))
    return _split(bad)


def test_library_never_imports_experiments():
    assert _experiments_imports() == []



# ---------------------------------------------------------------------------------------------- import cycles


def _module_level_imports(tree: ast.Module):
    """Import statements executed when the module is imported (not those inside functions or classes)."""
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                for child in getattr(node, field, []) or []:
                    stack.extend(child.body if isinstance(child, ast.ExceptHandler) else [child])


@functools.lru_cache(maxsize=None)
def _import_graph() -> dict[str, set[str]]:
    files = _files(*LIBRARY, "experiments")
    modules = {_module_name(f): f for f in files}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, f in modules.items():
        for node in _module_level_imports(_tree(f)):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif node.module and not node.level:
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                           for a in node.names]
            graph[name].update(t for t in targets if t in modules and t != name)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, out = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_between_modules():
    graph = _import_graph()
    assert len(graph) > 50 and "gem3d_jax.geometry.quaternion" in graph["envs.world"]  # the scan sees imports
    assert _cycles(graph) == []


def test_splat_depends_on_geometry_only_and_kernels_not_on_the_dispatcher():
    """Any import, module level or not: splat/ imports gem3d_jax.geometry and itself only; the raster kernels import
    neither ``api`` (which chooses the backend) nor ``raster`` (which routes to them)."""
    bad = []
    for f in _files("gem3d_jax/splat"):
        for node in ast.walk(_tree(f)):
            for mod in _imported_modules(node):
                project = mod.split(".")[0] in ("gem3d_jax", "envs", "experiments")
                if project and not mod.startswith(("gem3d_jax.geometry", "gem3d_jax.splat")):
                    bad.append(f"{_rel(f)}: imports {mod}")
                names = [a.name for a in node.names] if isinstance(node, ast.ImportFrom) else []
                dispatch = mod in ("gem3d_jax.splat.api", "gem3d_jax.splat.raster") or (
                    mod == "gem3d_jax.splat" and {"api", "raster"} & set(names))
                if f.name in ("tiled.py", "pallas_gpu.py") and dispatch:
                    bad.append(f"{_rel(f)}: a kernel imports the dispatcher ({mod} {names})")
    assert bad == []
    for f in _files("gem3d_jax/geometry"):
        mods = [m for node in ast.walk(_tree(f)) for m in _imported_modules(node)]
        assert [m for m in mods if m.split(".")[0] in ("envs", "experiments")] == [], _rel(f)


def test_library_keeps_no_global_state():
    """No ``global`` statement in gem3d_jax/ or envs/ (e.g. no trace counters for tests)."""
    bad = [f"{_rel(f)}:{n.lineno}" for f in _files(*LIBRARY) for n in ast.walk(_tree(f)) if isinstance(n, ast.Global)]
    assert bad == []


# ---------------------------------------------------------------------------------------------- file sizes


@functools.lru_cache(maxsize=None)
def _long_files() -> list[str]:
    bad = []
    for f in _files(*LIBRARY):
        n = len(f.read_text().splitlines())
        if n > MAX_LINES:
            bad.append((_rel(f), f"{n} lines > {MAX_LINES}"))
    return _split(bad)


def test_no_file_over_450_lines():
    assert _long_files() == []


# ---------------------------------------------------------------------------------------------- one definition


def _defs(files, pattern: str) -> list[tuple[str, str]]:
    rx = re.compile(pattern, re.IGNORECASE)
    return [(_rel(f), n.name) for f in files for n in ast.walk(_tree(f))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and rx.search(n.name)]


@functools.lru_cache(maxsize=None)
def _quaternion_helpers() -> list[str]:
    """Functions named like a quaternion helper (quat, slerp, or a name the quaternion module exports) defined
    anywhere but the quaternion module."""
    exported = set()
    for node in _tree(ROOT / QUATERNION_MODULE).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets):
            exported = set(ast.literal_eval(node.value))
    assert {"quat_multiply", "quat_slerp", "yaw_quat", "top_down_quat", "quat_to_mat"} <= exported
    pattern = "quat|slerp|^(" + "|".join(sorted(exported)) + ")$"
    found = _defs(_files(*LIBRARY), pattern)
    return _split([(p, f"defines {n}") for p, n in found if p != QUATERNION_MODULE])


def test_one_definition_of_each_quaternion_helper():
    assert _quaternion_helpers() == []



def _is_bounds_conversion(node: ast.AST) -> bool:
    """``<bounds>.reshape(2, 3)`` / ``.reshape(-1)`` / ``.ravel()`` / ``.flatten()``, or ``stack([b[:3], b[3:]])``."""
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
        return False
    attr, recv = node.func.attr, ast.unparse(node.func.value)
    args = [ast.unparse(a).replace(" ", "") for a in node.args]
    if "bound" in recv.lower():
        if attr == "reshape" and args in (["2", "3"], ["(2,3)"], ["-1"], ["6"]):
            return True
        if attr in ("ravel", "flatten"):
            return True
    if attr in ("stack", "concatenate") and node.args and isinstance(node.args[0], (ast.List, ast.Tuple)):
        halves = [ast.unparse(e).replace(" ", "") for e in node.args[0].elts]
        return len(halves) == 2 and halves[0].endswith("[:3]") and halves[1].endswith("[3:]")
    return False


@functools.lru_cache(maxsize=None)
def _bounds_conversions() -> list[str]:
    bad = [(_rel(f), f"line {n.lineno}: {ast.unparse(n)}") for f in _files(*LIBRARY) for n in ast.walk(_tree(f))
           if _rel(f) != BOUNDS_MODULE and _is_bounds_conversion(n)]
    return _split(bad)


def test_one_bounds_conversion():
    assert _bounds_conversions() == []
    assert _is_bounds_conversion(ast.parse("np.asarray(cfg.bounds).reshape(2, 3)").body[0].value)  # the rule bites



@functools.lru_cache(maxsize=None)
def _train_states() -> list[str]:
    return [_rel(f) for f in _files(*LIBRARY) for n in ast.walk(_tree(f))
            if isinstance(n, ast.ClassDef) and n.name == "TrainState"]


def test_one_train_state():
    assert len(_train_states()) == 1, _train_states()



def test_psnr_and_ssim_only_in_metrics():
    found = _defs(_files(*LIBRARY), "psnr|ssim")
    assert sorted(n for p, n in found if p == METRICS_MODULE) == ["mean_psnr", "psnr", "ssim"]
    assert [f"{p}: {n}" for p, n in found if p != METRICS_MODULE] == []
    logs = [f"{_rel(f)}:{n.lineno}" for f in _files(*LIBRARY) for n in ast.walk(_tree(f))
            if isinstance(n, ast.Call) and ast.unparse(n.func).endswith("log10") and _rel(f) != METRICS_MODULE]
    assert logs == []  # nobody computes a PSNR of their own


# ---------------------------------------------------------------------------------------------- documents


def _text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    keep = (".py", ".md", ".sh", ".toml", ".ipynb", ".cfg", ".yml", ".yaml", ".txt")
    return [ROOT / p for p in out if p.endswith(keep) and (ROOT / p).is_file() and not p.startswith("benchmarks/logs/")]


_CITATION = re.compile(r"docs/([A-Z_]+\.md)(?:[ ,]*§\s*(\d+(?:\.\d+)?))?")
_ABSENT = re.compile(r"DESIGN\.md|\blineage\b|kernels\.md|mjx\.md|measured\.md|style\.md|test_oracle\.py|"
                     r"/work/|shared/reference")


def _sections(doc: Path) -> set[str]:
    heads = re.findall(r"^#{2,4}\s+(\d+(?:\.\d+)?)\.?\s", doc.read_text(), flags=re.MULTILINE)
    return set(heads)


@functools.lru_cache(maxsize=None)
def _citation_problems() -> list[str]:
    bad = []
    for f in _text_files():
        rel = _rel(f)
        if rel == "tests/test_layout.py":
            continue
        text = f.read_text(errors="replace")
        for m in _CITATION.finditer(text):
            doc = ROOT / "docs" / m.group(1)
            if not doc.is_file():
                bad.append((rel, f"cites missing {m.group(0)}"))
            elif m.group(2) and m.group(2) not in _sections(doc):
                bad.append((rel, f"cites {m.group(0)}: no such section"))
        for m in _ABSENT.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            bad.append((rel, f"line {line} names {m.group(0)!r} (not in the repository / machine-local)"))
    return _split(bad)


def test_cited_documents_exist_and_no_machine_local_paths():
    assert (ROOT / "docs" / "ARCHITECTURE.md").is_file() and (ROOT / "docs" / "PAPER.md").is_file()
    assert _citation_problems() == []



# ---------------------------------------------------------------------------------------------- config modules


def test_pretrain_config_module_imports_no_jax():
    """The model configs can be read (``--help``, config.json) without importing jax."""
    code = ("import sys, gem3d_jax.pretrain.config as c; c.GEM3DConfig().bounds_array(); "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'optax', 'mujoco')); "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
