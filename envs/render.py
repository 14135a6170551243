"""Pure-JAX RGB-D + segmentation renderer of MuJoCo scenes: an analytic ray caster.

``RayCaster(mj_model)`` is built once from a ``mujoco.MjModel`` (numpy) and stores everything that
does not move: which geoms are visible, their types, sizes and colours, the half-spaces of convex
meshes and the lights. ``RayCaster.render(geom_xpos, geom_xmat, rig, height, width)`` then casts one
ray per pixel for every camera of a ``Rig`` against the geoms at the given poses (``mjx.Data`` or
``mujoco.MjData`` ``geom_xpos`` / ``geom_xmat``) and returns ``Obs(rgb, depth, seg)``. It is pure
JAX: jit it, vmap it over scenes and over rigs; the same code runs on CPU and GPU.

Conventions (envs/cameras.py): OpenCV cameras, pixel (i, j) samples image point (j + 0.5, i + 0.5);
the ray of a pixel is ``d = R K^-1 (u, v, 1)``, whose camera z component is 1, so the ray parameter
of a hit *is* its metric z-depth. Depth is 0 and seg is -1 where nothing was hit; seg holds MuJoCo
geom ids.

What is matched against MuJoCo's OpenGL renderer (``mujoco.Renderer``; tests/test_render.py):

- Geometry: plane (finite ``size[0:2]`` half extents; a size of 0 is infinite in that direction, as
  MuJoCo draws it; visible from its front (+z) side only: MuJoCo draws a plane seen from behind 30 %
  transparent, which we do not), sphere, capsule, ellipsoid, cylinder, box, and convex meshes as the
  intersection of their convex hull's face planes. Intersections are exact; MuJoCo's GL draws curved
  geoms as polygons (``visual/quality`` numslices x numstacks), which differ from the exact surface by
  up to ~0.5 % of the radius. Hits nearer than MuJoCo's near plane or farther than its far plane
  (``vis.map.znear / zfar * stat.extent``) are clipped as in GL.
- Colour: the fixed-function OpenGL lighting that MuJoCo's classic renderer sets up: material ambient =
  diffuse = the geom's rgb (the material's rgba when the geom has a material and its own rgba is
  MuJoCo's default 0.5 0.5 0.5 1), emission = material emission * rgb, specular = material specular
  with exponent 128 * shininess (Blinn-Phong, local viewer); the headlight (``vis.headlight``) is a
  directional light along the camera's view direction; model lights are directional or spot lights (GL
  spot cutoff / exponent, attenuation 1 / (a0 + a1 d + a2 d^2) on all of a spot light's terms; a
  cutoff above 90 degrees means no cone, as GL rejects it and keeps its default); the global ambient
  is 0.3 only when there is no light at all; like GL, at most 8 lights are used (the headlight
  first). Lighting is evaluated per pixel; GL evaluates it per vertex and interpolates
  (Gouraud), which is the same for directional lights on flat faces and close elsewhere.
- Not modelled: shadows, reflections, textures, fog/haze, skybox, transparency (alpha < 1 is drawn
  opaque), smoothed vertex normals of meshes (hull faces are shaded flat; MuJoCo smooths across mesh
  edges where a vertex normal is within ~37 degrees of the face normal). Unsupported geom types
  (hfield, SDF, non-convex meshes, meshes with more than ``max_mesh_faces`` hull faces) and light types
  (point, image: MuJoCo 3.17's classic renderer does not position them) raise ValueError at
  construction.

Performance design. Rays are generated from pixel indices inside the computation (no stored ray
arrays). Every per-pixel quantity of a geom is an affine function of the pixel coordinates (u, v)
whose coefficients are precomputed per (view, geom), so a geom costs a few FMAs plus one or two
sqrt/div per pixel. Per pixel only ONE int32 is carried over the geoms: the nearest hit's depth bits
with the low ``kbits`` mantissa bits replaced by a primitive id (a geom, or one face of a box,
cylinder or mesh), so "nearest hit wins" is a single ``min`` and XLA fuses each step into one loop
(carrying two values makes XLA:CPU duplicate the loop into several fusions; expensive ops such as
divisions and square roots are written so that each result has one use, which lets XLA fuse them).
The geoms are a static Python loop (the program grows linearly with the number of geoms; a
``lax.scan`` per geom type was tried and defeats XLA:CPU's fusion). The key then passes through a
one-trip while loop that XLA cannot remove (``_materialize``), so that it is computed once, and is
decoded and shaded view by view in a ``lax.map``. Each pixel gathers its
primitive's row of a small per-scene table and computes its normal with one formula for every type,
``n = M (q - clamp(q.a, -h, h) a) + n0`` with ``q`` the hit point relative to the geom centre (sphere:
M = I; capsule: M = I, h = half length; cylinder side: M = I - a a^T; ellipsoid: M = R diag(1/s^2) R^T;
flat faces: M = 0, n0 = the face normal), then the lighting. No (pixels x geoms)
array is ever formed. The returned depth keeps 23 - kbits mantissa bits (relative resolution
2^-(23 - kbits), e.g. 3e-5 for ~200 primitives, i.e. 30 um at 1 m; the middle of the bucket is returned).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.cameras import Rig, validate_resolution, validate_rig

# MuJoCo geom type codes (mjtGeom).
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH, SDF = range(9)
_TYPE_NAMES = {int(v): k.replace("mjGEOM_", "").lower() for k, v in mujoco.mjtGeom.__members__.items()}
_SUPPORTED = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH)
_LOOP_ORDER = (PLANE, BOX, SPHERE, CAPSULE, CYLINDER, ELLIPSOID, MESH)
# Primitive ids per geom: one per flat face (box 6: +x -x +y -y +z -z; cylinder: side, +z cap, -z cap;
# mesh: one per hull face), one for each curved geom.
_NPRIM = {PLANE: 1, SPHERE: 1, CAPSULE: 1, ELLIPSOID: 1, BOX: 6, CYLINDER: 3}

_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_GL_MAX_LIGHTS = 8  # fixed-function OpenGL has GL_LIGHT0..GL_LIGHT7; MuJoCo's headlight comes first.
_MAX_KEY_BITS = 12  # ids share the float mantissa with depth: 12 bits leave 2^-11 relative depth steps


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


def _geom_name(m: mujoco.MjModel, i: int) -> str:
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)
    return f"geom {i} ({name!r})" if name else f"geom {i}"


def _hull_planes(verts: np.ndarray, faces: np.ndarray, label: str, max_faces: int) -> np.ndarray:
    """(F, 4) outward unit planes (n, h), n . x <= h inside, of the convex mesh ``verts`` (N,3) with
    triangles ``faces`` (T,3). Raises ValueError if the mesh is not convex or has more than
    ``max_faces`` distinct face planes. Coplanar triangles are merged into one plane."""
    verts = np.asarray(verts, np.float64)
    centre = verts.mean(0)
    scale = float(np.abs(verts - centre).max()) or 1.0
    tol = 1e-5 * scale
    planes: list[np.ndarray] = []
    # A convex mesh's triangles all lie on its hull, so they are the candidate planes.
    for tri in faces:
        a, b, c = verts[tri]
        n = np.cross(b - a, c - a)
        ln = np.linalg.norm(n)
        if ln < 1e-12 * scale * scale:
            continue  # degenerate triangle
        n = n / ln
        h = float(n @ a)
        if n @ centre > h:  # point it outwards
            n, h = -n, -h
        out = float((verts @ n - h).max())
        if out > tol:
            raise ValueError(
                f"{label}: mesh is not convex (a vertex lies {out:.3g} m outside the plane of one of its "
                "triangles); the ray caster renders convex meshes only"
            )
        if not any(np.abs(p[:3] - n).max() < 1e-4 and abs(p[3] - h) < tol for p in planes):
            planes.append(np.concatenate([n, [h]]))
    if len(planes) < 4:
        raise ValueError(f"{label}: mesh has fewer than 4 face planes (flat or degenerate)")
    if len(planes) > max_faces:
        raise ValueError(
            f"{label}: convex mesh has {len(planes)} face planes > max_mesh_faces={max_faces}; simplify it "
            "(e.g. <mesh maxhullvert=...>) or raise max_mesh_faces"
        )
    return np.stack(planes)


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


class _Light(NamedTuple):
    kind: str  # "head", "dir", "spot"
    pos: np.ndarray
    dir: np.ndarray
    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    attenuation: np.ndarray
    cos_cutoff: float  # -1: no cone
    exponent: float
    model_index: int  # index into the model's lights, -1 for the headlight


class RayCaster:
    """Analytic ray caster of one MuJoCo model's visible geoms (see the module docstring).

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
        m = mj_model
        self.ngeom_all = int(m.ngeom)
        bg = np.asarray(background, np.float32)
        if bg.shape != (3,) or not np.all(np.isfinite(bg)):
            raise ValueError(f"background must be 3 finite floats, got {background!r}")
        self.background = bg
        groups = set(int(g) for g in geom_groups)

        # Effective colours: MuJoCo uses the material's rgba when the geom has a material and its own
        # rgba was left at the default (0.5 0.5 0.5 1); emission, specular, shininess come from the
        # material (MuJoCo's defaults 0, 0.5, 0.5 without one).
        ids, rgba, emission, specular, shininess = [], [], [], [], []
        for i in range(m.ngeom):
            matid = int(m.geom_matid[i])
            c = np.asarray(m.geom_rgba[i], np.float32)
            if matid >= 0 and np.allclose(c, _DEFAULT_GEOM_RGBA):
                c = np.asarray(m.mat_rgba[matid], np.float32)
            if int(m.geom_group[i]) not in groups or c[3] <= 0:
                continue
            t = int(m.geom_type[i])
            if t not in _SUPPORTED:
                raise ValueError(
                    f"{_geom_name(m, i)}: geom type {_TYPE_NAMES.get(t, t)!r} is not supported by the ray caster "
                    f"(supported: {[_TYPE_NAMES[s] for s in _SUPPORTED]}); move it to a hidden geom group or remove it"
                )
            ids.append(i)
            rgba.append(c)
            emission.append(float(m.mat_emission[matid]) if matid >= 0 else 0.0)
            specular.append(float(m.mat_specular[matid]) if matid >= 0 else 0.5)
            shininess.append(float(m.mat_shininess[matid]) if matid >= 0 else 0.5)
        if not ids:
            raise ValueError(f"no visible geoms in groups {sorted(groups)}")
        ids_arr = np.asarray(ids, np.int64)
        types = m.geom_type[ids_arr].astype(np.int64)
        order = np.concatenate([np.nonzero(types == t)[0] for t in _LOOP_ORDER])
        # Slots: the visible geoms, grouped by type in _LOOP_ORDER.
        self.geom_ids = ids_arr[order]
        self.types = types[order]
        self.sizes = m.geom_size[self.geom_ids].astype(np.float64)
        self.rgba = np.stack(rgba)[order].astype(np.float32)
        self.emission = np.asarray(emission, np.float32)[order]
        self.specular = np.asarray(specular, np.float32)[order]
        self.shininess = np.asarray(shininess, np.float32)[order]
        G = len(self.geom_ids)

        # Convex meshes: hull planes in the geom frame (MuJoCo stores mesh vertices in the geom frame).
        self.mesh_planes: dict[int, np.ndarray] = {}
        for s in range(G):
            if self.types[s] == MESH:
                gi = int(self.geom_ids[s])
                mid = int(m.geom_dataid[gi])
                va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
                fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
                mname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, mid)
                self.mesh_planes[s] = _hull_planes(
                    m.mesh_vert[va : va + vn], m.mesh_face[fa : fa + fn], f"{_geom_name(m, gi)}, mesh {mname!r}",
                    max_mesh_faces,
                )

        # Primitive ids and their static shading data: for each primitive the slot of its geom and, in
        # the geom frame, M (3x3), the axis clamp half length h and the constant normal n0 of
        # n = M (q - clamp(q.z, -h, h) z) + n0 (see _shade).
        prim_slot, prim_M, prim_h, prim_n0 = [], [], [], []
        self.prim_base = np.zeros(G, np.int64)
        zero3, eye3 = np.zeros((3, 3)), np.eye(3)
        for s in range(G):
            t, sz = self.types[s], self.sizes[s]
            self.prim_base[s] = len(prim_slot)
            if t == PLANE:
                entries = [(zero3, 0.0, (0, 0, 1))]
            elif t == SPHERE:
                entries = [(eye3, 0.0, (0, 0, 0))]
            elif t == CAPSULE:
                entries = [(eye3, sz[1], (0, 0, 0))]
            elif t == ELLIPSOID:
                entries = [(np.diag(1.0 / sz**2), 0.0, (0, 0, 0))]
            elif t == BOX:
                entries = [(zero3, 0.0, sgn * np.eye(3)[ax]) for ax in range(3) for sgn in (1.0, -1.0)]
            elif t == CYLINDER:
                side = np.diag([1.0, 1.0, 0.0])
                entries = [(side, 0.0, (0, 0, 0)), (zero3, 0.0, (0, 0, 1)), (zero3, 0.0, (0, 0, -1))]
            else:  # MESH
                entries = [(zero3, 0.0, p[:3]) for p in self.mesh_planes[s]]
            for M_, h_, n0 in entries:
                prim_slot.append(s)
                prim_M.append(np.asarray(M_, np.float64))
                prim_h.append(h_)
                prim_n0.append(np.asarray(n0, np.float64))
        nprim = len(prim_slot)
        self._kbits = max(1, int(math.ceil(math.log2(nprim + 1))))  # all-ones id = miss
        if self._kbits > _MAX_KEY_BITS:
            raise ValueError(
                f"{nprim} primitives (geoms + box/cylinder/mesh faces) exceed the packed key's {2**_MAX_KEY_BITS - 1}; "
                "use fewer or simpler meshes"
            )
        self._prim_slot = np.asarray(prim_slot, np.int32)
        self._prim_M = np.stack(prim_M)
        self._prim_n0 = np.stack(prim_n0)
        ps = self._prim_slot
        # Static table columns: h, rgb (3), emission, specular, min(128 shininess, 128), MuJoCo geom id.
        self._prim_static = np.concatenate(
            [np.asarray(prim_h)[:, None], self.rgba[ps, :3], self.emission[ps, None], self.specular[ps, None],
             np.minimum(128.0 * self.shininess[ps, None], 128.0), self.geom_ids[ps, None].astype(np.float64)],
            axis=1,
        ).astype(np.float32)
        self.nprim = nprim

        # Lights in MuJoCo's scene order: headlight, then the active model lights.
        lights: list[_Light] = []
        hl = m.vis.headlight
        if hl.active:
            z3 = np.zeros(3)
            lights.append(_Light("head", z3, z3, np.array(hl.ambient, np.float64), np.array(hl.diffuse, np.float64),
                                 np.array(hl.specular, np.float64), np.array([1.0, 0.0, 0.0]), -1.0, 0.0, -1))
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        for li in range(m.nlight):
            if not m.light_active[li]:
                continue
            lt = int(m.light_type[li])
            lname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_LIGHT, li)
            if lt not in (int(mujoco.mjtLightType.mjLIGHT_SPOT), int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)):
                tn = {2: "point", 3: "image"}.get(lt, str(lt))
                raise ValueError(
                    f"light {li} ({lname!r}): type {tn!r} is not supported (MuJoCo's classic OpenGL renderer, our "
                    "ground truth, does not position it); use a spot or directional light"
                )
            directional = lt == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
            # OpenGL accepts spot cutoffs in [0, 90] (or 180) and exponents in [0, 128]; MuJoCo passes the
            # model's values through, so GL keeps its defaults (no cone, exponent 0) for others: measured.
            cutoff = float(m.light_cutoff[li])
            cutoff = 180.0 if cutoff > 90.0 else cutoff
            exponent = float(m.light_exponent[li])
            exponent = 0.0 if not 0.0 <= exponent <= 128.0 else exponent
            lights.append(_Light(
                "dir" if directional else "spot",
                np.array(d.light_xpos[li], np.float64), np.array(d.light_xdir[li], np.float64),
                np.array(m.light_ambient[li], np.float64), np.array(m.light_diffuse[li], np.float64),
                np.array(m.light_specular[li], np.float64), np.array(m.light_attenuation[li], np.float64),
                -1.0 if (directional or cutoff >= 180.0) else math.cos(math.radians(cutoff)),
                exponent, li,
            ))
        self.lights = lights[:_GL_MAX_LIGHTS]
        self.global_ambient = 0.0 if lights else 0.3
        self.model_nlight = int(m.nlight)
        self._default_light_xpos = np.asarray(d.light_xpos, np.float32).reshape(-1, 3)
        self._default_light_xdir = np.asarray(d.light_xdir, np.float32).reshape(-1, 3)
        self.znear = float(m.vis.map.znear * m.stat.extent)
        self.zfar = float(m.vis.map.zfar * m.stat.extent)
        self._use_specular = bool(np.any(self.specular > 0) and any(np.any(L.specular > 0) for L in self.lights))
        # Grey lights (equal channels): one lighting sum serves the three colour channels.
        self._grey = all(
            np.ptp(L.ambient) == 0 and np.ptp(L.diffuse) == 0 and np.ptp(L.specular) == 0 for L in self.lights
        )
        self._jit = jax.jit(self._render_impl, static_argnames=("height", "width"))

    # ------------------------------------------------------------------------------------------------
    def __repr__(self) -> str:
        counts = {_TYPE_NAMES[t]: int((self.types == t).sum()) for t in _LOOP_ORDER if (self.types == t).any()}
        return f"RayCaster({len(self.geom_ids)} geoms {counts}, {self.nprim} primitives, {len(self.lights)} lights)"

    def check_inputs(self, geom_xpos, geom_xmat, rig: Rig, height: int, width: int) -> None:
        """Raises ValueError on bad shapes, resolution or (when its arrays are concrete) a bad rig."""
        validate_resolution(height, width)
        G = self.ngeom_all
        if tuple(geom_xpos.shape) != (G, 3):
            raise ValueError(f"geom_xpos must have shape ({G}, 3) for this model, got {tuple(geom_xpos.shape)}")
        if tuple(geom_xmat.shape) not in ((G, 9), (G, 3, 3)):
            raise ValueError(f"geom_xmat must have shape ({G}, 9) or ({G}, 3, 3), got {tuple(geom_xmat.shape)}")
        K, c2w = rig.K, rig.cam2world
        if K.ndim != 3 or tuple(K.shape[1:]) != (3, 3) or c2w.ndim != 3 or tuple(c2w.shape[1:]) != (4, 4):
            raise ValueError(f"rig must have K (V,3,3) and cam2world (V,4,4), got {tuple(K.shape)}, {tuple(c2w.shape)}")
        if not (_is_tracer(K) or _is_tracer(c2w)):
            Kn = np.asarray(K, np.float64)
            validate_rig(Kn, np.asarray(c2w, np.float64))
            for v in range(Kn.shape[0]):
                if np.abs(Kn[v, 2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(Kn[v, 1, 0]) > 1e-9:
                    raise ValueError(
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
        Returns Obs(rgb (V,H,W,3), depth (V,H,W), seg (V,H,W)). jit / vmap freely; the rig's values are
        validated only when they are concrete (shapes and the resolution always).validated only when they are concrete (shapes and the resolution always).
        geom_rgba: optional (ngeom, 4) per-scene colours (e.g. a task's colour variations) replacing the
        model's; alpha is ignored (visibility is fixed when the caster is built).
        """
        self.check_inputs(geom_xpos, geom_xmat, rig, height, width)
        if (light_xpos is None) != (light_xdir is None):
            raise ValueError("pass both light_xpos and light_xdir, or neither")
        if light_xpos is None:
            light_xpos, light_xdir = self._default_light_xpos, self._default_light_xdir
        for nm, a in (("light_xpos", light_xpos), ("light_xdir", light_xdir)):
            if tuple(a.shape) != (self.model_nlight, 3):
                raise ValueError(f"{nm} must have shape ({self.model_nlight}, 3), got {tuple(a.shape)}")
        if geom_rgba is not None and tuple(geom_rgba.shape) != (self.ngeom_all, 4):
            raise ValueError(f"geom_rgba must have shape ({self.ngeom_all}, 4), got {tuple(geom_rgba.shape)}")
        return self._jit(geom_xpos, geom_xmat, rig.K, rig.cam2world, light_xpos, light_xdir, geom_rgba,
                         height=height, width=width)

    # ------------------------------------------------------------------------------------------------
    def _render_impl(self, geom_xpos, geom_xmat, K, c2w, light_xpos, light_xdir, geom_rgba=None, *, height: int,
                     width: int) -> Obs:
        f32, i32 = jnp.float32, jnp.int32
        H, W = height, width
        V = K.shape[0]
        sl = jnp.asarray(self.geom_ids)
        pg = jnp.asarray(geom_xpos, f32)[sl]  # (G,3)
        Rg = jnp.asarray(geom_xmat, f32).reshape(-1, 3, 3)[sl]  # (G,3,3), columns = geom axes in world
        K = jnp.asarray(K, f32)
        c2w = jnp.asarray(c2w, f32)
        Rc, eye = c2w[:, :3, :3], c2w[:, :3, 3]

        # K^-1 of an upper-triangular K with last row (0, 0, 1).
        fx, sk, cx, fy, cy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
        zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
        Kinv = jnp.stack([
            jnp.stack([1.0 / fx, -sk / (fx * fy), (sk * cy - cx * fy) / (fx * fy)], -1),
            jnp.stack([zero, 1.0 / fy, -cy / fy], -1),
            jnp.stack([zero, zero, one], -1),
        ], -2)
        Q = Rc @ Kinv  # (V,3,3): world ray direction = Q @ (u, v, 1)
        # Per (geom, view): ray origin in the geom frame and local direction coefficients.
        ol = jnp.einsum("gji,vgj->gvi", Rg, eye[:, None, :] - pg[None])  # (G,V,3)
        M = jnp.einsum("gji,vjk->gvik", Rg, Q)  # (G,V,3,3): local dir_i = M[i,0] u + M[i,1] v + M[i,2]

        uu = (jnp.arange(W, dtype=f32) + 0.5).reshape(1, 1, W)
        vv = (jnp.arange(H, dtype=f32) + 0.5).reshape(1, H, 1)

        def c3(x):  # (V,) -> (V,1,1)
            return x[:, None, None]

        def lin(coef):  # (V,3) -> (V,H,W): coef0 u + coef1 v + coef2
            return c3(coef[:, 0]) * uu + c3(coef[:, 1]) * vv + c3(coef[:, 2])

        mask = (1 << self._kbits) - 1
        nomask = jnp.int32(~mask)
        miss_key = jnp.int32(np.float32(self.zfar).view(np.int32) | mask)
        near = self.znear
        inf = jnp.float32(jnp.inf)
        key_eps = 2.0 ** (self._kbits - 22)  # twice the relative truncation of a depth in the key

        def pack(t, ident):  # positive floats order like their int32 bits
            return (jax.lax.bitcast_convert_type(t, i32) & nomask) | ident

        def unpack(k):
            return jax.lax.bitcast_convert_type(k & nomask, f32)

        def sq_norm_dir():
            dw = [lin(Q[:, k]) for k in range(3)]
            return dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]

        def intersect(typ, o, Mg, p, base):
            """Candidate key (V,H,W) of one geom of type ``typ``: o (V,3) origin, Mg (V,3,3) direction
            coefficients (both in the geom frame), p its static parameters, base its first primitive id."""
            if typ == PLANE:
                # Tests are written without the quotient t = -oz / dz (dz < 0), so that the division has a
                # single use (see the module docstring): t > near <=> oz > -near dz; finite extents:
                # x_hit = (ox dz - oz dx) / dz; a size of 0 is infinite.
                dz = lin(Mg[:, 2])
                oz = c3(o[:, 2])
                ok = (dz < 0) & (oz > -near * dz)
                for ax in range(2):
                    inside = jnp.abs(c3(o[:, ax]) * dz - oz * lin(Mg[:, ax])) <= -p[ax] * dz
                    ok &= inside | (p[ax] <= 0)
                return jnp.where(ok, pack(-oz / dz, base), miss_key)
            if typ == SPHERE:
                bcoef = jnp.einsum("vik,vi->vk", Mg, o)  # b = o . d
                b = lin(bcoef)
                aw = sq_norm_dir()
                disc = b * b - aw * c3(jnp.sum(o * o, -1) - p[0] * p[0])
                num = -b - jnp.sqrt(jnp.maximum(disc, 0.0))  # t = num / aw, aw > 0
                return jnp.where((disc >= 0) & (num > near * aw), pack(num / aw, base), miss_key)
            if typ == ELLIPSOID:
                isz = 1.0 / p
                os_ = o * isz
                dx, dy, dzz = (lin(Mg[:, k] * isz[k]) for k in range(3))
                ae = dx * dx + dy * dy + dzz * dzz
                b = c3(os_[:, 0]) * dx + c3(os_[:, 1]) * dy + c3(os_[:, 2]) * dzz
                disc = b * b - ae * c3(jnp.sum(os_ * os_, -1) - 1.0)
                num = -b - jnp.sqrt(jnp.maximum(disc, 0.0))  # t = num / ae, ae > 0
                return jnp.where((disc >= 0) & (num > near * ae), pack(num / ae, base), miss_key)
            if typ == BOX:
                # Entry = the last of the three entering slab planes; it is a hit if the entry point is
                # inside all three slabs (one division per axis instead of two). tn is truncated to the
                # key's precision, so the slab test allows that much slack.
                tn_key = None
                for ax in range(3):
                    dax = lin(Mg[:, ax])
                    pos = dax >= 0
                    lo = -(c3(o[:, ax]) + jnp.where(pos, p[ax], -p[ax])) / dax  # the -s face when dax >= 0
                    k_ax = pack(lo, base + 2 * ax + pos.astype(i32))
                    tn_key = k_ax if tn_key is None else jnp.maximum(tn_key, k_ax)
                tn = unpack(tn_key)
                ok = tn > near
                for ax in range(3):
                    step = tn * lin(Mg[:, ax])
                    ok &= jnp.abs(c3(o[:, ax]) + step) <= p[ax] + key_eps * jnp.abs(step)
                return jnp.where(ok, tn_key, miss_key)
            if typ in (CYLINDER, CAPSULE):
                r, h = p[0], p[1]
                dx, dy, dzz = lin(Mg[:, 0]), lin(Mg[:, 1]), lin(Mg[:, 2])
                axy = dx * dx + dy * dy
                ox, oy, oz = c3(o[:, 0]), c3(o[:, 1]), c3(o[:, 2])
                bxy = ox * dx + oy * dy
                cxy = ox * ox + oy * oy - r * r
                disc = bxy * bxy - axy * cxy
                aw = dx * dx + dy * dy + dzz * dzz
                par = axy <= 1e-12 * aw  # ray parallel to the axis
                disc_ok = jnp.where(par, cxy <= 0, disc >= 0)
                axy_safe = jnp.maximum(axy, 1e-30)
                if typ == CYLINDER:
                    # Entry = max(side entry t0, cap entry z0); it is a hit if the entry point is within
                    # both the caps (tn <= z1) and the radius (x^2 + y^2 - r^2 <= 0 at tn: no second
                    # root and no second use of the sqrt, which XLA:CPU would materialise).
                    t0 = jnp.where(par, -inf, (-bxy - jnp.sqrt(jnp.maximum(disc, 0.0))) / axy_safe)
                    up = dzz >= 0
                    sz_ = jnp.where(up, h, -h)
                    z0 = -(oz + sz_) / dzz  # entering cap: the -z cap when going up
                    z1 = (sz_ - oz) / dzz
                    tn_key = jnp.maximum(pack(t0, base), pack(z0, base + 1 + up.astype(i32)))
                    tn = unpack(tn_key)
                    # (a side entry is inside the radius by construction; test caps only, as tn is
                    # truncated to the key's precision)
                    cap = (tn_key & mask) != base
                    radial = (axy * tn + 2.0 * bxy) * tn + cxy
                    ok = disc_ok & (tn <= z1) & ((~cap) | (radial <= 0.0)) & (tn > near)
                    return jnp.where(ok, tn_key, miss_key)
                # Side entry t_s = ns / axy: its height z_s = oz + t_s dz is tested as z_s axy, without the
                # quotient (single-use divisions); otherwise the cap sphere on the side of z_s is hit.
                ns = -bxy - jnp.sqrt(jnp.maximum(disc, 0.0))
                zn = oz * axy + ns * dzz  # z_s * axy
                side = (~par) & (jnp.abs(zn) <= h * axy) & (ns > near * axy)
                up = jnp.where(par, dzz < 0, zn > 0)
                ozc = oz - jnp.where(up, h, -h)
                bc = bxy + ozc * dzz
                discc = bc * bc - aw * (cxy + ozc * ozc)
                nc = -bc - jnp.sqrt(jnp.maximum(discc, 0.0))  # cap entry t_c = nc / aw
                cap_ok = (discc >= 0) & (nc > near * aw)
                t = jnp.where(side, ns / axy_safe, nc / aw)
                ok = disc_ok & (side | ((jnp.abs(zn) > h * axy) | par) & cap_ok)
                return jnp.where(ok, pack(t, base), miss_key)
            # MESH: p (F,4) planes n . x <= h in the geom frame.
            Mn = jnp.einsum("fi,vik->vfk", p[:, :3], Mg)  # denominator coefficients (V,F,3)
            num = p[None, :, 3] - jnp.einsum("fi,vi->vf", p[:, :3], o)  # (V,F)
            tn_key, tf = None, None
            for f in range(p.shape[0]):
                den = lin(Mn[:, f])
                tfc = c3(num[:, f]) / den
                enter = den < 0
                kf = jnp.where(enter, pack(tfc, base + f), jnp.int32(-(2**31)))
                ff = jnp.where(enter, inf, tfc)
                tn_key = kf if tn_key is None else jnp.maximum(tn_key, kf)
                tf = ff if tf is None else jnp.minimum(tf, ff)
            tn = unpack(tn_key)
            return jnp.where((tn <= tf) & (tn > near), tn_key, miss_key)

        key = jnp.full((V, H, W), miss_key, i32)
        for s in range(len(self.geom_ids)):  # static loop: XLA fuses the whole chain of min()s into one loop kernel
            typ = int(self.types[s])
            p = jnp.asarray(self.mesh_planes[s] if typ == MESH else self.sizes[s], f32)
            key = jnp.minimum(key, intersect(typ, ol[s], M[s], p, int(self.prim_base[s])))

        # Per-scene primitive table: world centre c, M_w = R M R^T, axis a = R z, n0_w = R n0, + statics.
        Rp, cp = Rg[self._prim_slot], pg[self._prim_slot]
        Mw = jnp.einsum("pij,pjk,plk->pil", Rp, jnp.asarray(self._prim_M, f32), Rp)
        n0w = jnp.einsum("pij,pj->pi", Rp, jnp.asarray(self._prim_n0, f32))
        Msym = jnp.stack([Mw[:, 0, 0], Mw[:, 0, 1], Mw[:, 0, 2], Mw[:, 1, 1], Mw[:, 1, 2], Mw[:, 2, 2]], -1)
        static = jnp.asarray(self._prim_static)
        if geom_rgba is not None:  # per-scene colours: columns 1:4 of the static table are the primitives' rgb
            rgb = jnp.asarray(geom_rgba, f32)[jnp.asarray(self.geom_ids[self._prim_slot]), :3]
            static = jnp.concatenate([static[:, :1], rgb, static[:, 4:]], axis=1)
        table = jnp.concatenate([cp, Msym, Rp[:, :, 2], n0w, static], axis=1)  # (P, 23)

        # The key is materialised once (see _materialize), then decoded and shaded view by view in a
        # lax.map (smaller temporaries: faster on CPU than shading all views at once; the map's outputs are
        # planes, and stacking them to (..., 3) outside it is a plain copy). A single view is split into
        # two row blocks, because XLA removes a one-trip loop and would then fuse the lighting into the
        # channel-last stack (measured 1.5x slower).
        key = _materialize(key)
        nb = 2 if (V == 1 and H % 2 == 0) else 1
        hb = H // nb
        vv_b = (jnp.arange(hb, dtype=f32) + 0.5).reshape(1, hb, 1)

        def shade_block(args):
            key_v, eye_v, Q_v, Rc_v, row0 = args
            key_v, eye_v, Q_v, Rc_v = key_v[None], eye_v[None], Q_v[None], Rc_v[None]
            ident = key_v & mask
            t_v = jax.lax.bitcast_convert_type((key_v & nomask) | (mask >> 1), f32)  # middle of the bucket
            rows = vv_b + row0
            dws = [c3(Q_v[:, k, 0]) * uu + c3(Q_v[:, k, 1]) * rows + c3(Q_v[:, k, 2]) for k in range(3)]
            out = self._shade(t_v, ident, ident != mask, table, eye_v, Rc_v, dws, light_xpos, light_xdir)
            return tuple(x[0] for x in out)

        rep = (lambda x: jnp.repeat(x, nb, axis=0)) if nb > 1 else (lambda x: x)
        row0 = jnp.tile(jnp.arange(nb, dtype=f32) * hb, V)
        planes = jax.lax.map(shade_block, (key.reshape(V * nb, hb, W), rep(eye), rep(Q), rep(Rc), row0))
        r, g, b, depth, seg = (x.reshape(V, H, W) for x in planes)
        return Obs(rgb=jnp.stack([r, g, b], axis=-1), depth=depth, seg=seg)

    def _shade(self, t, ident, hit, table, eye, Rc, dws, light_xpos, light_xdir) -> tuple:
        """(r, g, b, depth, seg) planes: normals and fixed-function lighting of each pixel's primitive (one gather
        per table column). t: z-depth, ident: primitive id, hit: bool, all (V,H,W); table: (P, 23)."""
        f32 = jnp.float32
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

        # Fixed-function lighting: rgb * (emission + global ambient + sum_l f_l (amb_l + diff_l max(n.L, 0)))
        # + specular * sum_l f_l spec_l (n.h)^shininess, f_l = attenuation * spot factor.
        nch = 1 if self._grey else 3
        acc = [emis + self.global_ambient for _ in range(nch)]
        spec_acc = [0.0] * nch
        if self._use_specular:
            vx, vy, vz = ex - px, ey - py, ez - pz
            iv = jax.lax.rsqrt(jnp.maximum(vx * vx + vy * vy + vz * vz, 1e-30))
            vx, vy, vz = vx * iv, vy * iv, vz * iv
        lpos = jnp.asarray(light_xpos, f32)
        ldir = jnp.asarray(light_xdir, f32)
        fwd = Rc[:, :, 2]  # (V,3) camera forward
        for L in self.lights:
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
            if self._use_specular and np.any(L.specular > 0):
                hx, hy, hzz = Lx + vx, Ly + vy, Lz + vz
                ih = jax.lax.rsqrt(jnp.maximum(hx * hx + hy * hy + hzz * hzz, 1e-30))
                ndh = jnp.maximum((wx * hx + wy * hy + wz * hzz) * ih, 1e-30)
                sp = jnp.where(ndl > 0, jnp.exp(shin * jnp.log(ndh)), 0.0)
                sp = sp if factor is None else sp * factor
                for ch in range(nch):
                    spec_acc[ch] = spec_acc[ch] + float(L.specular[ch]) * sp
        chans = []
        for ch in range(3):
            k = 0 if self._grey else ch
            v = rgb_g[ch] * acc[k]
            if self._use_specular:
                v = v + spec_g * spec_acc[k]
            chans.append(jnp.where(hit, jnp.clip(v, 0.0, 1.0), float(self.background[ch])))
        depth = jnp.where(hit, t, 0.0)
        seg = jnp.where(hit, gid.astype(jnp.int32), -1)
        return (*chans, depth, seg)
