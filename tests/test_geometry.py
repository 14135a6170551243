"""gem3d_jax.geometry (points, sample, voxel, chamfer) against slow, obviously correct numpy / scipy references."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import ndimage
from scipy.spatial import cKDTree

from envs import cameras, workspace
from gem3d_jax import geometry as G

try:  # jax >= 0.9: jax.enable_x64 is the context manager; older: jax.experimental.enable_x64
    from jax import enable_x64 as _x64

    def enable_x64():
        return _x64(True)
except ImportError:  # pragma: no cover
    from jax.experimental import enable_x64

BOUNDS = workspace.bounds_array()  # (2, 3) float32, the 0.64 m cube
RNG = np.random.default_rng(0)

# Jitted once at module level (eager op-by-op dispatch compiles every primitive separately and is ~10x slower
# to start); bad-input tests call the plain functions, which raise before anything is traced.
_bp = jax.jit(G.backproject)
_bpv = jax.jit(G.backproject_views)
_proj = jax.jit(G.project)
_inb = jax.jit(G.in_bounds)
_vc = jax.jit(G.voxel_coords, static_argnums=2)
_centers = jax.jit(G.voxel_centers, static_argnums=1)
_flat = jax.jit(G.flat_voxel_index, static_argnums=1)
_unflat = jax.jit(G.unflatten_voxel_index, static_argnums=1)
_v2w = jax.jit(G.voxel_index_to_world, static_argnums=2)
_occ = jax.jit(G.occupancy_volume, static_argnums=4, static_argnames="normalize_rgb")
_featvol = jax.jit(G.feature_volume, static_argnums=4)
_w2n = jax.jit(G.world_to_normalized)
_trin = jax.jit(G.trilinear_sample_normalized)
_patch = jax.jit(G.patchify_mean, static_argnums=1)
_adapt = jax.jit(G.adaptive_avg_pool3d, static_argnums=1)


def _cloud(n, rng, lo=None, hi=None):
    lo = BOUNDS[0] if lo is None else lo
    hi = BOUNDS[1] if hi is None else hi
    return rng.uniform(lo, hi, size=(n, 3)).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------- points


def _backproject_loop(depth, K, c2w):
    h, w = depth.shape
    pts = np.zeros((h, w, 3))
    valid = np.zeros((h, w), bool)
    Kinv = np.linalg.inv(K.astype(np.float64))
    for i in range(h):
        for j in range(w):
            d = float(depth[i, j])
            if np.isfinite(d) and d > 0:
                valid[i, j] = True
                pc = d * (Kinv @ np.array([j + 0.5, i + 0.5, 1.0]))
                pts[i, j] = c2w[:3, :3] @ pc + c2w[:3, 3]
    return pts, valid


def test_backproject_matches_loop_and_projects_back():
    rig = cameras.front_rig(6, 8)
    K, c2w = np.asarray(rig.K[0]), np.asarray(rig.cam2world[0])
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 1.5, (6, 8)).astype(np.float32)
    depth[0, 0], depth[1, 2], depth[2, 3], depth[3, 4] = 0.0, np.nan, np.inf, -1.0
    pts, valid = _bp(depth, K, c2w)
    ref_pts, ref_valid = _backproject_loop(depth, K, c2w)
    np.testing.assert_array_equal(np.asarray(valid), ref_valid)
    assert np.all(np.isfinite(np.asarray(pts)))
    np.testing.assert_allclose(np.asarray(pts)[ref_valid], ref_pts[ref_valid], atol=2e-6)
    # invalid pixels sit at the camera centre
    np.testing.assert_allclose(np.asarray(pts)[~ref_valid], np.broadcast_to(c2w[:3, 3], (4, 3)), atol=1e-6)
    uv, z = _proj(np.asarray(pts).reshape(-1, 3), K, c2w)
    jj, ii = np.meshgrid(np.arange(8), np.arange(6))
    m = ref_valid.reshape(-1)
    np.testing.assert_allclose(np.asarray(uv)[m], np.stack([jj + 0.5, ii + 0.5], -1).reshape(-1, 2)[m], atol=1e-3)
    np.testing.assert_allclose(np.asarray(z)[m], depth.reshape(-1)[m], rtol=1e-5)


def test_backproject_views_is_per_view_and_validates_shapes():
    rig = cameras.surround_rig(4, 5, num_views=3)
    depth = RNG.uniform(0.3, 1.2, (3, 4, 5)).astype(np.float32)
    pts, valid = _bpv(depth, rig.K, rig.cam2world)
    assert pts.shape == (3, 4, 5, 3) and valid.shape == (3, 4, 5) and bool(valid.all())
    for v in range(3):
        p1, _ = _bp(depth[v], rig.K[v], rig.cam2world[v])
        np.testing.assert_allclose(np.asarray(pts[v]), np.asarray(p1), atol=1e-6)
    with pytest.raises(ValueError, match="K must have shape"):
        G.backproject_views(depth, rig.K[:2], rig.cam2world)
    with pytest.raises(ValueError, match="depth must have shape"):
        G.backproject(depth, rig.K[0], rig.cam2world[0])


def test_project_behind_camera_is_finite():
    rig = cameras.front_rig(4, 4)
    c2w = np.asarray(rig.cam2world[0])
    behind = c2w[:3, 3] - 0.5 * c2w[:3, 2]
    uv, z = _proj(np.stack([behind, c2w[:3, 3]]), rig.K[0], c2w)
    assert np.all(np.isfinite(np.asarray(uv))) and float(z[0]) < 0 and abs(float(z[1])) < 1e-6


def test_in_bounds_closed_box_and_bad_bounds():
    b = BOUNDS
    pts = np.array([b[0], b[1], (b[0] + b[1]) / 2, b[1] + [1e-3, 0, 0], b[0] - [0, 0, 1e-3], [np.nan, 0, 0]])
    np.testing.assert_array_equal(np.asarray(_inb(pts, b)), [True, True, True, False, False, False])
    with pytest.raises(ValueError, match="axis 2"):
        G.in_bounds(pts, np.array([[0, 0, 1.0], [1, 1, 1.0]]))
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        G.in_bounds(pts, np.zeros(6))
    np.testing.assert_array_equal(np.asarray(G.in_bounds(pts, G.Bounds.of(b))), np.asarray(_inb(pts, b)))


def test_bounds_type_converts_and_validates():
    """The one box type: 6 numbers <-> (2, 3) [min; max], both validated; the workspace box is one of them."""
    flat = (-0.32, -0.32, -0.04, 0.32, 0.32, 0.60)
    box = G.Bounds.of(flat)
    assert box.flat == flat and box.lo == flat[:3] and box.hi == flat[3:]
    arr = box.array()
    assert arr.dtype == np.float32 and arr.shape == (2, 3)
    np.testing.assert_array_equal(arr, BOUNDS)
    np.testing.assert_array_equal(G.bounds_array(flat), BOUNDS)
    np.testing.assert_array_equal(G.bounds_array(arr), BOUNDS)
    np.testing.assert_array_equal(G.Bounds.of(arr).array(), arr)  # float32 values survive the round trip
    assert G.Bounds.of(box) is box and G.Bounds.of(list(flat)) == box
    assert G.flat_bounds(arr) == tuple(float(v) for v in arr.reshape(-1))
    np.testing.assert_allclose(box.extent, [0.64, 0.64, 0.64], atol=1e-12)
    assert workspace.SCENE_BOX == box
    with pytest.raises(ValueError, match="axis 1"):
        G.Bounds.of((0, 1, 0, 1, 1, 1))
    with pytest.raises(ValueError, match="finite"):
        G.bounds_array((0, 0, 0, np.inf, 1, 1))
    with pytest.raises(ValueError, match="6 numbers"):
        G.flat_bounds(np.zeros(5))


# ----------------------------------------------------------------------------------------------------------- FPS


def _fps_reference(points, mask, n, start):
    """Textbook greedy FPS: pick the valid unchosen point farthest from the chosen set (float32 maths)."""
    pts = np.asarray(points, np.float32)
    valid_ids = [i for i in range(len(pts)) if mask[i]]
    chosen = [start]
    while len(chosen) < min(n, len(valid_ids)):
        best, best_d = None, -1.0
        for i in valid_ids:
            if i in chosen:
                continue
            d = min(float(np.sum((pts[i] - pts[c]) ** 2, dtype=np.float32)) for c in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return chosen


_fps16 = jax.jit(functools.partial(G.farthest_point_sample, n=16))


def test_fps_matches_reference_loop_and_numpy():
    rng = np.random.default_rng(2)
    pts = _cloud(120, rng)
    mask = rng.random(120) < 0.7
    mask[0] = False
    idx, valid = _fps16(pts, mask)
    first = int(np.argmax(mask))
    ref = _fps_reference(pts, mask, 16, first)
    np.testing.assert_array_equal(np.asarray(idx), ref)
    assert bool(valid.all())
    idx_np, valid_np = G.fps_numpy(pts, mask, 16)
    np.testing.assert_array_equal(idx_np, ref)
    assert valid_np.all() and idx_np.dtype == np.int32
    # batched host version == per-element
    bidx, _ = G.fps_numpy(np.stack([pts, pts[::-1]]), np.stack([mask, mask[::-1]]), 16)
    np.testing.assert_array_equal(bidx[0], ref)
    np.testing.assert_array_equal(bidx[1], np.asarray(_fps16(pts[::-1].copy(), mask[::-1].copy())[0]))


def test_fps_padding_empty_duplicates_and_start():
    rng = np.random.default_rng(3)
    pts = _cloud(40, rng)
    mask = np.zeros(40, bool)
    mask[[5, 9, 17, 30, 31]] = True
    idx, valid = _fps16(pts, mask)
    idx, valid = np.asarray(idx), np.asarray(valid)
    assert valid.sum() == 5 and valid[:5].all()
    assert sorted(idx[:5]) == [5, 9, 17, 30, 31] and np.all(idx[5:] == idx[0])
    # zero valid points: all invalid, indices in range, no NaN anywhere
    idx0, valid0 = _fps16(np.full((40, 3), np.nan, np.float32), np.zeros(40, bool))
    assert not bool(valid0.any()) and np.all(np.asarray(idx0) == 0)
    # NaN in masked points does not disturb the choice
    pts_nan = pts.copy()
    pts_nan[~mask] = np.nan
    np.testing.assert_array_equal(np.asarray(_fps16(pts_nan, mask)[0]), idx)
    # duplicates: distinct indices are chosen before any repeat
    dup = np.concatenate([np.repeat(pts[:4], 5, axis=0), pts[20:]])  # 4 locations x 5 copies, 20 masked others
    dmask = np.arange(40) < 20
    di, dv = _fps16(dup, dmask)
    assert bool(dv.all()) and len(set(np.asarray(di).tolist())) == 16 and dmask[np.asarray(di)].all()
    assert len({tuple(dup[i]) for i in np.asarray(di)[:4]}) == 4  # first 4 picks cover the 4 locations
    # start index: an int, a masked int (falls back to first valid), a key (a valid point)
    i_int, _ = _fps16(pts, mask, start_index=17)
    assert int(i_int[0]) == 17
    i_bad, _ = _fps16(pts, mask, start_index=0)
    assert int(i_bad[0]) == 5
    keys = jax.random.split(jax.random.key(0), 12)
    starts = jax.jit(jax.vmap(lambda k: _fps16(pts, mask, start_index=k)[0][0]))(keys)
    starts = set(np.asarray(starts).tolist())
    assert starts <= {5, 9, 17, 30, 31} and len(starts) > 1
    i_np, _ = G.fps_numpy(pts, mask, 3, start_index=np.random.default_rng(0))
    assert mask[i_np[0]]
    with pytest.raises(ValueError, match="positive Python int"):
        G.farthest_point_sample(pts, mask, 0)


def test_fps_vmap_and_single_compile():
    traces = []

    @functools.partial(jax.jit, static_argnames="n")
    def f(p, m, n):
        traces.append(1)
        return jax.vmap(lambda a, b: G.farthest_point_sample(a, b, n))(p, m)

    rng = np.random.default_rng(4)
    for s in range(3):
        p = rng.normal(size=(3, 50, 3)).astype(np.float32)
        m = rng.random((3, 50)) < 0.8
        idx, valid = f(p, m, n=8)
        for b in range(3):
            np.testing.assert_array_equal(np.asarray(idx[b]), G.fps_numpy(p[b], m[b], 8)[0])
    assert len(traces) == 1


def test_random_subsample():
    mask = np.zeros(200, bool)
    mask[RNG.choice(200, 60, replace=False)] = True
    f = jax.jit(G.random_subsample, static_argnums=2)
    idx, valid = f(jax.random.key(0), mask, 32)
    idx = np.asarray(idx)
    assert bool(valid.all()) and mask[idx].all() and len(set(idx.tolist())) == 32
    idx2, valid2 = f(jax.random.key(1), mask, 100)
    idx2, valid2 = np.asarray(idx2), np.asarray(valid2)
    assert valid2.sum() == 60 and valid2[:60].all() and sorted(idx2[:60]) == sorted(np.nonzero(mask)[0])
    assert np.all(idx2[60:] == idx2[0])
    i0, v0 = f(jax.random.key(0), np.zeros(10, bool), 12)  # n > N and empty
    assert i0.shape == (12,) and not bool(v0.any())
    # roughly uniform over the valid points
    counts = np.zeros(200)
    many = jax.jit(jax.vmap(lambda k: G.random_subsample(k, mask, 6)[0]))(jax.random.split(jax.random.key(3), 500))
    np.add.at(counts, np.asarray(many).ravel(), 1)
    assert counts[~mask].sum() == 0 and counts[mask].min() > 20  # expected 50 each


# ----------------------------------------------------------------------------------------------------------- voxels


def _voxel_index_ref(p, bounds, dims):
    b = np.asarray(bounds, np.float64)
    ijk = []
    for a in range(3):
        s = (b[1, a] - b[0, a]) / dims[a]
        ijk.append(min(max(int(np.floor((float(p[a]) - b[0, a]) / s)), 0), dims[a] - 1))
    inside = bool(np.all(p >= b[0]) and np.all(p <= b[1]))
    return tuple(ijk), inside


def test_voxel_coords_faces_and_reference():
    rng = np.random.default_rng(5)
    dims = (4, 5, 6)
    pts = _cloud(300, rng, BOUNDS[0] - 0.05, BOUNDS[1] + 0.05)
    ijk, inside = _vc(pts, BOUNDS, dims)
    for p, got, ins in zip(pts, np.asarray(ijk), np.asarray(inside)):
        ref, rin = _voxel_index_ref(p, BOUNDS, dims)
        assert tuple(got) == ref and ins == rin
    faces = np.stack([BOUNDS[0], BOUNDS[1], [BOUNDS[1, 0], BOUNDS[0, 1], BOUNDS[1, 2]]])
    fi, fin = _vc(faces, BOUNDS, 8)
    np.testing.assert_array_equal(np.asarray(fi), [[0, 0, 0], [7, 7, 7], [7, 0, 7]])
    assert bool(fin.all())
    huge, hin = _vc(np.array([[1e30, -1e30, np.nan]], np.float32), BOUNDS, 8)
    np.testing.assert_array_equal(np.asarray(huge), [[7, 0, 0]])
    assert not bool(hin[0])
    # centres map back to their own voxel; flat ids round trip
    cen = _centers(BOUNDS, dims).reshape(-1, 3)
    ci, cin = _vc(cen, BOUNDS, dims)
    flat = _flat(ci, dims)
    np.testing.assert_array_equal(np.asarray(flat), np.arange(4 * 5 * 6))
    np.testing.assert_array_equal(np.asarray(_unflat(flat, dims)), np.asarray(ci))
    np.testing.assert_allclose(np.asarray(_v2w(np.array([0, 0, 0]), BOUNDS, 8)),
                               BOUNDS[0] + 0.5 * (BOUNDS[1] - BOUNDS[0]) / 8, atol=1e-7)
    with pytest.raises(ValueError, match="grid size"):
        G.voxel_coords(pts, BOUNDS, 0)


def _scatter_mean_ref(points, values, mask, bounds, dims):
    sums = np.zeros(dims + (values.shape[1],))
    counts = np.zeros(dims)
    for p, v, m in zip(points, values, mask):
        ijk, inside = _voxel_index_ref(p, bounds, dims)
        if m and inside:
            sums[ijk] += v
            counts[ijk] += 1
    return sums / np.maximum(counts, 1)[..., None], counts


_scatter = jax.jit(G.scatter_mean, static_argnums=4)


def test_scatter_mean_matches_loop_and_drops_outside_and_masked():
    rng = np.random.default_rng(6)
    dims = (3, 4, 5)
    pts = _cloud(400, rng, BOUNDS[0] - 0.1, BOUNDS[1] + 0.1)
    pts[:3] = [BOUNDS[0], BOUNDS[1], [BOUNDS[0, 0], BOUNDS[1, 1], 0.0]]  # on faces: kept
    vals = rng.normal(size=(400, 2)).astype(np.float32)
    mask = rng.random(400) < 0.8
    mask[:3] = True
    vals[~mask] = np.nan  # must not leak
    vol, counts = _scatter(pts, vals, mask, BOUNDS, dims)
    ref, ref_counts = _scatter_mean_ref(pts, np.nan_to_num(vals), mask, BOUNDS, dims)
    np.testing.assert_allclose(np.asarray(counts), ref_counts)
    np.testing.assert_allclose(np.asarray(vol), ref, atol=1e-5)
    assert vol.shape == dims + (2,) and counts.dtype == jnp.float32
    # empty mask: all zeros, no NaN
    v0, c0 = _scatter(pts, vals, np.zeros(400, bool), BOUNDS, dims)
    assert float(jnp.abs(v0).max()) == 0.0 and float(c0.sum()) == 0.0
    # gradient w.r.t. the values: d(sum of means)/dv = 1 / count of the point's voxel
    g = jax.jit(jax.grad(lambda v: jnp.sum(G.scatter_mean(pts, v, mask, BOUNDS, dims)[0])))(np.nan_to_num(vals))
    ijk = [(_voxel_index_ref(p, BOUNDS, dims)) for p in pts]
    expect = np.array([1.0 / ref_counts[i] if (m and ins) else 0.0 for (i, ins), m in zip(ijk, mask)])
    np.testing.assert_allclose(np.asarray(g), np.repeat(expect[:, None], 2, 1), atol=1e-6)


def test_occupancy_and_feature_volume():
    rng = np.random.default_rng(7)
    D = 5
    pts = _cloud(150, rng)
    rgb = rng.random((150, 3)).astype(np.float32)
    mask = rng.random(150) < 0.9
    occ = _occ(pts, rgb, mask, BOUNDS, D)
    assert occ.shape == (D, D, D, 10)
    ref_rgb, counts = _scatter_mean_ref(pts, 2 * rgb - 1, mask, BOUNDS, (D,) * 3)
    ref_xyz, _ = _scatter_mean_ref(pts, pts, mask, BOUNDS, (D,) * 3)
    ch = G.OCCUPANCY_CHANNELS
    np.testing.assert_allclose(np.asarray(occ[..., ch["rgb"]]), ref_rgb, atol=1e-5)
    np.testing.assert_allclose(np.asarray(occ[..., ch["xyz"]]), ref_xyz, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(occ[..., 9]), (counts > 0).astype(np.float32))
    for i, j, k in itertools.product(range(D), repeat=3):
        np.testing.assert_allclose(np.asarray(occ[i, j, k, 6:9]), np.array([i, j, k]) / D, atol=1e-7)
    empty = counts == 0
    assert empty.any() and float(jnp.abs(occ[..., :6][empty]).max()) == 0.0
    occ01 = _occ(pts, rgb, mask, BOUNDS, D, normalize_rgb=False)
    ref01, _ = _scatter_mean_ref(pts, rgb, mask, BOUNDS, (D,) * 3)
    np.testing.assert_allclose(np.asarray(occ01[..., :3]), ref01, atol=1e-5)
    feats = rng.normal(size=(150, 7)).astype(np.float32)
    fv = _featvol(pts, feats, mask, BOUNDS, D)
    np.testing.assert_allclose(np.asarray(fv), _scatter_mean_ref(pts, feats, mask, BOUNDS, (D,) * 3)[0], atol=1e-5)
    with pytest.raises(ValueError, match="rgb must have shape"):
        G.occupancy_volume(pts, rgb[:, :2], mask, BOUNDS, D)


# ----------------------------------------------------------------------------------------------------------- trilinear


def _trilinear_ref(vol, f, border=False):
    """Manual grid_sample(align_corners=False) formula at continuous voxel-centre coordinates f (N, 3)."""
    dims = vol.shape[:3]
    out = np.zeros((len(f), vol.shape[3]))
    for n, x in enumerate(f):
        if border:
            x = np.clip(x, 0, np.array(dims) - 1)
        x0 = np.floor(x).astype(int)
        t = x - x0
        for corner in itertools.product((0, 1), repeat=3):
            c = x0 + np.array(corner)
            if np.all(c >= 0) and np.all(c < np.array(dims)):
                w = np.prod(np.where(np.array(corner) == 1, t, 1 - t))
                out[n] += w * vol[tuple(c)]
    return out


def _to_f(points, bounds, dims):
    b = np.asarray(bounds, np.float64)
    return (np.asarray(points, np.float64) - b[0]) / (b[1] - b[0]) * np.array(dims) - 0.5


_tri = jax.jit(G.trilinear_sample, static_argnames="padding_mode")


def test_point_moments_match_per_voxel_covariance_and_show_a_bar_direction():
    """geometry.point_moments: 12 x the in-voxel covariance (voxel units) against a per-voxel numpy loop on random
    clouds (masked and outside points dropped, voxels of 0 or 1 point 0); points along a segment of direction theta
    inside one voxel give a covariance whose principal axis is theta."""
    rng = np.random.default_rng(0)
    b = np.array([[-0.3, -0.2, 0.0], [0.3, 0.4, 0.5]], np.float32)
    D = (4, 5, 3)
    pts = rng.uniform(b[0] - 0.05, b[1] + 0.05, (300, 3)).astype(np.float32)
    mask = rng.uniform(size=300) > 0.2
    got = np.asarray(G.point_moments(jnp.asarray(pts), jnp.asarray(mask), b, D))
    assert got.shape == D + (6,)
    size = (b[1] - b[0]) / np.asarray(D)
    f = (pts - b[0]) / size
    ijk = np.clip(np.floor(f), 0, np.asarray(D) - 1).astype(int)
    keep = mask & np.all((pts >= b[0]) & (pts <= b[1]), -1)
    want = np.zeros(D + (6,))
    for v in {tuple(x) for x in ijk[keep]}:
        sel = keep & np.all(ijk == v, -1)
        if sel.sum() < 2:
            continue
        u = f[sel] - np.asarray(v)
        c = np.cov(u.T, bias=True)
        want[v] = 12 * np.array([c[0, 0], c[1, 1], c[2, 2], c[0, 1], c[0, 2], c[1, 2]])
    np.testing.assert_allclose(got, want, atol=2e-5)
    for theta in (0.3, 1.2, -0.7):  # a bar through one voxel's centre
        t = np.linspace(-0.4, 0.4, 41)
        c0 = b[0] + (np.array([1, 2, 1]) + 0.5) * size
        line = c0 + np.stack([t * np.cos(theta), t * np.sin(theta), 0 * t], -1) * size.min()
        m = np.asarray(G.point_moments(jnp.asarray(line, jnp.float32), None, b, D))[1, 2, 1]
        s2 = np.diag(size[:2])  # back to metres: these voxels are not cubes
        w, vecs = np.linalg.eigh(s2 @ np.array([[m[0], m[3]], [m[3], m[1]]]) @ s2)
        ang = np.arctan2(vecs[1, -1], vecs[0, -1])
        assert abs((ang - theta + np.pi / 2) % np.pi - np.pi / 2) < 0.02, (ang, theta)
        assert w[0] < 1e-6 < w[-1]


def test_trilinear_matches_formula_map_coordinates_and_centres():
    rng = np.random.default_rng(8)
    dims = (4, 5, 3)
    vol = rng.normal(size=dims + (2,)).astype(np.float32)
    pts = _cloud(200, rng, BOUNDS[0] - 0.1, BOUNDS[1] + 0.1)  # some outside: zero padding
    far = np.array([[10.0, 0, 0], [0, -10.0, 0]], np.float32)
    cen = np.asarray(_centers(BOUNDS, dims)).reshape(-1, 3)
    allp = np.concatenate([pts, far, cen])  # one compiled call for all three checks
    got_all = np.asarray(_tri(vol, allp, BOUNDS))
    got = got_all[:200]
    f = _to_f(pts, BOUNDS, dims)
    np.testing.assert_allclose(got, _trilinear_ref(vol.astype(np.float64), f), atol=1e-5)
    interior = np.all((f >= 0) & (f <= np.array(dims) - 1), axis=1)
    assert interior.sum() > 20
    for c in range(2):
        mc = ndimage.map_coordinates(vol[..., c].astype(np.float64), f[interior].T, order=1)
        np.testing.assert_allclose(got[interior, c], mc, atol=1e-5)
    assert float(np.abs(got_all[200:202]).max()) == 0.0
    np.testing.assert_allclose(got_all[202:], vol.reshape(-1, 2), atol=1e-5)
    # border padding and the normalised variant
    gb = np.asarray(_tri(vol, pts, BOUNDS, padding_mode="border"))
    np.testing.assert_allclose(gb, _trilinear_ref(vol.astype(np.float64), f, border=True), atol=1e-5)
    gn = np.asarray(_trin(vol, _w2n(pts, BOUNDS)))
    np.testing.assert_allclose(gn, got, atol=1e-5)
    # batched points (..., 3)
    assert _tri(vol, pts.reshape(10, 20, 3), BOUNDS).shape == (10, 20, 2)
    with pytest.raises(ValueError, match="padding_mode"):
        G.trilinear_sample(vol, pts, BOUNDS, padding_mode="reflect")


def test_trilinear_on_bounds_faces():
    D = 4
    vol = np.ones((D, D, D, 1), np.float32)
    # at a face, half a voxel beyond the outer centre: zero padding halves the value per axis; border keeps 1
    p = np.stack([BOUNDS[0], BOUNDS[1], [BOUNDS[0, 0], 0.0, 0.28]]).astype(np.float32)
    np.testing.assert_allclose(np.asarray(_tri(vol, p, BOUNDS))[:, 0], [0.125, 0.125, 0.5], atol=1e-5)
    np.testing.assert_allclose(np.asarray(_tri(vol, p, BOUNDS, padding_mode="border"))[:, 0], 1.0, atol=1e-6)


def test_trilinear_gradients_float64():
    rng = np.random.default_rng(9)
    dims = (3, 4, 5)
    with enable_x64():
        vol = jnp.asarray(rng.normal(size=dims + (2,)))
        # continuous coordinates with fractional parts in [0.15, 0.85] (away from the kinks), some outside
        f = rng.integers(-1, 4, size=(12, 3)) + rng.uniform(0.15, 0.85, size=(12, 3))
        b = np.asarray(BOUNDS, np.float64)
        pts = jnp.asarray(b[0] + (f + 0.5) / np.array(dims) * (b[1] - b[0]))
        check_grads(jax.jit(lambda v, p: G.trilinear_sample(v, p, b)), (vol, pts), order=1, modes=("rev",), eps=1e-6)
        # analytic check of d/dvolume: the weights of the reference formula
        g = jax.jit(jax.grad(lambda v: jnp.sum(G.trilinear_sample(v, pts, b)[:, 0])))(vol)
        expect = np.zeros(dims)
        fr = _to_f(np.asarray(pts), b, dims)
        for d in range(int(np.prod(dims))):
            e = np.zeros(dims + (1,))
            e.reshape(-1)[d] = 1
            expect.reshape(-1)[d] = _trilinear_ref(e, fr).sum()
        np.testing.assert_allclose(np.asarray(g[..., 0]), expect, atol=1e-12)
        assert float(jnp.abs(g[..., 1]).max()) == 0.0


# ----------------------------------------------------------------------------------------------------------- pooling


def test_patchify_mean_and_errors():
    v = RNG.normal(size=(6, 4, 8, 3)).astype(np.float32)
    out = np.asarray(_patch(v, 2))
    ref = np.zeros((3, 2, 4, 3))
    for i, j, k in itertools.product(range(3), range(2), range(4)):
        ref[i, j, k] = v[2 * i:2 * i + 2, 2 * j:2 * j + 2, 2 * k:2 * k + 2].mean(axis=(0, 1, 2))
    np.testing.assert_allclose(out, ref, atol=1e-6)
    assert _patch(np.stack([v, v]), 2).shape == (2, 3, 2, 4, 3)
    with pytest.raises(ValueError, match="not divisible by patch size 4"):
        G.patchify_mean(v, 4)


def _adaptive_ref(v, out):
    ox, oy, oz = out
    dx, dy, dz = v.shape[:3]
    res = np.zeros((ox, oy, oz, v.shape[3]))
    rng_ = lambda i, n, o: (int(np.floor(i * n / o)), int(np.ceil((i + 1) * n / o)))  # noqa: E731
    for i, j, k in itertools.product(range(ox), range(oy), range(oz)):
        (a0, a1), (b0, b1), (c0, c1) = rng_(i, dx, ox), rng_(j, dy, oy), rng_(k, dz, oz)
        res[i, j, k] = v[a0:a1, b0:b1, c0:c1].mean(axis=(0, 1, 2))
    return res


def test_adaptive_avg_pool3d_matches_pytorch_bins():
    v = RNG.normal(size=(100, 10, 13, 2)).astype(np.float32)
    out = np.asarray(_adapt(v, (7, 7, 5)))
    np.testing.assert_allclose(out, _adaptive_ref(v.astype(np.float64), (7, 7, 5)), atol=1e-5)
    v2 = RNG.normal(size=(8, 8, 8, 1)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(_adapt(v2, 4)), np.asarray(_patch(v2, 2)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(_adapt(v2, 8)), v2, atol=1e-6)


# ------------------------------------------------------------------------------------------------------ chamfer / kNN


_nn = jax.jit(G.nearest_sq_dist, static_argnames="chunk")
_cd = jax.jit(G.chamfer_l2, static_argnames="chunk")


def test_nearest_sq_dist_matches_kdtree_with_masks_and_odd_chunks():
    rng = np.random.default_rng(10)
    a, b = _cloud(333, rng), _cloud(250, rng)
    mb = rng.random(250) < 0.6
    d2, idx = _nn(a, b, mb, chunk=64)  # 333 = 5 chunks of 64 + 13
    dist, ref_idx = cKDTree(b[mb]).query(a)
    np.testing.assert_allclose(np.asarray(d2), dist ** 2, rtol=1e-5, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(idx), np.nonzero(mb)[0][ref_idx])
    d2e, idxe = _nn(a, b, np.zeros(250, bool), chunk=64)
    assert np.all(np.isinf(np.asarray(d2e))) and np.all(np.asarray(idxe) == 0)


def test_chamfer_l2_matches_kdtree_and_handles_empty_masks():
    rng = np.random.default_rng(11)
    a, b = _cloud(300, rng), _cloud(200, rng)
    ma, mb = rng.random(300) < 0.7, rng.random(200) < 0.8
    a_nan = a.copy()
    a_nan[~ma] = np.nan  # masked rows may hold NaN
    got = float(_cd(a_nan, b, ma, mb, chunk=128))
    ref = np.mean(cKDTree(b[mb]).query(a[ma])[0] ** 2) + np.mean(cKDTree(a[ma]).query(b[mb])[0] ** 2)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    np.testing.assert_allclose(float(_cd(a, b, None, None, chunk=128)), np.mean(cKDTree(b).query(a)[0] ** 2)
                               + np.mean(cKDTree(a).query(b)[0] ** 2), rtol=1e-5)
    inside_b = np.concatenate([b, b[:100]])  # same shapes as (a, b): no recompilation
    assert float(_cd(inside_b, b, None, None, chunk=128)) == 0.0
    z = np.zeros(300, bool)
    vg = jax.jit(jax.value_and_grad(lambda p, m1, m2: G.chamfer_l2(p, b, m1, m2, chunk=128)))
    for m1, m2 in ((z, mb), (ma, np.zeros(200, bool)), (z, np.zeros(200, bool))):
        v, g = vg(a_nan, m1, m2)
        assert float(v) == 0.0 and np.all(np.isfinite(np.asarray(g)))
    g = vg(a_nan, ma, mb)[1]
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g[~ma]).max()) == 0.0


def test_chamfer_l2_gradient_float64():
    rng = np.random.default_rng(12)
    with enable_x64():
        a = jnp.asarray(rng.normal(size=(40, 3)))
        b = jnp.asarray(rng.normal(size=(30, 3)))
        mb = jnp.asarray(rng.random(30) < 0.8)
        f = lambda x, y: G.chamfer_l2(x, y, None, mb, chunk=16)  # noqa: E731
        check_grads(jax.jit(f), (a, b), order=1, modes=("rev",), eps=1e-6)
        # gradient w.r.t. a of the a->b term is 2 (a - nn(a)) / N: the matched-pair formula
        ga = jax.jit(jax.grad(lambda x: G.chamfer_l2_directional(x, b, None, mb, chunk=16)))(a)
        bv = np.asarray(b)[np.asarray(mb)]
        nn = bv[cKDTree(bv).query(np.asarray(a))[1]]
        np.testing.assert_allclose(np.asarray(ga), 2 * (np.asarray(a) - nn) / 40, atol=1e-12)


def test_knn_matches_kdtree():
    rng = np.random.default_rng(13)
    pts = _cloud(150, rng)
    m = rng.random(150) < 0.8
    f = jax.jit(G.knn_with_sq_dist, static_argnames=("k", "chunk"))
    idx, d2 = f(pts, pts, k=5, mask=None, chunk=32)
    dist, ref = cKDTree(pts).query(pts, k=5)
    np.testing.assert_array_equal(np.asarray(idx), ref)
    np.testing.assert_array_equal(np.asarray(idx[:, 0]), np.arange(150))  # self first
    np.testing.assert_allclose(np.asarray(d2), dist ** 2, rtol=1e-5, atol=1e-10)
    q = _cloud(20, rng)
    idx_m = np.asarray(f(q, pts, k=4, mask=m, chunk=7)[0])
    np.testing.assert_array_equal(idx_m, np.nonzero(m)[0][cKDTree(pts[m]).query(q, k=4)[1]])
    # fewer valid points than k: missing slots repeat the nearest, with infinite distance
    few = np.zeros(150, bool)
    few[[3, 70]] = True
    i3, d3 = f(q, pts, k=4, mask=few, chunk=7)
    i3, d3 = np.asarray(i3), np.asarray(d3)
    assert set(i3[:, :2].ravel()) <= {3, 70} and np.all(i3[:, 2:] == i3[:, :1]) and np.all(np.isinf(d3[:, 2:]))
    with pytest.raises(ValueError, match="k must be"):
        G.knn(q, pts, 0)


def test_chamfer_65k_never_materialises_pairs():
    """Compile only: a 65k x 65k Chamfer with its gradient needs O(N) scratch, not the 17 GB pair matrix."""
    s = jax.ShapeDtypeStruct((65536, 3), jnp.float32)
    compiled = jax.jit(jax.value_and_grad(lambda a, b: G.chamfer_l2(a, b))).lower(s, s).compile()
    mem = compiled.memory_analysis()
    if mem is None:  # pragma: no cover - backend without memory analysis
        pytest.skip("no memory analysis on this backend")
    assert mem.temp_size_in_bytes < 64 * 2**20


def test_yaw_readability_helpers_recover_a_bars_axis():
    """benchmarks.yaw_readability: the principal axis of a thin bar's points, of their voxel centroids and (coarser)
    of the occupied voxels' centres, at the bar's yaw mod 180 deg; fold() maps angles into (-90, 90] deg."""
    from benchmarks.yaw_readability import axis_angle, fold, voxel_points

    rng = np.random.default_rng(0)
    for yaw in np.deg2rad([-80.0, -30.0, 0.0, 25.0, 60.0, 89.0]):
        t = rng.uniform(-0.035, 0.035, 200)
        w = rng.uniform(-0.009, 0.009, 200)
        d = np.array([np.cos(yaw), np.sin(yaw)])
        n = np.array([-d[1], d[0]])
        xy = 0.1 + t[:, None] * d + w[:, None] * n
        pts = np.concatenate([xy, np.full((200, 1), 0.1)], 1)
        for est, tol in ((axis_angle(xy), 2.0), (axis_angle(voxel_points(pts, np.zeros(3), np.ones(3) * 0.64, 32)[0][:, :2]), 10.0)):
            err = abs(np.degrees(fold(np.asarray(est - yaw))))
            assert err < tol, (np.degrees(yaw), err)
    cen, ctr = voxel_points(np.array([[0.01, 0.01, 0.01], [0.015, 0.005, 0.01], [0.03, 0.01, 0.01]]), np.zeros(3),
                            np.ones(3), 50)
    np.testing.assert_allclose(cen, [[0.0125, 0.0075, 0.01], [0.03, 0.01, 0.01]])
    np.testing.assert_allclose(ctr, [[0.01, 0.01, 0.01], [0.03, 0.01, 0.01]])
    assert np.isnan(axis_angle(np.zeros((1, 2))))
    np.testing.assert_allclose(np.degrees(fold(np.deg2rad(np.array([91.0, -90.0, 180.0])))), [-89.0, 90.0, 0.0], atol=1e-9)
