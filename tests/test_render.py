"""The JAX ray caster (envs/render/) against MuJoCo's own OpenGL renderer (envs/gl_reference.py).

One test scene holds every supported geom type (finite and infinite plane, box, sphere, capsule,
cylinder, ellipsoid, two convex meshes), some on free joints at random poses, a directional light, an
attenuated spot light and the headlight, specular off. It is rendered through ring and front rig
cameras plus cameras off the rigs (random look-at poses, one rolled, one with an off-centre principal
point) by both renderers; the acceptance thresholds of the renderer are asserted on the result. The comparisons skip only where no
OpenGL context can be made (``gl_reference.gl_unavailable``); the tests of our renderer alone never need one.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from envs import cameras, gl_reference  # noqa: E402
from envs.cameras import Rig  # noqa: E402
from envs.render import RayCaster  # noqa: E402

H = W = 96


def _mesh_vertices() -> tuple[str, str]:
    octa = "0.04 0 0  -0.04 0 0  0 0.04 0  0 -0.04 0  0 0 0.05  0 0 -0.05"
    prism = []
    for z in (-0.03, 0.03):
        for k in range(3):
            a = 2 * math.pi * k / 3
            prism += [0.04 * math.cos(a), 0.04 * math.sin(a), z]
    return octa, " ".join(f"{x:.5f}" for x in prism)


def scene_xml() -> str:
    octa, prism = _mesh_vertices()
    return f"""<mujoco model="render_test">
<visual><quality shadowsize="0" offsamples="0"/>
  <headlight ambient="0.15 0.15 0.15" diffuse="0.35 0.35 0.35" specular="0 0 0"/></visual>
<asset>
  <material name="wood" specular="0" rgba="0.6 0.5 0.4 1"/>
  <material name="glow" specular="0" emission="0.1"/>
  <mesh name="octa" vertex="{octa}"/>
  <mesh name="prism" vertex="{prism}"/>
</asset>
<worldbody>
  <light type="directional" dir="0.3 0.2 -1" castshadow="false" diffuse="0.4 0.4 0.4" ambient="0.05 0.05 0.05"
         specular="0 0 0"/>
  <light type="spot" pos="0.2 -0.3 1.2" dir="-0.1 0.2 -1" castshadow="false" diffuse="0.5 0.45 0.4"
         ambient="0.02 0.02 0.02" specular="0 0 0" cutoff="50" exponent="3" attenuation="1 0.1 0.05"/>
  <geom name="floor" type="plane" size="0 0 0.1" pos="0 0 -0.3" rgba="0.3 0.4 0.5 1" material="glow"/>
  <geom name="table" type="plane" size="0.45 0.5 0.05" material="wood"/>
  <geom name="box" type="box" size="0.05 0.03 0.04" pos="0.1 0.1 0.04" euler="0 0 30" rgba="0.8 0.2 0.2 1"
        material="glow"/>
  <geom name="cylinder" type="cylinder" size="0.035 0.05" pos="-0.15 -0.05 0.05" rgba="0.9 0.8 0.1 1"
        material="glow"/>
  <geom name="tilted_cylinder" type="cylinder" size="0.02 0.04" pos="0.15 -0.1 0.05" euler="0 70 10"
        rgba="0.1 0.8 0.8 1" material="glow"/>
  <geom name="prism" type="mesh" mesh="prism" pos="-0.05 -0.2 0.03" euler="10 0 0" rgba="0.5 0.9 0.5 1"
        material="glow"/>
  <body name="b_sphere" pos="-0.1 0.12 0.04"><freejoint/>
    <geom name="sphere" type="sphere" size="0.04" rgba="0.2 0.8 0.2 1" material="glow"/></body>
  <body name="b_capsule" pos="0 -0.12 0.06"><freejoint/>
    <geom name="capsule" type="capsule" size="0.025 0.05" rgba="0.2 0.3 0.9 1" material="glow"/></body>
  <body name="b_ellipsoid" pos="0.02 0.02 0.03"><freejoint/>
    <geom name="ellipsoid" type="ellipsoid" size="0.05 0.03 0.02" rgba="0.8 0.3 0.8 1" material="glow"/></body>
  <body name="b_octa" pos="0.15 0.18 0.06"><freejoint/>
    <geom name="octa" type="mesh" mesh="octa" rgba="0.9 0.5 0.1 1" material="glow"/></body>
  <geom name="hidden" type="box" size="0.02 0.02 0.02" pos="0 0 0.3" group="3"/>
  <geom name="invisible" type="box" size="0.02 0.02 0.02" pos="0 0 0.35" rgba="1 1 1 0"/>
