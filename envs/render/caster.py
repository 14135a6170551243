"""``RayCaster``: a compiled scene plus one jitted render function, with input validation; ``render_scene`` is the
pure function it jits (rays -> nearest-hit keys -> shaded planes)."""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.render import intersect, shade
from envs.render.scene import LOOP_ORDER, TYPE_NAMES, CompiledScene, compile_scene
from gem3d_jax.errors import InputError
from gem3d_jax.geometry.camera import Rig, validate_resolution, validate_rig

f32 = jnp.float32


class Obs(NamedTuple):
    """rgb (..., V, H, W, 3) float32 in [0, 1]; depth (..., V, H, W) float32 metric z, 0 on a miss;
    seg (..., V, H, W) int32 MuJoCo geom id, -1 on a miss."""

    rgb: jax.Array
    depth: jax.Array
    seg: jax.Array


def _is_tracer(x) -> bool:
    """True for an abstract (traced) value, whose numbers cannot be validated."""
    tracer = getattr(jax.core, "Tracer", None)
    if tracer is not None:
        return isinstance(x, tracer)
    try:  # should jax.core.Tracer ever go away
        np.asarray(x)
        return False
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return True


def _materialize(x: jax.Array) -> jax.Array:
    """Identity that XLA must compute into a buffer: ``x`` passes through a while loop whose trip count
    depends on data (one trip at run time for a non-negative int32 ``x[0]``, zero otherwise; the body is
    an identity for every input). It stops XLA from fusing (and so duplicating) the whole geom loop into
    every consumer fusion of the key. ``lax.optimization_barrier`` does not stop XLA:CPU's fusion, and a
    loop with a known trip count of 1 (e.g. ``lax.map`` over a single view) is removed by XLA."""

    def cond(c):
        return c[0] < 1 - (c[1].reshape(-1)[0] >> 31)

    def body(c):
        i, v = c
        return i + 1, v | ((v >> 31) << 31)  # == v for every int32

    return jax.lax.while_loop(cond, body, (jnp.int32(0), x))[1]


def _ray_coefficients(K: jax.Array, c2w: jax.Array) -> jax.Array:
    """(V, 3, 3) Q = R K^-1 of upper-triangular intrinsics K (V, 3, 3) with last row (0, 0, 1) and poses c2w
    (V, 4, 4): the world ray direction of pixel (u, v) is Q @ (u, v, 1)."""
    Rc = c2w[:, :3, :3]
    fx, sk, cx, fy, cy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    Kinv = jnp.stack([
        jnp.stack([1.0 / fx, -sk / (fx * fy), (sk * cy - cx * fy) / (fx * fy)], -1),
        jnp.stack([zero, 1.0 / fy, -cy / fy], -1),
        jnp.stack([zero, zero, one], -1),
    ], -2)
    return jnp.matmul(Rc, Kinv, precision=jax.lax.Precision.HIGHEST)  # full f32 on GPU too (no TF32)


