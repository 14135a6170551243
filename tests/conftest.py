"""Shared pytest setup: headless MuJoCo, JAX's persistent compilation cache, and the session-scoped artefacts
(a tiny collected dataset, a tiny pretrained teacher and a tiny policy) that later tests and notebooks load.

``GEM3D_TEST_ARTIFACTS=/some/dir`` keeps the artefacts across pytest runs (local iteration); by default they
live in pytest's temporary directory and are rebuilt once per session.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("GEM3D_PROGRESS", "0")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import pytest  # noqa: E402

from envs.rollout import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

# The tiny pipeline used by every integration test: one scene (the grill) for both halves, as in the paper's
# split: the teacher pretrains on meat_off_grill (surround8), the policy learns meat_on_grill (front view only).
PRETRAIN_TASK = "meat_off_grill"
POLICY_TASK = "meat_on_grill"


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """Collect, pretrain and train once per session via the real CLIs (in-process); returns the paths."""
    keep = os.environ.get("GEM3D_TEST_ARTIFACTS")
    root = keep or str(tmp_path_factory.mktemp("tiny"))
    os.makedirs(root, exist_ok=True)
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
            "--data.root", paths["policy_data"],
        ])
    os.environ["GEM3D_TINY_ARTIFACTS"] = root  # notebooks read it
    return paths
