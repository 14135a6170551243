"""Ray-geom intersection of the ray caster: per pixel, the nearest hit of every view as one packed int32 key (pure jnp).

Rays are generated from pixel indices inside the computation (no stored ray arrays): the world direction of pixel
(u, v) is ``Q @ (u, v, 1)`` with ``Q = R K^-1`` (its camera z component is 1, so a hit's ray parameter *is* its
metric z-depth). Every per-pixel quantity of a geom is an affine function of (u, v) whose coefficients are
precomputed per (view, geom), so a geom costs a few FMAs plus one or two sqrt/div per pixel.

The key. Per pixel only ONE int32 is carried over the geoms: the nearest hit's depth bits with the low ``kbits``
mantissa bits replaced by a primitive id (a geom, or one face of a box, cylinder or mesh), so "nearest hit wins" is
a single ``min`` and XLA fuses each step into one loop (carrying two values makes XLA:CPU duplicate the loop into
several fusions; expensive ops such as divisions and square roots are written so that each result has one use,
which lets XLA fuse them). Positive floats order like their int32 bits. The all-ones id means "no hit". The
geoms are a static Python loop (the program grows linearly with the number of geoms; a ``lax.scan`` per geom type
was tried and defeats XLA:CPU's fusion). The depth keeps 23 - kbits mantissa bits (relative resolution
2^-(23 - kbits), e.g. 3e-5 for ~200 primitives, i.e. 30 um at 1 m).

Exact geometry: plane (finite ``size[0:2]`` half extents, 0 = infinite; front side only), sphere, capsule,
ellipsoid, cylinder, box, and convex meshes as the intersection of their hull's half-spaces. Hits nearer than the
near plane are dropped (as GL clips them).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.render.scene import BOX, CAPSULE, CYLINDER, ELLIPSOID, MESH, PLANE, SPHERE, CompiledScene

# Full f32 for every contraction: on GPU, XLA runs f32 dots in TF32 (10-bit mantissa) by default, which moved
# depths by up to 0.9 mm at 1 m on an H100 (tests/test_render: exact up to the depth key otherwise).
_HI = jax.lax.Precision.HIGHEST

f32, i32 = jnp.float32, jnp.int32


class Pixels(NamedTuple):
    """The pixel grid and the key format of one render. uu (1, 1, W), vv (1, H, 1) pixel centres (j + 0.5,
    i + 0.5); Q (V, 3, 3) world ray coefficients; mask / nomask the id / depth bits of a key; miss_key the key of
    no hit (the far plane, all-ones id); near (metres) the near plane; key_eps twice the relative truncation of a
    depth in the key."""

    uu: jax.Array
    vv: jax.Array
    Q: jax.Array
    mask: int
    nomask: jax.Array
    miss_key: jax.Array
    near: float
    key_eps: float


def pixels(Q: jax.Array, height: int, width: int, kbits: int, znear: float, zfar: float) -> Pixels:
    """The ``Pixels`` of an H x W render with world ray coefficients Q (V, 3, 3) and ``kbits`` id bits."""
    mask = (1 << kbits) - 1
    return Pixels(
        uu=(jnp.arange(width, dtype=f32) + 0.5).reshape(1, 1, width),
        vv=(jnp.arange(height, dtype=f32) + 0.5).reshape(1, height, 1),
        Q=Q,
        mask=mask,
        nomask=jnp.int32(~mask),
        miss_key=jnp.int32(np.float32(zfar).view(np.int32) | mask),
        near=znear,
        key_eps=2.0 ** (kbits - 22),
    )


def c3(x: jax.Array) -> jax.Array:
    """(V,) -> (V, 1, 1)."""
    return x[:, None, None]


def lin(px: Pixels, coef: jax.Array) -> jax.Array:
    """(V, 3) coefficients -> (V, H, W) plane coef0 u + coef1 v + coef2."""
    return c3(coef[:, 0]) * px.uu + c3(coef[:, 1]) * px.vv + c3(coef[:, 2])


def pack(px: Pixels, t: jax.Array, ident) -> jax.Array:
    """Key of depth ``t`` (> 0) and primitive id ``ident``."""
    return (jax.lax.bitcast_convert_type(t, i32) & px.nomask) | ident


def unpack(px: Pixels, k: jax.Array) -> jax.Array:
    """Depth of a key (truncated to the key's precision)."""
    return jax.lax.bitcast_convert_type(k & px.nomask, f32)


def _sq_norm_dir(px: Pixels) -> jax.Array:
    dw = [lin(px, px.Q[:, k]) for k in range(3)]
    return dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]


# Each ``_hit_<type>(px, o, Mg, p, base)`` gives the candidate key (V, H, W) of one geom: o (V, 3) the ray origin and
# Mg (V, 3, 3) the direction coefficients, both in the geom frame, p the geom's static parameters (its size, or the
# (F, 4) hull planes of a mesh), base its first primitive id.


