"""The ray caster's scene compiler: a ``mujoco.MjModel`` -> ``CompiledScene``, everything that does not move (numpy).

``compile_scene`` keeps the visible geoms (MuJoCo's visual groups, alpha > 0), grouped by type in ``LOOP_ORDER``
(the order the intersection loop visits them), with their effective colours and materials; turns every convex
mesh into the planes of its hull; gives every *primitive* (a curved geom, or one flat face of a plane, box,
cylinder or mesh) an id and the static part of its shading row; and reads the lights as MuJoCo's classic OpenGL
renderer sets them up. Unsupported geoms and lights raise ValueError naming them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import mujoco
import numpy as np

# MuJoCo geom type codes (mjtGeom).
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH, SDF = range(9)
TYPE_NAMES = {int(v): k.replace("mjGEOM_", "").lower() for k, v in mujoco.mjtGeom.__members__.items()}
SUPPORTED = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH)
LOOP_ORDER = (PLANE, BOX, SPHERE, CAPSULE, CYLINDER, ELLIPSOID, MESH)

_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_GL_MAX_LIGHTS = 8  # fixed-function OpenGL has GL_LIGHT0..GL_LIGHT7; MuJoCo's headlight comes first.
MAX_KEY_BITS = 12  # ids share the float mantissa with depth: 12 bits leave 2^-11 relative depth steps


class Light(NamedTuple):
    """One fixed-function light. kind: 'head' (along the camera's view), 'dir' or 'spot'; pos, dir (3,) world at
    qpos0; ambient, diffuse, specular (3,); attenuation (3,) (a0, a1, a2); cos_cutoff (-1: no cone); exponent;
    model_index into the model's lights (-1 for the headlight)."""

    kind: str
    pos: np.ndarray
    dir: np.ndarray
    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    attenuation: np.ndarray
    cos_cutoff: float
    exponent: float
    model_index: int


@dataclasses.dataclass(frozen=True, eq=False)
class CompiledScene:
    """The static part of a scene, slot s = the s-th visible geom in ``LOOP_ORDER``.

    geom_ids (G,) MuJoCo geom ids; types (G,) mjtGeom codes; sizes (G, 3) float64 geom sizes; mesh_planes {slot:
    (F, 4) hull planes n . x <= h in the geom frame}; prim_base (G,) first primitive id of each slot; prim_slot
    (P,) slot of each primitive; prim_M (P, 3, 3), prim_n0 (P, 3) the geom-frame normal model
    n = M (q - clamp(q . z, -h, h) z) + n0; prim_static (P, 8) float32 table columns h, rgb (3), emission, specular,
    min(128 shininess, 128), MuJoCo geom id; kbits: low mantissa bits of the depth key that hold the primitive id;
    lights (at most 8, the headlight first); global_ambient; default_light_xpos / xdir (nlight, 3) float32 (the
    model's lights at qpos0); znear / zfar metres (GL's clip planes); use_specular, grey (equal light channels):
    static shading switches; background (3,) float32 rgb of misses; ngeom_all / model_nlight: the model's counts.
    """

    geom_ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    mesh_planes: dict
    prim_base: np.ndarray
    prim_slot: np.ndarray
    prim_M: np.ndarray
    prim_n0: np.ndarray
    prim_static: np.ndarray
    kbits: int
    lights: tuple
    global_ambient: float
    default_light_xpos: np.ndarray
    default_light_xdir: np.ndarray
    znear: float
    zfar: float
    use_specular: bool
    grey: bool
    background: np.ndarray
    ngeom_all: int
    model_nlight: int

    @property
    def nprim(self) -> int:
        return int(self.prim_slot.shape[0])


def geom_label(m: mujoco.MjModel, i: int) -> str:
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)
    return f"geom {i} ({name!r})" if name else f"geom {i}"


def hull_planes(verts: np.ndarray, faces: np.ndarray, label: str, max_faces: int) -> np.ndarray:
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


