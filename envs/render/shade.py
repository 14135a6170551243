"""Shading of the ray caster: normals and MuJoCo's fixed-function OpenGL lighting per pixel (pure jnp).

Each pixel gathers its primitive's row of a small per-scene table (``primitive_table``) and computes its normal
with one formula for every type, ``n = M (q - clamp(q.a, -h, h) a) + n0`` with ``q`` the hit point relative to the
geom centre (sphere: M = I; capsule: M = I, h = half length; cylinder side: M = I - a a^T; ellipsoid:
M = R diag(1/s^2) R^T; flat faces: M = 0, n0 = the face normal), then the lighting: colour = rgb * (emission +
global ambient + sum_l f_l (ambient_l + diffuse_l max(n . L, 0))) + specular * sum_l f_l specular_l (n . h)^shininess
(Blinn-Phong with a local viewer), f_l = attenuation * spot factor. No (pixels x geoms) array is ever formed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.render.scene import CompiledScene

_HI = jax.lax.Precision.HIGHEST  # full f32 on GPU too (no TF32): see envs/render/intersect.py

f32 = jnp.float32


def primitive_table(scene: CompiledScene, pg: jax.Array, Rg: jax.Array, geom_rgba: jax.Array | None) -> jax.Array:
    """(P, 23) per-scene rows of the primitives: world centre c (3), M_w = R M R^T as 6 symmetric entries, axis
    a = R z (3), n0_w = R n0 (3), then the static columns h, rgb (3), emission, specular, shininess, geom id.

    pg (G, 3), Rg (G, 3, 3): the visible geoms' world poses in slot order; geom_rgba: optional (ngeom, 4) per-scene
    colours replacing the model's rgb."""
    Rp, cp = Rg[scene.prim_slot], pg[scene.prim_slot]
    Mw = jnp.einsum("pij,pjk,plk->pil", Rp, jnp.asarray(scene.prim_M, f32), Rp, precision=_HI)
    n0w = jnp.einsum("pij,pj->pi", Rp, jnp.asarray(scene.prim_n0, f32), precision=_HI)
    Msym = jnp.stack([Mw[:, 0, 0], Mw[:, 0, 1], Mw[:, 0, 2], Mw[:, 1, 1], Mw[:, 1, 2], Mw[:, 2, 2]], -1)
    static = jnp.asarray(scene.prim_static)
    if geom_rgba is not None:  # per-scene colours: columns 1:4 of the static table are the primitives' rgb
        rgb = jnp.asarray(geom_rgba, f32)[jnp.asarray(scene.geom_ids[scene.prim_slot]), :3]
        static = jnp.concatenate([static[:, :1], rgb, static[:, 4:]], axis=1)
    return jnp.concatenate([cp, Msym, Rp[:, :, 2], n0w, static], axis=1)


