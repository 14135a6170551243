"""Task registry: the paper's twelve tasks (Table 1) in nine scenes, plus the world's smoke task ``pick_block``.

    from envs import tasks
    env = tasks.load("close_jar")        # built once per (name, config) per process
    tasks.ALL_TASKS                      # the twelve paper tasks (Table 1)
    tasks.VIEWSHIFT_TASKS                # the six of the view-shift table (Table 2)
    tasks.all_instructions()             # every instruction of every task and variation (the vocabulary)

Tasks of one scene (``TASK_SCENES``) build the identical MJCF; only their layout, success check and expert
differ. Every task is an ``envs.tasks.base.TaskEnv``; the modules ``layout`` (colours, regions, spawn sampling),
``grasp`` (clearance-based grasp yaws), ``expert`` (keyframe rows, pick-and-place) and ``mjcf`` (shared MJCF
pieces) hold what the scenes share. ``PRETRAIN_TASKS`` are the tasks whose trajectories feed pretraining, one per
scene (paper App. B: open_jar, meat_on_grill and take_money_out_safe share scenes with close_jar, meat_off_grill and
put_money_in_safe, but their trajectories stay unseen). ``VIEWSHIFT_TASKS`` keeps the first six in the order the
view-shift table and earlier results use; the instruction vocabulary covers all twelve (a policy run keeps the
vocabulary it started with: ``gem3d_jax.policy.train.prepare_config``).
"""

from __future__ import annotations

import importlib

VIEWSHIFT_TASKS: tuple[str, ...] = ("close_jar", "open_jar", "meat_off_grill", "meat_on_grill", "turn_tap",
                                    "phone_on_base")
PART2_TASKS: tuple[str, ...] = ("open_drawer", "water_plants", "put_money_in_safe", "take_money_out_safe",
                                "place_wine_at_rack_location", "stack_blocks")
ALL_TASKS: tuple[str, ...] = VIEWSHIFT_TASKS + PART2_TASKS
TASK_SCENES: dict[str, tuple[str, ...]] = {
    "jars": ("close_jar", "open_jar"),
    "grill": ("meat_off_grill", "meat_on_grill"),
    "tap": ("turn_tap",),
    "phone": ("phone_on_base",),
    "drawer": ("open_drawer",),
    "plants": ("water_plants",),
    "safe": ("put_money_in_safe", "take_money_out_safe"),
    "wine": ("place_wine_at_rack_location",),
    "blocks": ("stack_blocks",),
}
PRETRAIN_TASKS: tuple[str, ...] = ("close_jar", "meat_off_grill", "turn_tap", "phone_on_base", "open_drawer",
                                   "water_plants", "put_money_in_safe", "place_wine_at_rack_location", "stack_blocks")

# name -> (module, class)
_CLASSES: dict[str, tuple[str, str]] = {
    "close_jar": ("envs.tasks.jars", "CloseJar"),
    "open_jar": ("envs.tasks.jars", "OpenJar"),
    "meat_off_grill": ("envs.tasks.grill", "MeatOffGrill"),
    "meat_on_grill": ("envs.tasks.grill", "MeatOnGrill"),
    "turn_tap": ("envs.tasks.tap", "TurnTap"),
    "phone_on_base": ("envs.tasks.phone", "PhoneOnBase"),
    # part 2 of the task suite (the rest of the paper's Table 1)
    "open_drawer": ("envs.tasks.drawer", "OpenDrawer"),
    "water_plants": ("envs.tasks.plants", "WaterPlants"),
    "put_money_in_safe": ("envs.tasks.safe", "PutMoneyInSafe"),
    "take_money_out_safe": ("envs.tasks.safe", "TakeMoneyOutSafe"),
    "place_wine_at_rack_location": ("envs.tasks.wine", "PlaceWine"),
    "stack_blocks": ("envs.tasks.blocks", "StackBlocks"),
    "pick_block": ("envs.tasks.pick_block", "PickBlock"),
}
LOADABLE: tuple[str, ...] = tuple(_CLASSES)

_INSTANCES: dict = {}


def task_class(name: str):
    """The class of task ``name``; KeyError listing every loadable name for an unknown one."""
    if name not in _CLASSES:
        from gem3d_jax.errors import UnknownNameError  # a KeyError and a ConfigError: the CLIs print it as one line

        raise UnknownNameError("task", name, f"is not a task; tasks: {', '.join(ALL_TASKS)} (and the smoke task "
                                             "'pick_block')")
    mod, cls = _CLASSES[name]
    return getattr(importlib.import_module(mod), cls)


def load(name: str, config=None):
    """The task ``name`` as a ``TabletopEnv`` (cached per (name, config): each task is built once per process).

    config: an ``envs.world.WorldConfig`` or None (defaults). Raises KeyError listing the tasks for an unknown
    name."""
    cls = task_class(name)
    k = (name, config)
    if k not in _INSTANCES:
        _INSTANCES[k] = cls(config)
    return _INSTANCES[k]


def scene_of(name: str) -> str:
    """The scene (a key of ``TASK_SCENES``: 'jars', 'grill', ..., 'blocks') of a paper task."""
    for s, names in TASK_SCENES.items():
        if name in names:
            return s
    raise KeyError(f"unknown task {name!r}; tasks: {', '.join(ALL_TASKS)}")


def all_instructions() -> list[str]:
    """Every instruction of every paper task and variation, in task then variation order (no duplicates)."""
    out: list[str] = []
    for name in ALL_TASKS:
        for s in task_class(name).instructions_of():
            if s not in out:
                out.append(s)
    return out
