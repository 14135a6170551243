"""The one place where the tabletop's frame, workspace box and robot base are defined.

World frame: z up, metres. The table top is the plane z = 0; its centre is the world origin.
The floating gripper has no arm, so "the robot" sits at ``ROBOT_BASE``, on the table's back
edge (the -x side) at table height; the policy's ``front`` camera faces it from the +x side.

``SCENE_BOUNDS`` (``SCENE_BOX`` as a ``gem3d_jax.geometry.Bounds``) is shared by the voxelisers
(pretraining and policy), the policy's translation heatmap and the action labels. It is a cube (0.64 m a side) so that voxels stay isotropic:
the paper's RLBench box ``[-0.375, -0.5, 0.6, 1.0, 0.5, 1.6]`` is not cubic and covers a bigger
table; ours is sized to the task objects' spawn regions plus lift and retreat heights, with
4 cm below the table top so that table points fall inside the crop. At D=32 a voxel is 2 cm,
at D=64 1 cm, at the paper's D=100 6.4 mm.
"""

from __future__ import annotations

import numpy as np

from gem3d_jax.geometry.bounds import Bounds

# (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
SCENE_BOUNDS: tuple[float, float, float, float, float, float] = (-0.32, -0.32, -0.04, 0.32, 0.32, 0.60)

# The point the view shifts rotate the front camera about (vertical axis through it).
ROBOT_BASE: tuple[float, float, float] = (-0.5, 0.0, 0.0)

# Look-at point of every camera rig: the middle of the table area where objects spawn,
# a little above the table top.
WORKSPACE_CENTRE: tuple[float, float, float] = (0.0, 0.0, 0.08)

# Table top half extents (x, y) and thickness; the top surface is z = 0.
TABLE_HALF_EXTENTS: tuple[float, float] = (0.55, 0.75)
TABLE_THICKNESS: float = 0.05


SCENE_BOX: Bounds = Bounds.of(SCENE_BOUNDS)


def bounds_array() -> np.ndarray:
    """SCENE_BOUNDS as a (2, 3) float32 array: row 0 the minimum corner, row 1 the maximum."""
    return SCENE_BOX.array()
