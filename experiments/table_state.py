"""Carry a view-shift table's state from one machine to another: one tar of what a later run needs to go on.

A table (experiments/table.py) keeps its finished units under runs/<name>/units and rewrites results/<name>.* after
each one; its teachers and policies live in their run directories. A run of hours (the CPU tables) or a sequence of
10-minute calls (benchmarks/gpu_results.sh) may end on a machine whose disk is then gone. ``pack`` writes the state
that lets the next machine resume, in priority order and under a size limit (groups are added whole or not at all):

1. the units and the table's results (a few kB per unit);
2. each teacher's config, metrics and exported parameters (what the policies distil from);
3. every policy's config, tokenizer, teacher record and training curve (the table's curves and provenance);
4. the checkpoints of each policy whose evaluations are unfinished (or whose training is: resumed from its latest
   checkpoint), smallest first; only the chosen step's once the validations have chosen it;
5. a teacher's latest checkpoint while it has no export yet (its pretraining resumes from it).

Demonstrations and pretraining data are left out: they are re-collected deterministically (collection seed 0).

    python -m experiments.table_state pack --name viewshift_tiny20 --preset tiny20 --out state.tar
    python -m experiments.table_state unpack state.tar          # in the project root: restores runs/ and results/
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import tarfile

LIMIT_MIB = 15.5  # what one file may be to come back from the GPU machine (16 MiB), with room for tar's headers
_POLICY_FILES = ("config.json", "tokenizer.json", "teacher.json", "metrics.jsonl")
_TEACHER_FILES = ("config.json", "eval.json", "metrics.jsonl")


def _size(path: str) -> int:
    if os.path.isfile(path):
        return os.path.getsize(path)
    return sum(os.path.getsize(os.path.join(a, f)) for a, _, fs in os.walk(path) for f in fs)


def teacher_dirs(preset: str) -> list:
    """The pretraining run directories a table of ``preset`` uses (the GEM3D and the ManiGaussian-style teacher),
    as experiments/table.py names them: the preset's pretraining workdir (``tiny20`` shares ``small``'s)."""
    from experiments import configs

    wd = configs.pretrain_preset(preset).workdir
    return [wd, wd + "_manigaussian"]


def remaining(name: str) -> list:
    """The unit ids the table's last report lists as not done ([] when the report is missing or unreadable)."""
    try:
        with open(os.path.join("results", name + ".json")) as f:
            return list(json.load(f)["remaining"])
    except (OSError, ValueError, KeyError, TypeError):
        return []


def _units_of(policy_dir: str, left: list) -> list:
    """The remaining units that belong to the policy in ``policy_dir``: its own (policy__<id>) and its evaluations
    (eval__<id>__...); the policy is unfinished while there are any."""
    pid = os.path.basename(policy_dir)
    return [u for u in left if u == "policy__" + pid or u.startswith("eval__" + pid + "__")]


def needed_checkpoints(policy_dir: str, left: list) -> list:
    """What of ``policy_dir``/ckpt the table's remaining units ``left`` read: when the policy is trained and every
    remaining evaluation of it names its step (``..._step7200``: the validations have chosen it), only those steps'
    directories (a small-preset policy keeps five checkpoints of ~8.5 MiB; one fits the state where five do not);
    otherwise (training to resume, or validations whose choice is still open) the whole ``ckpt`` folder."""
    mine = _units_of(policy_dir, left)
    steps = [re.fullmatch(r"eval__.*__step(\d+)", u) for u in mine]
    ckpt = os.path.join(policy_dir, "ckpt")
    if not mine or not all(steps):
        return [ckpt]
    dirs = [os.path.join(ckpt, s) for s in sorted({m.group(1) for m in steps}, key=int)]
    return dirs if all(os.path.isdir(d) for d in dirs) else [ckpt]


