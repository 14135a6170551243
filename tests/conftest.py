"""Shared pytest setup: headless MuJoCo, JAX's persistent compilation cache, and the session-scoped artefacts
(a tiny collected dataset, a tiny pretrained teacher and a tiny policy) that later tests and notebooks load."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("GEM3D_PROGRESS", "0")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

from envs.rollout import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
