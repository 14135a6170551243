"""Pure-jnp geometry shared by the world, pretraining and the policy: the bottom layer of the project.

Modules: ``quaternion`` (quaternions wxyz, Euler xyz, yaw), ``se3`` (rigid transforms, PerAct's yaw + shift
augmentation), ``camera`` (``Rig``: pinhole intrinsics and OpenCV poses), ``bounds`` (the axis-aligned box type and
its 6-number <-> (2, 3) forms; numpy only), ``points`` (back-projection, projection, the bounds test), ``sample``
(FPS, random subsampling), ``voxel`` (voxelisation, trilinear sampling, pooling), ``chamfer`` (nearest neighbours,
Chamfer-L2, kNN). Nothing here imports ``envs`` or the learning code.

The names below are re-exported lazily (each submodule is imported on first use), so that importing one light
submodule such as ``gem3d_jax.geometry.bounds`` does not import jax.
"""

from __future__ import annotations

from gem3d_jax._lazy import lazy_exports

_EXPORTS: dict[str, tuple[str, ...]] = {
    "bounds": ("Bounds", "BoundsLike", "bounds_array", "flat_bounds"),
    "camera": ("Rig", "validate_rig", "validate_resolution"),
    "chamfer": ("chamfer_l2", "chamfer_l2_directional", "knn", "knn_with_sq_dist", "nearest_index",
                "nearest_sq_dist"),
    "points": ("backproject", "backproject_views", "check_bounds", "in_bounds", "project"),
    "quaternion": ("euler_xyz_to_quat", "mat_to_quat", "quat_angle_between", "quat_canonical", "quat_conjugate",
                   "quat_multiply", "quat_normalize", "quat_rotate", "quat_slerp", "quat_to_euler_xyz",
                   "quat_to_mat", "quat_yaw", "top_down_quat", "yaw_matrix", "yaw_quat"),
    "sample": ("farthest_point_sample", "fps_numpy", "random_subsample"),
    "se3": ("apply_points", "apply_transform", "augment_points", "augment_pose", "augmentation_matrix",
            "inverse_augmentation", "invert_transform", "make_transform", "rotate_about_pivot",
            "sample_yaw_translation"),
    "voxel": ("OCCUPANCY_CHANNELS", "adaptive_avg_pool3d", "feature_volume", "flat_voxel_index", "grid_dims",
              "occupancy_volume", "patchify_mean", "point_moments", "scatter_mean", "trilinear_sample",
              "trilinear_sample_normalized", "unflatten_voxel_index", "voxel_centers", "voxel_coords",
              "voxel_index_to_world", "voxel_size", "world_to_normalized"),
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, globals())