def _hit_plane(px, o, Mg, p, base):
    # Tests are written without the quotient t = -oz / dz (dz < 0), so that the division has a single use
    # (see the module docstring): t > near <=> oz > -near dz; finite extents: x_hit = (ox dz - oz dx) / dz;
    # a size of 0 is infinite.
    dz = lin(px, Mg[:, 2])
    oz = c3(o[:, 2])
    ok = (dz < 0) & (oz > -px.near * dz)
    for ax in range(2):
        inside = jnp.abs(c3(o[:, ax]) * dz - oz * lin(px, Mg[:, ax])) <= -p[ax] * dz
        ok &= inside | (p[ax] <= 0)
    return jnp.where(ok, pack(px, -oz / dz, base), px.miss_key)


def _hit_sphere(px, o, Mg, p, base):
    bcoef = jnp.einsum("vik,vi->vk", Mg, o, precision=_HI)  # b = o . d
    b = lin(px, bcoef)
    aw = _sq_norm_dir(px)
    disc = b * b - aw * c3(jnp.sum(o * o, -1) - p[0] * p[0])
    num = -b - jnp.sqrt(jnp.maximum(disc, 0.0))  # t = num / aw, aw > 0
    return jnp.where((disc >= 0) & (num > px.near * aw), pack(px, num / aw, base), px.miss_key)


def _hit_ellipsoid(px, o, Mg, p, base):
    isz = 1.0 / p
    os_ = o * isz
    dx, dy, dzz = (lin(px, Mg[:, k] * isz[k]) for k in range(3))
    ae = dx * dx + dy * dy + dzz * dzz
    b = c3(os_[:, 0]) * dx + c3(os_[:, 1]) * dy + c3(os_[:, 2]) * dzz
    disc = b * b - ae * c3(jnp.sum(os_ * os_, -1) - 1.0)
    num = -b - jnp.sqrt(jnp.maximum(disc, 0.0))  # t = num / ae, ae > 0
    return jnp.where((disc >= 0) & (num > px.near * ae), pack(px, num / ae, base), px.miss_key)


def _hit_box(px, o, Mg, p, base):
    # Entry = the last of the three entering slab planes; it is a hit if the entry point is inside all three
    # slabs (one division per axis instead of two). tn is truncated to the key's precision, so the slab test
    # allows that much slack.
    tn_key = None
    for ax in range(3):
        dax = lin(px, Mg[:, ax])
        pos = dax >= 0
        lo = -(c3(o[:, ax]) + jnp.where(pos, p[ax], -p[ax])) / dax  # the -s face when dax >= 0
        k_ax = pack(px, lo, base + 2 * ax + pos.astype(i32))
        tn_key = k_ax if tn_key is None else jnp.maximum(tn_key, k_ax)
    tn = unpack(px, tn_key)
    ok = tn > px.near
    for ax in range(3):
        step = tn * lin(px, Mg[:, ax])
        ok &= jnp.abs(c3(o[:, ax]) + step) <= p[ax] + px.key_eps * jnp.abs(step)
    return jnp.where(ok, tn_key, px.miss_key)


def _round_terms(px, o, Mg, r):
    """Shared terms of the cylinder and the capsule (radius r, axis z): the direction's xy and full squared norms,
    o.d in xy, |o_xy|^2 - r^2, the side discriminant and the 'parallel to the axis' flag."""
    dx, dy, dzz = lin(px, Mg[:, 0]), lin(px, Mg[:, 1]), lin(px, Mg[:, 2])
    axy = dx * dx + dy * dy
    ox, oy, oz = c3(o[:, 0]), c3(o[:, 1]), c3(o[:, 2])
    bxy = ox * dx + oy * dy
    cxy = ox * ox + oy * oy - r * r
    disc = bxy * bxy - axy * cxy
    aw = dx * dx + dy * dy + dzz * dzz
    par = axy <= 1e-12 * aw  # ray parallel to the axis
    disc_ok = jnp.where(par, cxy <= 0, disc >= 0)
    axy_safe = jnp.maximum(axy, 1e-30)
    return dzz, oz, axy, bxy, cxy, disc, aw, par, disc_ok, axy_safe


