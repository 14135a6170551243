"""The simulated world of gem3d-jax: batched MJX tabletop scenes, camera rigs, an analytic RGB-D ray caster,
the keyframe controller, tasks with scripted experts, keyframe extraction and on-disk demonstrations.

    import envs
    env = envs.load("meat_on_grill")          # a TabletopEnv
    state = env.reset(jax.random.key(0))      # one scene; jax.vmap for many
    obs = env.render(state, envs.cameras.front_rig(128, 128), 128, 128)
"""

from __future__ import annotations

import importlib

from envs import workspace  # noqa: F401  (numpy only, always available)


def load(name: str, config=None):
    """The task ``name`` (see ``ALL_TASKS``); raises KeyError listing the tasks for an unknown name."""
    from envs import tasks

    return tasks.load(name, config)


def __getattr__(attr):
    if attr in ("ALL_TASKS", "VIEWSHIFT_TASKS", "PART2_TASKS", "TASK_SCENES", "PRETRAIN_TASKS", "all_instructions"):
        from envs import tasks

        return getattr(tasks, attr)
    if attr == "cameras":  # imported on first use (it imports jax)
        return importlib.import_module("envs.cameras")
    raise AttributeError(f"module 'envs' has no attribute {attr!r}")