def _visible_geoms(m: mujoco.MjModel, groups: set[int]):
    """Visible geoms in slot order: (geom_ids, types, rgba, emission, specular, shininess) as numpy arrays.

    Effective colours: MuJoCo uses the material's rgba when the geom has a material and its own rgba was left at
    the default (0.5 0.5 0.5 1); emission, specular, shininess come from the material (MuJoCo's defaults 0, 0.5,
    0.5 without one)."""
    ids, rgba, emission, specular, shininess = [], [], [], [], []
    for i in range(m.ngeom):
        matid = int(m.geom_matid[i])
        c = np.asarray(m.geom_rgba[i], np.float32)
        if matid >= 0 and np.allclose(c, _DEFAULT_GEOM_RGBA):
            c = np.asarray(m.mat_rgba[matid], np.float32)
        if int(m.geom_group[i]) not in groups or c[3] <= 0:
            continue
        t = int(m.geom_type[i])
        if t not in SUPPORTED:
            raise ValueError(
                f"{geom_label(m, i)}: geom type {TYPE_NAMES.get(t, t)!r} is not supported by the ray caster "
                f"(supported: {[TYPE_NAMES[s] for s in SUPPORTED]}); move it to a hidden geom group or remove it"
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
    order = np.concatenate([np.nonzero(types == t)[0] for t in LOOP_ORDER])
    return (ids_arr[order], types[order], np.stack(rgba)[order].astype(np.float32),
            np.asarray(emission, np.float32)[order], np.asarray(specular, np.float32)[order],
            np.asarray(shininess, np.float32)[order])


def _mesh_planes(m: mujoco.MjModel, geom_ids, types, max_mesh_faces: int) -> dict[int, np.ndarray]:
    """Hull planes of every convex mesh slot, in the geom frame (MuJoCo stores mesh vertices in the geom frame)."""
    planes: dict[int, np.ndarray] = {}
    for s in range(len(geom_ids)):
        if types[s] == MESH:
            gi = int(geom_ids[s])
            mid = int(m.geom_dataid[gi])
            va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
            fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
            mname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, mid)
            planes[s] = hull_planes(
                m.mesh_vert[va : va + vn], m.mesh_face[fa : fa + fn], f"{geom_label(m, gi)}, mesh {mname!r}",
                max_mesh_faces,
            )
    return planes


def _primitives(types, sizes, mesh_planes):
    """Primitive ids and the geom-frame normal model of each: (prim_base (G,), prim_slot (P,), prim_M (P, 3, 3),
    prim_h (P,), prim_n0 (P, 3)), n = M (q - clamp(q.z, -h, h) z) + n0 (see ``shade``). Ids: one per flat face
    (plane 1; box 6: +x -x +y -y +z -z; cylinder: side, +z cap, -z cap; mesh: one per hull face), one per curved
    geom."""
    G = len(types)
    prim_slot, prim_M, prim_h, prim_n0 = [], [], [], []
    prim_base = np.zeros(G, np.int64)
    zero3, eye3 = np.zeros((3, 3)), np.eye(3)
    for s in range(G):
        t, sz = types[s], sizes[s]
        prim_base[s] = len(prim_slot)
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
            entries = [(zero3, 0.0, p[:3]) for p in mesh_planes[s]]
        for M_, h_, n0 in entries:
            prim_slot.append(s)
            prim_M.append(np.asarray(M_, np.float64))
            prim_h.append(h_)
            prim_n0.append(np.asarray(n0, np.float64))
    return prim_base, np.asarray(prim_slot, np.int32), np.stack(prim_M), np.asarray(prim_h), np.stack(prim_n0)


