import numpy as np
import pytest

from envs import cameras, workspace


def test_ring_rigs_look_at_centre():
    rig = cameras.surround_rig(32, 32)
    assert rig.K.shape == (8, 3, 3) and rig.cam2world.shape == (8, 4, 4)
    c2w = np.asarray(rig.cam2world)
    centre = np.asarray(workspace.WORKSPACE_CENTRE)
    for T in c2w:
        fwd = T[:3, 2]
        to_c = centre - T[:3, 3]
        assert np.allclose(fwd, to_c / np.linalg.norm(to_c), atol=1e-5)
        # image "down" (y) points downwards in the world
        assert T[2, 1] < 0
    az = np.degrees(np.arctan2(c2w[:, 1, 3], c2w[:, 0, 3])) % 360
    assert np.allclose(np.sort(az), np.arange(0, 360, 45), atol=1e-3)


def test_novel_cameras_far_from_supervision():
    sup = cameras.surround_rig(16, 16, 8)
    novel = cameras.novel_rig(16, 16, 18)
    assert novel.num_views == 18
    assert cameras.min_angular_separation_deg(sup, novel) >= cameras.MIN_NOVEL_SEPARATION_DEG


def test_shifted_front_rotates_about_base_and_keeps_height():
    base = np.asarray(workspace.ROBOT_BASE)
    f0 = cameras.shifted_front_pose(0.0)
    for a in (-90.0, -30.0, 15.0, 75.0):
        f = cameras.shifted_front_pose(a)
        assert np.isclose(f[2, 3], f0[2, 3])
        r0, r1 = f0[:2, 3] - base[:2], f[:2, 3] - base[:2]
        assert np.isclose(np.linalg.norm(r0), np.linalg.norm(r1))
        ang = np.degrees(np.arctan2(r1[1], r1[0]) - np.arctan2(r0[1], r0[0]))
        assert np.isclose((ang + 180) % 360 - 180, a, atol=1e-6)
        # still looking at the workspace centre, which projects to the image centre
        K = cameras.intrinsics(cameras.FRONT_FOVY_DEG, 64, 64)
        w2c = np.linalg.inv(f)
        p = w2c @ np.r_[workspace.WORKSPACE_CENTRE, 1.0]
        uv = (K @ p[:3])[:2] / p[2]
        assert np.allclose(uv, [32, 32], atol=1e-6)


@pytest.mark.parametrize("level,lo,hi", [("moderate", 0, 30), ("large", 60, 90)])
def test_shift_samplers(level, lo, hi):
    a = cameras.sample_shift_azimuths(0, level, 2000)
    assert np.all((np.abs(a) >= lo) & (np.abs(a) <= hi))
    assert (a > 0).mean() > 0.4 and (a < 0).mean() > 0.4  # random sign
    assert np.array_equal(a, cameras.sample_shift_azimuths(0, level, 2000))  # seeded
    assert np.all(cameras.sample_shift_azimuths(1, "none", 5) == 0)
    with pytest.raises(ValueError, match="unknown shift level 'huge'"):
        cameras.sample_shift_azimuths(0, "huge", 3)


def test_bad_rigs_are_rejected():
    K = cameras.intrinsics(45, 32, 32)[None]
    T = cameras.look_at((1, 0, 1), (0, 0, 0))[None]
    cameras.validate_rig(K, T)
    bad = T.copy()
    bad[0, :3, 0] *= 2.0
    with pytest.raises(ValueError, match="not orthonormal"):
        cameras.validate_rig(K, bad)
    Kb = K.copy()
    Kb[0, 0, 0] = -5.0
    with pytest.raises(ValueError, match="fx=-5"):
        cameras.validate_rig(Kb, T)
    with pytest.raises(ValueError, match="height must be a positive integer, got 0"):
        cameras.intrinsics(45, 0, 32)
    with pytest.raises(ValueError, match="unknown rig 'side'"):
        cameras.named_rig("side", 8, 8)