</worldbody></mujoco>"""


def _random_qpos(m: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
    """Free bodies at random orientations, positions jittered around their defaults."""
    q = m.qpos0.copy()
    for j in range(m.njnt):
        a = m.jnt_qposadr[j]
        q[a : a + 3] += rng.uniform([-0.03, -0.03, 0.0], [0.03, 0.03, 0.03])
        quat = rng.normal(size=4)
        q[a + 3 : a + 7] = quat / np.linalg.norm(quat)
    return q


def _rolled(c2w: np.ndarray, deg: float) -> np.ndarray:
    a = math.radians(deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    out = c2w.copy()
    out[:3, :3] = c2w[:3, :3] @ Rz  # rotation about the camera's own z (view) axis
    return out


def make_rig() -> Rig:
    """Ring (4) + front (1) + 3 random look-at cameras (one rolled) + 1 off-centre principal point."""
    ring = cameras.ring_rig(4, H, W, radius=0.8, elevation_deg=50.0)
    front = cameras.front_rig(H, W)
    rng = np.random.default_rng(3)
    poses = []
    for k in range(3):
        az, el, r = rng.uniform(0, 360), rng.uniform(35, 70), rng.uniform(0.5, 0.9)
        eye = np.array([r * math.cos(math.radians(el)) * math.cos(math.radians(az)),
                        r * math.cos(math.radians(el)) * math.sin(math.radians(az)), r * math.sin(math.radians(el))])
        pose = cameras.look_at(eye, rng.uniform(-0.08, 0.08, 3) * [1, 1, 0.5])
        poses.append(_rolled(pose, 25.0) if k == 1 else pose)
    rand = cameras.make_rig(poses, H, W, 50.0)
    K = cameras.intrinsics(40.0, H, W)
    K[0, 2] += 9.0
    K[1, 2] -= 6.0
    off = Rig(K=jnp.asarray(K[None], jnp.float32),
              cam2world=jnp.asarray(cameras.look_at((0.5, 0.4, 0.6), (0.0, 0.0, 0.03))[None], jnp.float32))
    return Rig.concat([ring, front, rand, off])


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(scene_xml())
    d = mujoco.MjData(m)
    d.qpos[:] = _random_qpos(m, np.random.default_rng(0))
    mujoco.mj_forward(m, d)
    return m, d


@pytest.fixture(scope="module")
def caster(scene):
    return RayCaster(scene[0])


@pytest.fixture(scope="module")
def ours(scene, caster):
    """(rig, (rgb, depth, seg)) of our renderer on the test scene: no OpenGL involved."""
    _, d = scene
    rig = make_rig()
    out = caster.render(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat), rig, H, W)
    return rig, tuple(np.asarray(x) for x in out)


@pytest.fixture(scope="module")
def gl():
    """Skips the OpenGL comparisons where no EGL / OpenGL context can be made; anything else fails them."""
    why = gl_reference.gl_unavailable()
    if why is not None:  # pragma: no cover - depends on the machine
        pytest.skip(f"MuJoCo's OpenGL renderer is unavailable (no EGL): {why}")


@pytest.fixture(scope="module")
def renders(scene, ours, gl):
    """(rig, ours, MuJoCo's GL render) of the test scene."""
    m, d = scene
    rig, out = ours
    with gl_reference.GLRenderer(m, H, W) as r:
        ref = r.render(d, rig)
    return rig, out, ref


def _surface_distance(m: mujoco.MjModel, d: mujoco.MjData, gid: int, pts: np.ndarray) -> np.ndarray:
    """|signed distance| (or a first-order equivalent near the surface) of world points to geom ``gid``."""
    R = d.geom_xmat[gid].reshape(3, 3)
    p = (pts - d.geom_xpos[gid]) @ R  # local coordinates
    s = m.geom_size[gid]
    t = m.geom_type[gid]
    if t == mujoco.mjtGeom.mjGEOM_PLANE:
        return np.abs(p[:, 2])
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.abs(np.linalg.norm(p, axis=1) - s[0])
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        c = p.copy()
        c[:, 2] -= np.clip(p[:, 2], -s[1], s[1])
        return np.abs(np.linalg.norm(c, axis=1) - s[0])
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        k0 = np.linalg.norm(p / s, axis=1)
        k1 = np.linalg.norm(p / s**2, axis=1)
        return np.abs(k0 * (k0 - 1.0) / k1)
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        q = np.abs(p) - s
        return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        q = np.stack([np.linalg.norm(p[:, :2], axis=1) - s[0], np.abs(p[:, 2]) - s[1]], 1)
        return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[gid]
        v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        eq = ConvexHull(v).equations  # n . x + c <= 0 inside, unit n
        return np.abs((p @ eq[:, :3].T + eq[:, 3]).max(1))
    raise AssertionError(t)


def test_depth_and_segmentation_match_opengl(renders):
    _, (rgb, depth, seg), gl = renders
    both = (depth > 0) & (gl.depth > 0)
    err = np.abs(depth - gl.depth)[both]
    assert both.mean() > 0.9
    assert np.mean(err < 2e-3) >= 0.99, f"depth within 2 mm on {np.mean(err < 2e-3):.4f} of pixels"
    same = np.mean(seg == gl.seg)
    assert same >= 0.98, f"same geom on {same:.4f} of pixels"
    assert np.all((seg >= 0) == (depth > 0))


def test_every_geom_type_is_seen_and_matches(scene, renders):
    m, _ = scene
    _, (_, _, seg), gl = renders
    for name in ("floor", "table", "box", "cylinder", "tilted_cylinder", "prism", "sphere", "capsule", "ellipsoid",
                 "octa"):
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        ours, theirs = seg == gid, gl.seg == gid
        assert theirs.sum() > 200, name
        iou = (ours & theirs).sum() / (ours | theirs).sum()
        assert iou > 0.95, f"{name}: IoU {iou:.3f}"
    for name in ("hidden", "invisible"):
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert not np.any(seg == gid) and not np.any(gl.seg == gid)


def test_backprojected_points_lie_on_their_geoms(scene, ours):
    m, d = scene
    rig, (_, depth, seg) = ours
    K, c2w = np.asarray(rig.K, np.float64), np.asarray(rig.cam2world, np.float64)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    worst = 0.0
    for v in range(K.shape[0]):
        hit = depth[v] > 0
        pix = np.stack([jj[hit], ii[hit], np.ones(hit.sum())], 1)
        cam = (pix @ np.linalg.inv(K[v]).T) * depth[v][hit][:, None]
        pts = cam @ c2w[v, :3, :3].T + c2w[v, :3, 3]
        for gid in np.unique(seg[v][hit]):
            sel = seg[v][hit] == gid
            worst = max(worst, float(_surface_distance(m, d, int(gid), pts[sel]).max()))
    assert worst < 2e-3, f"a back-projected point is {worst * 1e3:.2f} mm off its geom"
    assert worst < 2e-4  # in fact exact up to the depth key's quantisation


def test_colour_matches_opengl_lighting(renders):
    _, (rgb, _, seg), gl = renders
    same = (seg == gl.seg) & (seg >= 0)
    d = np.abs(rgb - gl.rgb)[same]
    assert d.mean() <= 3.0 / 255.0, f"mean |dRGB| = {d.mean() * 255:.2f} / 255"
    assert np.all(rgb[seg < 0] == 0.0)  # background
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0


# ------------------------------------------------------------------------------------------------ batching


def test_jit_vmap_over_scenes_and_rigs_equals_loop(scene, caster):
    m, _ = scene
    rng = np.random.default_rng(1)
    xpos, xmat = [], []
    for _ in range(3):
        d = mujoco.MjData(m)
        d.qpos[:] = _random_qpos(m, rng)
        mujoco.mj_forward(m, d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.copy())
    xpos, xmat = jnp.asarray(np.stack(xpos), jnp.float32), jnp.asarray(np.stack(xmat), jnp.float32)
    rigs = [cameras.ring_rig(2, 24, 32, radius=0.7, azimuth_offset_deg=a) for a in (0.0, 40.0, 75.0)]
    K = jnp.stack([r.K for r in rigs])
    c2w = jnp.stack([r.cam2world for r in rigs])
    batched = jax.jit(jax.vmap(lambda p, x, k, c: caster.render(p, x.reshape(-1, 3, 3), Rig(K=k, cam2world=c), 24, 32)))
    out = batched(xpos, xmat, K, c2w)
    assert out.rgb.shape == (3, 2, 24, 32, 3) and out.depth.shape == (3, 2, 24, 32) and out.seg.dtype == jnp.int32
    for s in range(3):
        one = caster.render(xpos[s], xmat[s], rigs[s], 24, 32)
        # (a batched and an unbatched program may round differently: allow a depth-key bucket)
        assert np.mean(np.asarray(out.seg[s]) == np.asarray(one.seg)) > 0.999
        np.testing.assert_allclose(np.asarray(out.depth[s]), np.asarray(one.depth), rtol=1e-4)
        assert np.abs(np.asarray(out.rgb[s]) - np.asarray(one.rgb)).mean() < 1e-4
    assert len(np.unique(np.asarray(out.seg))) > 4


# ------------------------------------------------------------------------------------------------ bad input


def _fresh(scene):
    return RayCaster(scene[0])


def test_bad_rig_and_resolution_raise_before_compiling(scene):
    m, d = scene
    rc = _fresh(scene)
    rig = cameras.ring_rig(2, 16, 16)
    xp, xm = jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat)
    bad = np.asarray(rig.cam2world).copy()
    bad[1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="camera 1.*not orthonormal"):
        rc.render(xp, xm, Rig(K=rig.K, cam2world=jnp.asarray(bad)), 16, 16)
    Kb = np.asarray(rig.K).copy()
    Kb[0, 0, 0] = -5.0
    with pytest.raises(ValueError, match="focal lengths must be positive.*-5"):
        rc.render(xp, xm, Rig(K=jnp.asarray(Kb), cam2world=rig.cam2world), 16, 16)
    with pytest.raises(ValueError, match="height must be a positive integer, got 0"):
        rc.render(xp, xm, rig, 0, 16)
    with pytest.raises(ValueError, match="width must be a positive integer, got -3"):
        rc.render(xp, xm, rig, 16, -3)
    with pytest.raises(ValueError, match=r"geom_xpos must have shape \(%d, 3\)" % m.ngeom):
        rc.render(xp[:-1], xm, rig, 16, 16)
    assert rc._jit._cache_size() == 0  # nothing was compiled