def _lights(m: mujoco.MjModel) -> tuple[list[Light], mujoco.MjData]:
    """The lights in MuJoCo's scene order (headlight, then the active model lights) and MjData at qpos0."""
    lights: list[Light] = []
    hl = m.vis.headlight
    if hl.active:
        z3 = np.zeros(3)
        lights.append(Light("head", z3, z3, np.array(hl.ambient, np.float64), np.array(hl.diffuse, np.float64),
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
        lights.append(Light(
            "dir" if directional else "spot",
            np.array(d.light_xpos[li], np.float64), np.array(d.light_xdir[li], np.float64),
            np.array(m.light_ambient[li], np.float64), np.array(m.light_diffuse[li], np.float64),
            np.array(m.light_specular[li], np.float64), np.array(m.light_attenuation[li], np.float64),
            -1.0 if (directional or cutoff >= 180.0) else math.cos(math.radians(cutoff)),
            exponent, li,
        ))
    return lights, d


def compile_scene(
    mj_model: mujoco.MjModel,
    *,
    geom_groups: Sequence[int] = (0, 1, 2),
    background: Sequence[float] = (0.0, 0.0, 0.0),
    max_mesh_faces: int = 64,
) -> CompiledScene:
    """The ``CompiledScene`` of ``mj_model`` (numpy; the model MJX was built from).

    geom_groups: geom groups to draw (MuJoCo's default visual option draws 0, 1, 2). background: rgb (3,) of pixels
    that hit nothing. max_mesh_faces: most convex-hull face planes allowed per mesh (cost is linear in it).
    Raises ValueError for a bad background, no visible geom, an unsupported geom type or light, a non-convex mesh
    or too many primitives for the packed depth key.
    """
    m = mj_model
    bg = np.asarray(background, np.float32)
    if bg.shape != (3,) or not np.all(np.isfinite(bg)):
        raise ValueError(f"background must be 3 finite floats, got {background!r}")
    groups = set(int(g) for g in geom_groups)
    geom_ids, types, rgba, emission, specular, shininess = _visible_geoms(m, groups)
    sizes = m.geom_size[geom_ids].astype(np.float64)
    mesh_planes = _mesh_planes(m, geom_ids, types, max_mesh_faces)
    prim_base, prim_slot, prim_M, prim_h, prim_n0 = _primitives(types, sizes, mesh_planes)
    nprim = len(prim_slot)
    kbits = max(1, int(math.ceil(math.log2(nprim + 1))))  # all-ones id = miss
    if kbits > MAX_KEY_BITS:
        raise ValueError(
            f"{nprim} primitives (geoms + box/cylinder/mesh faces) exceed the packed key's {2**MAX_KEY_BITS - 1}; "
            "use fewer or simpler meshes"
        )
    ps = prim_slot
    prim_static = np.concatenate(
        [np.asarray(prim_h)[:, None], rgba[ps, :3], emission[ps, None], specular[ps, None],
         np.minimum(128.0 * shininess[ps, None], 128.0), geom_ids[ps, None].astype(np.float64)],
        axis=1,
    ).astype(np.float32)
    lights, d = _lights(m)
    used = lights[:_GL_MAX_LIGHTS]
    return CompiledScene(
        geom_ids=geom_ids, types=types, sizes=sizes, mesh_planes=mesh_planes, prim_base=prim_base,
        prim_slot=prim_slot, prim_M=prim_M, prim_n0=prim_n0, prim_static=prim_static, kbits=kbits,
        lights=tuple(used), global_ambient=0.0 if lights else 0.3,
        default_light_xpos=np.asarray(d.light_xpos, np.float32).reshape(-1, 3),
        default_light_xdir=np.asarray(d.light_xdir, np.float32).reshape(-1, 3),
        znear=float(m.vis.map.znear * m.stat.extent), zfar=float(m.vis.map.zfar * m.stat.extent),
        use_specular=bool(np.any(specular > 0) and any(np.any(L.specular > 0) for L in used)),
        # Grey lights (equal channels): one lighting sum serves the three colour channels.
        grey=all(np.ptp(L.ambient) == 0 and np.ptp(L.diffuse) == 0 and np.ptp(L.specular) == 0 for L in used),
        background=bg, ngeom_all=int(m.ngeom), model_nlight=int(m.nlight),
    )