def shade(scene: CompiledScene, t, ident, hit, table, eye, Rc, dws, light_xpos, light_xdir) -> tuple:
    """(r, g, b, depth, seg) planes (V, H, W) of the hit pixels.

    t: z-depth, ident: primitive id, hit: bool, all (V, H, W); table (P, 23) from ``primitive_table``; eye (V, 3)
    camera centres; Rc (V, 3, 3) camera rotations; dws: 3 world ray-direction planes (V, H, W); light_xpos,
    light_xdir (nlight, 3) world light poses. Misses get the background, depth 0 and seg -1."""
    idx = jnp.clip(ident, 0, table.shape[0] - 1)
    col = [table[:, k][idx] for k in range(table.shape[1])]
    c, Ms, a, n0 = col[0:3], col[3:9], col[9:12], col[12:15]
    h, rgb_g, emis, spec_g, shin, gid = col[15], col[16:19], col[19], col[20], col[21], col[22]
    ex, ey, ez = (eye[:, k, None, None] for k in range(3))
    px, py, pz = ex + t * dws[0], ey + t * dws[1], ez + t * dws[2]  # world hit point
    qx, qy, qz = px - c[0], py - c[1], pz - c[2]
    s = jnp.clip(qx * a[0] + qy * a[1] + qz * a[2], -h, h)
    qx, qy, qz = qx - s * a[0], qy - s * a[1], qz - s * a[2]
    wx = Ms[0] * qx + Ms[1] * qy + Ms[2] * qz + n0[0]  # M is symmetric (R M R^T, M symmetric)
    wy = Ms[1] * qx + Ms[3] * qy + Ms[4] * qz + n0[1]
    wz = Ms[2] * qx + Ms[4] * qy + Ms[5] * qz + n0[2]
    inv_n = jax.lax.rsqrt(jnp.maximum(wx * wx + wy * wy + wz * wz, 1e-30))
    wx, wy, wz = wx * inv_n, wy * inv_n, wz * inv_n

    nch = 1 if scene.grey else 3
    acc = [emis + scene.global_ambient for _ in range(nch)]
    spec_acc = [0.0] * nch
    if scene.use_specular:
        vx, vy, vz = ex - px, ey - py, ez - pz
        iv = jax.lax.rsqrt(jnp.maximum(vx * vx + vy * vy + vz * vz, 1e-30))
        vx, vy, vz = vx * iv, vy * iv, vz * iv
    lpos = jnp.asarray(light_xpos, f32)
    ldir = jnp.asarray(light_xdir, f32)
    fwd = Rc[:, :, 2]  # (V,3) camera forward
    for L in scene.lights:
        factor = None
        if L.kind == "head":
            Lx, Ly, Lz = (-fwd[:, k, None, None] for k in range(3))
        elif L.kind == "dir":
            dvec = -ldir[L.model_index]
            dvec = dvec * jax.lax.rsqrt(jnp.maximum(jnp.sum(dvec * dvec), 1e-30))
            Lx, Ly, Lz = dvec[0], dvec[1], dvec[2]
        else:
            lp = lpos[L.model_index]
            Lx, Ly, Lz = lp[0] - px, lp[1] - py, lp[2] - pz
            dist2 = Lx * Lx + Ly * Ly + Lz * Lz
            il = jax.lax.rsqrt(jnp.maximum(dist2, 1e-30))
            Lx, Ly, Lz = Lx * il, Ly * il, Lz * il
            a0, a1, a2 = (float(x) for x in L.attenuation)
            if (a0, a1, a2) != (1.0, 0.0, 0.0):
                factor = 1.0 / (a0 + a1 * (dist2 * il) + a2 * dist2)
            if L.cos_cutoff > -1.0:
                sd = ldir[L.model_index]
                sd = sd * jax.lax.rsqrt(jnp.maximum(jnp.sum(sd * sd), 1e-30))
                cosang = jnp.maximum(-(Lx * sd[0] + Ly * sd[1] + Lz * sd[2]), 0.0)
                e = float(L.exponent)
                powed = cosang ** int(e) if e.is_integer() else jnp.power(cosang, e)
                spot = jnp.where(cosang >= L.cos_cutoff, powed, 0.0)
                factor = spot if factor is None else factor * spot
        ndl = jnp.maximum(wx * Lx + wy * Ly + wz * Lz, 0.0)
        for ch in range(nch):
            term = float(L.ambient[ch]) + float(L.diffuse[ch]) * ndl
            acc[ch] = acc[ch] + (term if factor is None else factor * term)
        if scene.use_specular and np.any(L.specular > 0):
            hx, hy, hzz = Lx + vx, Ly + vy, Lz + vz
            ih = jax.lax.rsqrt(jnp.maximum(hx * hx + hy * hy + hzz * hzz, 1e-30))
            ndh = jnp.maximum((wx * hx + wy * hy + wz * hzz) * ih, 1e-30)
            sp = jnp.where(ndl > 0, jnp.exp(shin * jnp.log(ndh)), 0.0)
            sp = sp if factor is None else sp * factor
            for ch in range(nch):
                spec_acc[ch] = spec_acc[ch] + float(L.specular[ch]) * sp
    chans = []
    for ch in range(3):
        k = 0 if scene.grey else ch
        v = rgb_g[ch] * acc[k]
        if scene.use_specular:
            v = v + spec_g * spec_acc[k]
        chans.append(jnp.where(hit, jnp.clip(v, 0.0, 1.0), float(scene.background[ch])))
    depth = jnp.where(hit, t, 0.0)
    seg = jnp.where(hit, gid.astype(jnp.int32), -1)
    return (*chans, depth, seg)