def render_scene(scene: CompiledScene, geom_xpos, geom_xmat, K, c2w, light_xpos, light_xdir, geom_rgba=None, *,
                 height: int, width: int) -> Obs:
    """Renders the V views (K (V, 3, 3), c2w (V, 4, 4)) of one scene (geom_xpos (ngeom, 3), geom_xmat (ngeom, 9) or
    (ngeom, 3, 3)); no validation (``RayCaster.render`` validates). Returns ``Obs`` (V, H, W, ...)."""
    H, W = height, width
    V = K.shape[0]
    sl = jnp.asarray(scene.geom_ids)
    pg = jnp.asarray(geom_xpos, f32)[sl]  # (G,3)
    Rg = jnp.asarray(geom_xmat, f32).reshape(-1, 3, 3)[sl]  # (G,3,3), columns = geom axes in world
    K = jnp.asarray(K, f32)
    c2w = jnp.asarray(c2w, f32)
    Rc, eye = c2w[:, :3, :3], c2w[:, :3, 3]
    Q = _ray_coefficients(K, c2w)
    px = intersect.pixels(Q, H, W, scene.kbits, scene.znear, scene.zfar)
    key = intersect.nearest_keys(scene, pg, Rg, eye, px)
    table = shade.primitive_table(scene, pg, Rg, geom_rgba)

    # The key is materialised once (see _materialize), then decoded and shaded view by view in a lax.map (smaller
    # temporaries: faster on CPU than shading all views at once; the map's outputs are planes, and stacking them to
    # (..., 3) outside it is a plain copy). A single view is split into two row blocks, because XLA removes a
    # one-trip loop and would then fuse the lighting into the channel-last stack (measured 1.5x slower).
    key = _materialize(key)
    nb = 2 if (V == 1 and H % 2 == 0) else 1
    hb = H // nb
    vv_b = (jnp.arange(hb, dtype=f32) + 0.5).reshape(1, hb, 1)
    mask, c3 = px.mask, intersect.c3

    def shade_block(args):
        key_v, eye_v, Q_v, Rc_v, row0 = args
        key_v, eye_v, Q_v, Rc_v = key_v[None], eye_v[None], Q_v[None], Rc_v[None]
        ident = key_v & mask
        t_v = jax.lax.bitcast_convert_type((key_v & px.nomask) | (mask >> 1), f32)  # middle of the bucket
        rows = vv_b + row0
        dws = [c3(Q_v[:, k, 0]) * px.uu + c3(Q_v[:, k, 1]) * rows + c3(Q_v[:, k, 2]) for k in range(3)]
        out = shade.shade(scene, t_v, ident, ident != mask, table, eye_v, Rc_v, dws, light_xpos, light_xdir)
        return tuple(x[0] for x in out)

    rep = (lambda x: jnp.repeat(x, nb, axis=0)) if nb > 1 else (lambda x: x)
    row0 = jnp.tile(jnp.arange(nb, dtype=f32) * hb, V)
    planes = jax.lax.map(shade_block, (key.reshape(V * nb, hb, W), rep(eye), rep(Q), rep(Rc), row0))
    r, g, b, depth, seg = (x.reshape(V, H, W) for x in planes)
    return Obs(rgb=jnp.stack([r, g, b], axis=-1), depth=depth, seg=seg)