def _model(body: str, asset: str = "") -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(f"<mujoco><asset>{asset}</asset><worldbody>{body}</worldbody></mujoco>")


def test_unsupported_geoms_and_lights_raise_at_construction():
    hfield = '<hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/>'
    hf = _model('<geom name="terrain" type="hfield" hfield="h"/>', hfield)
    with pytest.raises(ValueError, match="geom 0 \\('terrain'\\).*'hfield'"):
        RayCaster(hf)
    # An L-shaped (non-convex) prism.
    pts = [(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)]
    verts = [(x * 0.02, y * 0.02, z) for z in (0.0, 0.02) for (x, y) in pts]
    n = len(pts)
    faces = [(0, k, k + 1) for k in range(1, n - 1)] + [(n, n + k + 1, n + k) for k in range(1, n - 1)]
    faces += [(k, (k + 1) % n, n + (k + 1) % n) for k in range(n)] + [(k, n + (k + 1) % n, n + k) for k in range(n)]
    vs = " ".join(f"{a:.3f} {b:.3f} {c:.3f}" for a, b, c in verts)
    fs = " ".join(f"{a} {b} {c}" for a, b, c in faces)
    ell = _model('<geom name="ell" type="mesh" mesh="L"/>', f'<mesh name="L" vertex="{vs}" face="{fs}"/>')
    with pytest.raises(ValueError, match="'ell'.*not convex"):
        RayCaster(ell)
    point = _model('<light name="bulb" type="point" pos="0 0 1"/><geom type="sphere" size="0.1"/>')
    with pytest.raises(ValueError, match="light 0 \\('bulb'\\): type 'point'"):
        RayCaster(point)
    # Hidden unsupported geoms are fine.
    RayCaster(_model('<geom type="hfield" hfield="h" group="4"/><geom type="box" size="0.1 0.1 0.1"/>',
                     '<hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/>'))


