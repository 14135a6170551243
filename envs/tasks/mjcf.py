"""MJCF pieces shared by the task scenes: the graspable parts' contact parameters and planar fixture joints."""

from __future__ import annotations

# Contact parameters of every graspable part's collision geom (``S.geom(..., **GRIP_CONTACT)``); priority=1 makes
# them (not a mix with the pad's) govern the part's contacts. solref 0.01 (the stiffest MuJoCo allows at
# sim_dt 5 ms; default 0.02): the fingers close at ~0.5 m/s and a soft contact lets a pad sink ~v * timeconst
# into a part before stopping, which on a thin part (the phone) is enough for the pad to ride over its top
# edge. Torsional friction (condim 4) and the pads' sliding friction 1.5. See also ``TaskEnv.impratio``.
GRIP_CONTACT = dict(friction=(1.5, 0.03, 0.0001), condim=4, priority=1, solref=(0.01, 1.0))


def planar_fixture_joints(prefix: str, damping: float = 400.0, armature: float = 0.05) -> str:
    """MJCF joints (slide x, slide y, hinge z) of a fixture that is placed per episode through qpos.

    Fixtures ride on these heavily damped planar joints instead of a free joint: their pose lives in qpos (so a
    stored qpos re-renders the scene), gravity has no degree of freedom to act on and they need no table
    contact; a push of 20 N moves one by ~5 cm/s. Joints: ``{prefix}_x``, ``{prefix}_y``, ``{prefix}_yaw``.
    """
    a = f'damping="{damping:g}" armature="{armature:g}"'
    return (
        f'<joint name="{prefix}_x" type="slide" axis="1 0 0" {a}/>'
        f'<joint name="{prefix}_y" type="slide" axis="0 1 0" {a}/>'
        f'<joint name="{prefix}_yaw" type="hinge" axis="0 0 1" {a}/>'
    )