class RayCaster:
    """Analytic ray caster of one MuJoCo model's visible geoms (see ``envs.render``).

    mj_model: mujoco.MjModel (numpy; the one MJX was built from). geom_groups: geom groups to draw
    (MuJoCo's default visual option draws 0, 1, 2). background: rgb of pixels that hit nothing.
    max_mesh_faces: most convex-hull face planes allowed per mesh (cost is linear in it).
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        *,
        geom_groups: Sequence[int] = (0, 1, 2),
        background: Sequence[float] = (0.0, 0.0, 0.0),
        max_mesh_faces: int = 64,
    ):
        self.scene = compile_scene(mj_model, geom_groups=geom_groups, background=background,
                                   max_mesh_faces=max_mesh_faces)
        self._jit = jax.jit(functools.partial(render_scene, self.scene), static_argnames=("height", "width"))

    @property
    def nprim(self) -> int:
        return self.scene.nprim

    def __repr__(self) -> str:
        types = self.scene.types
        counts = {TYPE_NAMES[t]: int((types == t).sum()) for t in LOOP_ORDER if (types == t).any()}
        return (f"RayCaster({len(self.scene.geom_ids)} geoms {counts}, {self.nprim} primitives, "
                f"{len(self.scene.lights)} lights)")

    def check_inputs(self, geom_xpos, geom_xmat, rig: Rig, height: int, width: int) -> None:
        """Raises InputError (a ValueError) on bad shapes or resolution, and, when the arrays are concrete, on a bad
        rig (naming the camera) or a non-finite geom pose (naming the geom). Traced values get the shape checks only:
        a NaN pose inside jit renders that geom as a miss or garbage, never an exception."""
        try:
            validate_resolution(height, width)
        except ValueError as e:
            raise InputError(str(e)) from None
        G = self.scene.ngeom_all
        if tuple(geom_xpos.shape) != (G, 3):
            raise InputError(f"geom_xpos must have shape ({G}, 3) for this model, got {tuple(geom_xpos.shape)}")
        if tuple(geom_xmat.shape) not in ((G, 9), (G, 3, 3)):
            raise InputError(f"geom_xmat must have shape ({G}, 9) or ({G}, 3, 3), got {tuple(geom_xmat.shape)}")
        K, c2w = rig.K, rig.cam2world
        if K.ndim != 3 or tuple(K.shape[1:]) != (3, 3) or c2w.ndim != 3 or tuple(c2w.shape[1:]) != (4, 4):
            raise InputError(f"rig must have K (V,3,3) and cam2world (V,4,4), got {tuple(K.shape)}, {tuple(c2w.shape)}")
        if not (_is_tracer(geom_xpos) or _is_tracer(geom_xmat)):
            for name, a in (("geom_xpos", geom_xpos), ("geom_xmat", geom_xmat)):
                bad = ~np.isfinite(np.asarray(a, np.float64).reshape(G, -1)).all(1)
                if bad.any():
                    raise InputError(f"{name} of geom {int(np.argmax(bad))} (MuJoCo geom id) is not finite")
        if not (_is_tracer(K) or _is_tracer(c2w)):
            Kn = np.asarray(K, np.float64)
            try:
                validate_rig(Kn, np.asarray(c2w, np.float64))
            except ValueError as e:
                raise InputError(str(e)) from None
            for v in range(Kn.shape[0]):
                if np.abs(Kn[v, 2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(Kn[v, 1, 0]) > 1e-9:
                    raise InputError(
                        f"camera {v}: K must be upper triangular with last row (0, 0, 1), got {Kn[v].tolist()}"
                    )

    def render(
        self,
        geom_xpos: jax.Array,
        geom_xmat: jax.Array,
        rig: Rig,
        height: int,
        width: int,
        *,
        light_xpos: jax.Array | None = None,
        light_xdir: jax.Array | None = None,
        geom_rgba: jax.Array | None = None,
    ) -> Obs:
        """Renders the V views of ``rig`` of one scene.

        geom_xpos: (ngeom, 3) world metres; geom_xmat: (ngeom, 3, 3) or (ngeom, 9) row-major rotations
        (as in mjx.Data / MjData). light_xpos, light_xdir: optional (nlight, 3) world light poses
        (mjx.Data.light_xpos / light_xdir) for lights that move; by default the model's lights at qpos0.
        geom_rgba: optional (ngeom, 4) per-scene colours (e.g. a task's colour variations) replacing the
        model's; alpha is ignored (visibility is fixed when the caster is built).
        Returns Obs(rgb (V,H,W,3), depth (V,H,W), seg (V,H,W)). jit / vmap freely; the rig's values are
        validated only when they are concrete (shapes and the resolution always).
        """
        self.check_inputs(geom_xpos, geom_xmat, rig, height, width)
        sc = self.scene
        if (light_xpos is None) != (light_xdir is None):
            raise InputError("pass both light_xpos and light_xdir, or neither")
        if light_xpos is None:
            light_xpos, light_xdir = sc.default_light_xpos, sc.default_light_xdir
        for nm, a in (("light_xpos", light_xpos), ("light_xdir", light_xdir)):
            if tuple(a.shape) != (sc.model_nlight, 3):
                raise InputError(f"{nm} must have shape ({sc.model_nlight}, 3), got {tuple(a.shape)}")
        if geom_rgba is not None and tuple(geom_rgba.shape) != (sc.ngeom_all, 4):
            raise InputError(f"geom_rgba must have shape ({sc.ngeom_all}, 4), got {tuple(geom_rgba.shape)}")
        return self._jit(geom_xpos, geom_xmat, rig.K, rig.cam2world, light_xpos, light_xdir, geom_rgba,
                         height=height, width=width)