def test_specular_blinn_phong_matches_opengl(gl):
    """Specular on (materials, headlight and lights): GL's Blinn-Phong with a local viewer is reproduced too."""
    xml = scene_xml().replace('specular="0 0 0"', 'specular="0.3 0.3 0.3"').replace(
        'specular="0"', 'specular="0.5" shininess="0.3"')
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    d.qpos[:] = _random_qpos(m, np.random.default_rng(0))
    mujoco.mj_forward(m, d)
    rig = cameras.Rig.concat([cameras.ring_rig(2, 48, 48, radius=0.7), cameras.front_rig(48, 48)])
    rgb, _, seg = map(np.asarray, RayCaster(m).render(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat), rig, 48, 48))
    with gl_reference.GLRenderer(m, 48, 48) as r:
        ref = r.render(d, rig)
    same = (seg == ref.seg) & (seg >= 0)
    assert same.mean() > 0.9
    assert np.abs(rgb - ref.rgb)[same].mean() <= 3.0 / 255.0


def test_single_view_rig_equals_its_view_in_a_larger_rig(scene, caster, ours):
    """A one-view rig (the policy's front camera) takes its own code path (row blocks); same pixels."""
    _, d = scene
    rig, (rgb, depth, seg) = ours
    one = caster.render(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat), rig[4], H, W)  # view 4 = front
    # Separately compiled programs may round differently: allow a depth-key bucket (~1e-5 relative).
    assert np.mean(np.asarray(one.seg[0]) == seg[4]) > 0.999
    np.testing.assert_allclose(np.asarray(one.depth[0]), depth[4], rtol=1e-4)
    assert np.abs(np.asarray(one.rgb[0]) - rgb[4]).mean() < 1e-4


