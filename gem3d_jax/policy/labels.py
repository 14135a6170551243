"""PerAct's discrete action labels: a keyframe action <-> (voxel index, 3 Euler bins, gripper, collision). Pure jnp.

Encoding (docs/PAPER.md §2.5):
  translation: the voxel holding the gripper position, ``floor((pos - min) / voxel)`` clipped to [0, D-1] per axis
               (``geometry.voxel_coords``, the voxeliser's own rule), so decoding gives that voxel's centre;
  rotation:    quaternion (w, x, y, z) made unit and w >= 0 -> Euler 'xyz' (scipy's extrinsic convention, degrees,
               ``geometry.quat_to_euler_xyz``) -> ``round((euler + 180) / res) % (360 / res)``: 72 bins at 5 degrees,
               bin b decodes to ``b * res - 180`` degrees;
  gripper open / ignore collisions: 0 or 1.

All functions take one action and broadcast over leading axes, so they work per scene and batched.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gem3d_jax import geometry as geo
from gem3d_jax.policy.config import num_rot_bins  # noqa: F401  (re-exported)

__all__ = ["ActionLabels", "encode_action", "decode_action", "decode_logits", "logits_to_labels", "num_rot_bins",
           "rot_bin_distance", "flat_voxel_index", "voxel_centre", "encode_l2_target", "decode_l2"]


class ActionLabels(NamedTuple):
    """trans_idx (..., 3) int32 voxel (i, j, k); rot_bins (..., 3) int32 in [0, 360/res); grip (...,) int32
    (1 = open); coll (...,) int32 (1 = ignore collisions)."""

    trans_idx: jax.Array
    rot_bins: jax.Array
    grip: jax.Array
    coll: jax.Array


def _bounds(bounds) -> jax.Array:
    b = jnp.asarray(bounds, jnp.float32)
    if b.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3), got {tuple(b.shape)}")
    return b


def _check_D(D) -> int:
    if isinstance(D, bool) or not isinstance(D, (int, np.integer)) or D <= 0:
        raise ValueError(f"D must be a positive Python int, got {D!r}")
    return int(D)


def voxel_centre(idx: jax.Array, bounds, D: int) -> jax.Array:
    """idx (..., 3) int -> (..., 3) world metres: ``min + (idx + 0.5) * (max - min) / D``."""
    return geo.voxel_index_to_world(idx, _bounds(bounds), _check_D(D)).astype(jnp.float32)


def flat_voxel_index(idx: jax.Array, D: int) -> jax.Array:
    """(..., 3) voxel (i, j, k) -> (...,) C-order flat index ``(i D + j) D + k`` into a (D, D, D) grid."""
    return geo.flat_voxel_index(idx, _check_D(D))


def rot_bin_distance(a: jax.Array, b: jax.Array, n_bins: int) -> jax.Array:
    """Circular distance between rotation bins (bin 0 and bin n-1 are neighbours). int32, same shape."""
    d = jnp.abs(a.astype(jnp.int32) - b.astype(jnp.int32)) % n_bins
    return jnp.minimum(d, n_bins - d)


def _unit_w_positive(q: jax.Array) -> jax.Array:
    """(..., 4) -> unit length with w >= 0 (one rotation, one representative)."""
    return geo.quat_canonical(geo.quat_normalize(jnp.asarray(q, jnp.float32)))


def encode_action(pos: jax.Array, quat: jax.Array, gripper_open, ignore_collisions, bounds, D: int,
                  rot_res_deg: int = 5) -> ActionLabels:
    """Keyframe action -> PerAct labels.

    pos: (..., 3) world metres; quat: (..., 4) wxyz (any sign, normalised here); gripper_open, ignore_collisions:
    (...,) bool or {0, 1}; bounds (2, 3); D voxels per axis; rot_res_deg the bin width in degrees (5 -> 72 bins).
    Positions outside the bounds are clipped to the border voxel (check ``geometry.in_bounds`` first if it matters).
    """
    D = _check_D(D)
    n = num_rot_bins(rot_res_deg)
    b = _bounds(bounds)
    pos = jnp.asarray(pos, jnp.float32)
    ijk = jnp.clip(geo.voxel_coords(pos, b, D)[0].astype(jnp.int32), 0, D - 1)
    q = _unit_w_positive(jnp.asarray(quat))
    euler = geo.quat_to_euler_xyz(q, degrees=True)  # scipy 'xyz' (extrinsic), a, c in (-180, 180]
    bins = jnp.round((euler + 180.0) / rot_res_deg).astype(jnp.int32) % n
    grip = (jnp.asarray(gripper_open) > 0.5).astype(jnp.int32)
    coll = (jnp.asarray(ignore_collisions) > 0.5).astype(jnp.int32)
    return ActionLabels(trans_idx=ijk, rot_bins=bins, grip=grip, coll=coll)


def decode_action(labels: ActionLabels, bounds, D: int,
                  rot_res_deg: int = 5) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Labels -> (pos (..., 3) the voxel centre, quat (..., 4) wxyz unit with w >= 0, gripper_open (...,) bool,
    ignore_collisions (...,) bool)."""
    num_rot_bins(rot_res_deg)
    pos = voxel_centre(labels.trans_idx, bounds, D)
    euler = labels.rot_bins.astype(jnp.float32) * rot_res_deg - 180.0
    quat = geo.euler_xyz_to_quat(euler, degrees=True)
    return pos, _unit_w_positive(quat), labels.grip.astype(bool), labels.coll.astype(bool)


