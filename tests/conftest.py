"""Shared pytest setup: headless MuJoCo, JAX's persistent compilation cache, and the session-scoped artefacts
(a tiny collected dataset, a tiny pretrained teacher and a tiny policy) that later tests and notebooks load.

``GEM3D_TEST_ARTIFACTS=/some/dir`` keeps the artefacts across pytest runs (local iteration); by default they
live in pytest's temporary directory and are rebuilt once per session.

Under pytest-xdist (the README's test command runs two workers) the artefacts are built once for all workers, in a
directory they share, under a file lock; ``pytest_collection_modifyitems`` orders and groups the tests so that one
worker builds while the other runs the tests that need no artefacts.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("GEM3D_PROGRESS", "0")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# The suite compiles far more than it runs: most of its programs run a few times. Unless XLA_FLAGS already sets the
# level, XLA:CPU compiles them at its fast level (gem3d_jax.train_utils.CPU_FAST_COMPILE, as the tiny pretraining
# step does in every run), in the test processes and the CLIs and notebooks they start. The env's physics and renders
# (envs.world.physics_options) and the train steps whose config turns fast_compile off keep XLA's defaults: the
# tests that collect episodes run the physics for thousands of steps, and the collected data stay a user's.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
                               " --xla_cpu_use_fusion_emitters=false").strip()

import pytest  # noqa: E402

from envs.rollout import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

# The tiny pipeline used by every integration test: one scene (the grill) for both halves, as in the paper's
# split: the teacher pretrains on meat_off_grill (surround8), the policy learns meat_on_grill (front view only).
PRETRAIN_TASK = "meat_off_grill"
POLICY_TASK = "meat_on_grill"
# The fixture's policy CLI evaluates on its 6 demonstrations' own layouts (env seed = the collection's, 0) instead of
# the preset's 10 new layouts: the check that the tiny policy reproduces its demonstrations in closed loop
# (tests/test_pipeline.py), at no extra cost.
POLICY_EVAL_ARGS = ("--eval.seed", "0", "--eval.episodes", "6")  # in the preset's batches of 4 (shared physics)
# The fixture's policy learns from 6 demonstrations, the learning study's problem (results/policy_learning.md: >= 80%
# of its keyframes fitted by step 600), where the tiny CLI's default collects 12 to act on more new layouts.
POLICY_DATA_ARGS = ("--collect.episodes", "6", "--data.max_episodes", "6")


# One short module that needs the artefacts goes first: the worker that takes it builds them, while the other worker
# runs the modules that need none; the other artefact modules go last, to whichever worker is free (the lock makes a
# worker wait while the build is still running). Measured on 2 cores, warm cache: all artefact tests in one unit
# 560 s (the other worker idle at the end); xdist's default order (largest module first) 665 s, the second worker
# waiting 286 s on the lock. With this order on a clean clone, cold cache, both workers stay busy to the end.
TINY_FIRST = ("test_pipeline.py",)
# Modules that compile the same programs run in one xdist unit, so the second finds them in this process's jit cache
# (or JAX's persistent one) instead of compiling them again on the other worker at the same time: the pick-block
# expert at batch 16 (test_world.py, test_keyframes.py). Measured on 2 cores, empty cache, one process at a time:
# 32 + 30 s apart, 32 + 9 s together (in CI beside the other worker, 803f1fe: 51 + 14 s, the first pays the compile).
SHARED_UNIT = {"test_keyframes.py": "test_world.py"}


def pytest_configure(config):
    # keep the order below: by default xdist hands out the modules with the most tests first
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """Order and group the tests for pytest-xdist's ``--dist loadgroup`` (README's test command).

    Units of work: one per module (its module-scoped fixtures run once; ``SHARED_UNIT`` joins two). Order: ``TINY_FIRST``, the modules that do
    not use the artefacts, then the other modules that do.
    """
    def module(item):
        return os.path.basename(str(item.fspath))

    needs_tiny = {module(i) for i in items if "tiny" in getattr(i, "fixturenames", ())}

    def rank(item):
        m = module(item)
        return (0 if m in TINY_FIRST else 2) if m in needs_tiny else 1

    items.sort(key=rank)  # stable: the collection order within each rank
    if config.pluginmanager.hasplugin("xdist"):
        for item in items:
            m = module(item)
            item.add_marker(pytest.mark.xdist_group(SHARED_UNIT.get(m, m)))


_SECONDS_PER_FILE: collections.Counter = collections.Counter()


def pytest_runtest_logreport(report):
    # setup + call + teardown of every test, summed per file (on xdist's controller: over both workers)
    _SECONDS_PER_FILE[report.nodeid.split("::")[0]] += report.duration


def pytest_terminal_summary(terminalreporter):
    """Seconds per test file (the session artefacts' build counts in the file whose test first asked for them)."""
    if not _SECONDS_PER_FILE:
        return
    terminalreporter.section("seconds per test file")
    for path, s in _SECONDS_PER_FILE.most_common():
        terminalreporter.write_line(f"{s:8.1f}  {path}")
    terminalreporter.write_line(f"{sum(_SECONDS_PER_FILE.values()):8.1f}  in all (summed over the workers)")


@contextlib.contextmanager
def _locked(path: str):
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """Collect, pretrain and train once per session via the real CLIs (in-process); returns the paths."""
    keep = os.environ.get("GEM3D_TEST_ARTIFACTS")
    if keep:
        root = keep
    elif os.environ.get("PYTEST_XDIST_WORKER"):
        # the directory every worker's basetemp lives in: one build for the whole run
        root = str(tmp_path_factory.getbasetemp().parent / "tiny")
    else:
        root = str(tmp_path_factory.mktemp("tiny"))
    os.makedirs(root, exist_ok=True)
    with _locked(root + ".lock"):
        paths = _build_tiny(root)
    os.environ["GEM3D_TINY_ARTIFACTS"] = root  # notebooks read it
    return paths


def _build_tiny(root: str) -> dict:
    paths = {
        "root": root,
        "pretrain_data": os.path.join(root, "data", "surround8"),
        "policy_data": os.path.join(root, "data", "front"),
        "teacher": os.path.join(root, "pretrain"),
        "policy": os.path.join(root, "policy"),
    }
    from experiments import pretrain, policy

    if not os.path.exists(os.path.join(paths["teacher"], "eval.json")):
        pretrain.main([
            "--workdir", paths["teacher"], "--data.root", paths["pretrain_data"],
            "--data.tasks", PRETRAIN_TASK,
        ])
    if not os.path.exists(os.path.join(paths["policy"], "eval.json")):
        policy.main([
            "--task", POLICY_TASK, "--workdir", paths["policy"], "--teacher", paths["teacher"],
            "--data.root", paths["policy_data"], *POLICY_DATA_ARGS, *POLICY_EVAL_ARGS,
        ])
    return paths