def _hit_cylinder(px, o, Mg, p, base):
    r, h = p[0], p[1]
    dzz, oz, axy, bxy, cxy, disc, aw, par, disc_ok, axy_safe = _round_terms(px, o, Mg, r)
    # Entry = max(side entry t0, cap entry z0); it is a hit if the entry point is within both the caps
    # (tn <= z1) and the radius (x^2 + y^2 - r^2 <= 0 at tn: no second root and no second use of the sqrt,
    # which XLA:CPU would materialise).
    t0 = jnp.where(par, -jnp.float32(jnp.inf), (-bxy - jnp.sqrt(jnp.maximum(disc, 0.0))) / axy_safe)
    up = dzz >= 0
    sz_ = jnp.where(up, h, -h)
    z0 = -(oz + sz_) / dzz  # entering cap: the -z cap when going up
    z1 = (sz_ - oz) / dzz
    tn_key = jnp.maximum(pack(px, t0, base), pack(px, z0, base + 1 + up.astype(i32)))
    tn = unpack(px, tn_key)
    # (a side entry is inside the radius by construction; test caps only, as tn is truncated to the key's
    # precision)
    cap = (tn_key & px.mask) != base
    radial = (axy * tn + 2.0 * bxy) * tn + cxy
    ok = disc_ok & (tn <= z1) & ((~cap) | (radial <= 0.0)) & (tn > px.near)
    return jnp.where(ok, tn_key, px.miss_key)


def _hit_capsule(px, o, Mg, p, base):
    r, h = p[0], p[1]
    dzz, oz, axy, bxy, cxy, disc, aw, par, disc_ok, axy_safe = _round_terms(px, o, Mg, r)
    # Side entry t_s = ns / axy: its height z_s = oz + t_s dz is tested as z_s axy, without the quotient
    # (single-use divisions); otherwise the cap sphere on the side of z_s is hit.
    ns = -bxy - jnp.sqrt(jnp.maximum(disc, 0.0))
    zn = oz * axy + ns * dzz  # z_s * axy
    side = (~par) & (jnp.abs(zn) <= h * axy) & (ns > px.near * axy)
    up = jnp.where(par, dzz < 0, zn > 0)
    ozc = oz - jnp.where(up, h, -h)
    bc = bxy + ozc * dzz
    discc = bc * bc - aw * (cxy + ozc * ozc)
    nc = -bc - jnp.sqrt(jnp.maximum(discc, 0.0))  # cap entry t_c = nc / aw
    cap_ok = (discc >= 0) & (nc > px.near * aw)
    t = jnp.where(side, ns / axy_safe, nc / aw)
    ok = disc_ok & (side | ((jnp.abs(zn) > h * axy) | par) & cap_ok)
    return jnp.where(ok, pack(px, t, base), px.miss_key)


def _hit_mesh(px, o, Mg, p, base):
    # p (F, 4): planes n . x <= h in the geom frame. Entry = the last entering plane, exit = the first leaving one.
    Mn = jnp.einsum("fi,vik->vfk", p[:, :3], Mg, precision=_HI)  # denominator coefficients (V,F,3)
    num = p[None, :, 3] - jnp.einsum("fi,vi->vf", p[:, :3], o, precision=_HI)  # (V,F)
    tn_key, tf = None, None
    for f in range(p.shape[0]):
        den = lin(px, Mn[:, f])
        tfc = c3(num[:, f]) / den
        enter = den < 0
        kf = jnp.where(enter, pack(px, tfc, base + f), jnp.int32(-(2**31)))
        ff = jnp.where(enter, jnp.float32(jnp.inf), tfc)
        tn_key = kf if tn_key is None else jnp.maximum(tn_key, kf)
        tf = ff if tf is None else jnp.minimum(tf, ff)
    tn = unpack(px, tn_key)
    return jnp.where((tn <= tf) & (tn > px.near), tn_key, px.miss_key)


_HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, ELLIPSOID: _hit_ellipsoid, BOX: _hit_box, CYLINDER: _hit_cylinder,
        CAPSULE: _hit_capsule, MESH: _hit_mesh}


def nearest_keys(scene: CompiledScene, pg: jax.Array, Rg: jax.Array, eye: jax.Array, px: Pixels) -> jax.Array:
    """(V, H, W) int32 keys of the nearest hit of every pixel of every view (``px.miss_key`` where none).

    pg (G, 3) world centres and Rg (G, 3, 3) world rotations (columns = geom axes) of the visible geoms in slot
    order; eye (V, 3) camera centres."""
    # Per (geom, view): ray origin in the geom frame and local direction coefficients.
    ol = jnp.einsum("gji,vgj->gvi", Rg, eye[:, None, :] - pg[None], precision=_HI)  # (G,V,3)
    M = jnp.einsum("gji,vjk->gvik", Rg, px.Q, precision=_HI)  # (G,V,3,3): local dir_i = M[i,0] u + M[i,1] v + M[i,2]
    V, H, W = eye.shape[0], px.vv.shape[1], px.uu.shape[2]
    key = jnp.full((V, H, W), px.miss_key, i32)
    for s in range(len(scene.geom_ids)):  # static loop: XLA fuses the whole chain of min()s into one loop kernel
        typ = int(scene.types[s])
        p = jnp.asarray(scene.mesh_planes[s] if typ == MESH else scene.sizes[s], f32)
        key = jnp.minimum(key, _HIT[typ](px, ol[s], M[s], p, int(scene.prim_base[s])))
    return key