def logits_to_labels(outputs) -> ActionLabels:
    """Argmax of the discrete heads: outputs with ``trans`` (..., D, D, D), ``rot`` (..., 3, R), ``grip`` (..., 2),
    ``coll`` (..., 2) (attributes or dict keys) -> ActionLabels."""
    get = (lambda k: outputs[k]) if isinstance(outputs, dict) else (lambda k: getattr(outputs, k))
    trans = get("trans")
    D = trans.shape[-1]
    flat = jnp.argmax(trans.reshape(trans.shape[:-3] + (D ** 3,)), axis=-1).astype(jnp.int32)
    idx = jnp.stack([flat // (D * D), (flat // D) % D, flat % D], axis=-1)
    return ActionLabels(trans_idx=idx, rot_bins=jnp.argmax(get("rot"), axis=-1).astype(jnp.int32),
                        grip=jnp.argmax(get("grip"), axis=-1).astype(jnp.int32),
                        coll=jnp.argmax(get("coll"), axis=-1).astype(jnp.int32))


def decode_logits(outputs, bounds, rot_res_deg: int = 5) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Argmax decoding of the discrete heads -> (pos, quat, gripper_open, ignore_collisions), see decode_action.
    D is read from the translation logits' shape."""
    labels = logits_to_labels(outputs)
    D = (outputs["trans"] if isinstance(outputs, dict) else outputs.trans).shape[-1]
    return decode_action(labels, bounds, D, rot_res_deg)


def encode_l2_target(pos: jax.Array, quat: jax.Array, gripper_open, ignore_collisions, bounds) -> jax.Array:
    """Target of the L2 head: (..., 9) = [xyz mapped to [-1, 1] over the bounds (3), unit quat wxyz with w >= 0 (4),
    gripper_open (1), ignore_collisions (1)] (the last two 0/1)."""
    b = _bounds(bounds)
    xyz = 2.0 * (jnp.asarray(pos, jnp.float32) - b[0]) / (b[1] - b[0]) - 1.0
    q = _unit_w_positive(jnp.asarray(quat))
    g = (jnp.asarray(gripper_open) > 0.5).astype(jnp.float32)[..., None]
    c = (jnp.asarray(ignore_collisions) > 0.5).astype(jnp.float32)[..., None]
    return jnp.concatenate([xyz, q, g, c], axis=-1)


def decode_l2(vec: jax.Array, bounds) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Inverse of :func:`encode_l2_target` for a prediction (..., 9): xyz clipped to the bounds, quat normalised
    (w >= 0), gripper / collision thresholded at 0.5 -> (pos, quat, gripper_open, ignore_collisions)."""
    b = _bounds(bounds)
    xyz = jnp.clip(vec[..., :3], -1.0, 1.0)
    pos = b[0] + (xyz + 1.0) * 0.5 * (b[1] - b[0])
    return pos, _unit_w_positive(vec[..., 3:7]), vec[..., 7] > 0.5, vec[..., 8] > 0.5
