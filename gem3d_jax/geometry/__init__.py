"""Pure-jnp geometry shared by pretraining and the policy: depth -> points, sampling, voxels, Chamfer, SE(3).

Modules: ``points`` (back-projection, projection, bounds), ``sample`` (FPS, random subsampling), ``voxel``
(voxelisation, trilinear sampling, pooling), ``chamfer`` (nearest neighbours, Chamfer-L2, kNN), ``se3``
(quaternions wxyz, Euler xyz, rigid transforms, PerAct's yaw + shift augmentation).
"""

from __future__ import annotations

from gem3d_jax.geometry.chamfer import (
    chamfer_l2,
    chamfer_l2_directional,
    knn,
    knn_with_sq_dist,
    nearest_index,
    nearest_sq_dist,
)
from gem3d_jax.geometry.points import backproject, backproject_views, check_bounds, in_bounds, project
from gem3d_jax.geometry.sample import farthest_point_sample, fps_numpy, random_subsample
from gem3d_jax.geometry.se3 import (
    apply_points,
    apply_transform,
    augment_points,
    augment_pose,
    augmentation_matrix,
    euler_xyz_to_quat,
    inverse_augmentation,
    invert_transform,
    make_transform,
    mat_to_quat,
    quat_angle_between,
    quat_canonical,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_slerp,
    quat_to_euler_xyz,
    quat_to_mat,
    rotate_about_pivot,
    sample_yaw_translation,
    yaw_matrix,
    yaw_quat,
)
from gem3d_jax.geometry.voxel import (
    OCCUPANCY_CHANNELS,
    adaptive_avg_pool3d,
    feature_volume,
    flat_voxel_index,
    grid_dims,
    occupancy_volume,
    patchify_mean,
    scatter_mean,
    trilinear_sample,
    trilinear_sample_normalized,
    unflatten_voxel_index,
    voxel_centers,
    voxel_coords,
    voxel_index_to_world,
    voxel_size,
    world_to_normalized,
)

__all__ = [
    # points
    "backproject", "backproject_views", "project", "in_bounds", "check_bounds",
    # sample
    "farthest_point_sample", "fps_numpy", "random_subsample",
    # voxel
    "OCCUPANCY_CHANNELS", "grid_dims", "voxel_size", "voxel_coords", "flat_voxel_index", "unflatten_voxel_index",
    "voxel_centers", "voxel_index_to_world", "world_to_normalized", "scatter_mean", "occupancy_volume",
    "feature_volume", "trilinear_sample", "trilinear_sample_normalized", "patchify_mean", "adaptive_avg_pool3d",
    # chamfer
    "nearest_sq_dist", "nearest_index", "chamfer_l2", "chamfer_l2_directional", "knn", "knn_with_sq_dist",
    # se3
    "quat_normalize", "quat_to_mat", "mat_to_quat", "quat_multiply", "quat_conjugate", "quat_canonical",
    "quat_rotate", "quat_slerp", "quat_angle_between", "euler_xyz_to_quat", "quat_to_euler_xyz", "yaw_matrix",
    "yaw_quat", "apply_points", "make_transform", "invert_transform", "apply_transform", "rotate_about_pivot",
    "sample_yaw_translation", "augment_points", "augment_pose", "augmentation_matrix", "inverse_augmentation",
]