def test_gl_probe_skips_only_for_missing_egl(monkeypatch):
    """``gl_unavailable`` turns only (E)GL context errors into a reason to skip; any other error propagates."""

    def fails_with(err):
        def ctor(*a, **k):
            raise err
        return ctor

    monkeypatch.setattr(gl_reference, "GLRenderer", fails_with(ImportError("Cannot initialize a EGL device display")))
    assert "EGL" in gl_reference.gl_unavailable()
    monkeypatch.setattr(gl_reference, "GLRenderer", fails_with(mujoco.FatalError("gladLoadGL error")))
    assert "gladLoadGL" in gl_reference.gl_unavailable()
    monkeypatch.setattr(gl_reference, "GLRenderer", fails_with(RuntimeError("index 3 out of range")))
    with pytest.raises(RuntimeError, match="out of range"):
        gl_reference.gl_unavailable()
    monkeypatch.setattr(gl_reference, "GLRenderer", fails_with(ValueError("bad rig")))
    with pytest.raises(ValueError, match="bad rig"):
        gl_reference.gl_unavailable()


def test_gl_unavailable_names_a_missing_renderer(monkeypatch):
    """Where mujoco imported without its GL bindings (no mujoco.Renderer, as with wheels installed --no-deps), the GL
    comparisons are skipped with the reason, not errored."""
    monkeypatch.delattr(mujoco, "Renderer", raising=False)
    why = gl_reference.gl_unavailable()
    assert why is not None and "mujoco.Renderer is missing" in why and "PyOpenGL" in why