def groups(name: str, preset: str) -> list:
    """[(what, [paths])] in the order ``pack`` adds them; paths relative to the project root (the current
    directory), as the table and its run directories name them."""
    root = os.path.join("runs", name)
    left = remaining(name)
    out = [("units and results", [p for p in [os.path.join(root, "units")]
                                  + sorted(glob.glob(os.path.join("results", name + ".*"))) if os.path.exists(p)])]
    teachers = [d for d in teacher_dirs(preset) if os.path.isdir(d)]
    for d in teachers:
        out.append((f"teacher {d}", [p for p in [os.path.join(d, f) for f in _TEACHER_FILES]
                                     + [os.path.join(d, "export")] if os.path.exists(p)]))
    pols = sorted(p for p in glob.glob(os.path.join(root, "policies", "*")) if os.path.isdir(p))
    out.append(("policy configs and curves", [os.path.join(p, f) for p in pols for f in _POLICY_FILES
                                              if os.path.exists(os.path.join(p, f))]))
    need = {p: needed_checkpoints(p, left) for p in pols
            if os.path.isdir(os.path.join(p, "ckpt")) and _units_of(p, left)}
    for p in sorted(need, key=lambda p: sum(_size(x) for x in need[p])):  # smallest of what travels first
        out.append((f"checkpoints of {p} (unfinished)", need[p]))
    for d in teachers:
        if not os.path.exists(os.path.join(d, "export", "params.npz")) and os.path.isdir(os.path.join(d, "ckpt")):
            steps = sorted((s for s in glob.glob(os.path.join(d, "ckpt", "*")) if os.path.basename(s).isdigit()),
                           key=lambda s: int(os.path.basename(s)))
            if steps:
                out.append((f"latest checkpoint of {d} (no export yet)", [steps[-1]]))
    return [(w, ps) for w, ps in out if ps]


def pack(name: str, preset: str, out: str, limit_mib: float = LIMIT_MIB, log=print) -> list:
    """Write ``out`` (a tar, atomically) with the groups that fit under ``limit_mib``; returns [(what, MiB, kept)]."""
    found = groups(name, preset)
    if not found:  # a call that only started a teacher still has its checkpoint to carry: only nothing at all fails
        raise FileNotFoundError(f"nothing to pack for table {name!r} (preset {preset!r}): no runs/{name}"
                                f" and none of its teachers' run directories {teacher_dirs(preset)}")
    limit = int(limit_mib * 2**20)
    total, kept, report = 0, [], []
    for what, paths in found:
        s = sum(_size(p) for p in paths)
        fits = total + s + 10240 * (len(paths) + 8) <= limit  # tar's 512-byte headers and padding, generously
        report.append((what, s / 2**20, fits))
        log(f"state: {'' if fits else 'left out '}{what} ({s / 2**20:.2f} MiB)")
        if fits:
            total += s
            kept += paths
    tmp = out + ".tmp"
    with tarfile.open(tmp, "w") as tar:
        for p in kept:
            tar.add(p)
    os.replace(tmp, out)
    log(f"state: {out} ({os.path.getsize(out) / 2**20:.2f} MiB)")
    return report


def unpack(path: str, dest: str = ".") -> list:
    """Extract a tar written by ``pack`` under ``dest``; refuses members outside runs/ and results/."""
    with tarfile.open(path) as tar:
        members = tar.getmembers()
        bad = [m.name for m in members if os.path.isabs(m.name) or ".." in m.name.split("/")
               or m.name.split("/")[0] not in ("runs", "results")]
        if bad:
            raise ValueError(f"{path}: members outside runs/ and results/: {bad[:3]}")
        if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4: no links out of dest, no device files
            tar.extractall(dest, members=members, filter="data")
        else:
            tar.extractall(dest, members=members)
    return [m.name for m in members]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack", help="write the table's state to one tar",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--name", required=True, help="the table's name (runs/<name>, results/<name>.*)")
    p.add_argument("--preset", required=True, help="its preset (names its teachers' run directories)")
    p.add_argument("--out", required=True, help="the tar to write")
    p.add_argument("--limit-mib", type=float, default=LIMIT_MIB, help="leave out what does not fit under this")
    u = sub.add_parser("unpack", help="restore runs/ and results/ from a tar written by pack",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    u.add_argument("tar")
    u.add_argument("--dest", default=".", help="the project root to restore into")
    a = ap.parse_args(argv)
    if a.cmd == "pack":
        pack(a.name, a.preset, a.out, a.limit_mib)
    else:
        print(f"restored {len(unpack(a.tar, a.dest))} entries from {a.tar}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
