import os

import numpy as np
import pytest

from envs import episodes


def _arrays(n=5, m=2, v=1, h=4, w=4):
    return dict(
        format_version=episodes.FORMAT_VERSION, task="t", instruction="do it", rig="front", variation=1, seed=0,
        control_dt=0.05, qpos=np.zeros((n, 7)), qvel=np.zeros((n, 6)), tcp_pos=np.zeros((n, 3)),
        tcp_quat=np.tile([1.0, 0, 0, 0], (n, 1)), finger_pos=np.zeros((n, 2)), gripper_open=np.ones(n, bool),
        ignore_collisions=np.zeros(n, bool), keyframes=np.array([2, 4]), image_frames=np.array([0, 2]),
        rgb=np.zeros((m, v, h, w, 3), np.uint8), depth=episodes.encode_depth(np.full((m, v, h, w), 0.8)),
        K=np.eye(3)[None], cam2world=np.eye(4)[None],
    )


def test_round_trip_and_depth_precision(tmp_path):
    p = episodes.write_atomic(str(tmp_path / "t" / "episode_0_00000.npz"), _arrays())
    ep = episodes.read(p)
    assert ep.task == "t" and ep.instruction == "do it" and ep.num_frames == 5
    assert np.allclose(ep.depth(1), 0.8, atol=episodes.DEPTH_SCALE)
    assert ep.image_slot(2) == 1
    with pytest.raises(KeyError, match="frame 3"):
        ep.image_slot(3)
    assert episodes.list_episodes(str(tmp_path)) == [p]
    assert not [f for f in os.listdir(tmp_path / "t") if f.startswith(".tmp")]


def test_missing_keys_and_corrupt_files(tmp_path):
    a = _arrays()
    del a["rgb"]
    with pytest.raises(ValueError, match=r"lacks required keys \['rgb'\]"):
        episodes.write_atomic(str(tmp_path / "x.npz"), a)
    bad = tmp_path / "t" / "episode_0_00001.npz"
    bad.parent.mkdir(parents=True, exist_ok=True)
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read episode"):
        episodes.read(str(bad))


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    path = tmp_path / "t" / "episode_0_00002.npz"

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError):
        episodes.write_atomic(str(path), _arrays())
    assert not path.exists() and not [f for f in os.listdir(path.parent) if f.startswith(".tmp")]


def test_image_frames_and_depth_range():
    assert episodes.image_frames(25, [7, 24]).tolist() == [0, 7, 10, 20, 24]
    with pytest.raises(ValueError, match="exceeds"):
        episodes.encode_depth(np.array([10.0]))


def test_episodes_of_another_expert_version_are_refused(tmp_path):
    """A folder collected by an older expert (turn_tap's v1 turned by the handle's yaw sign) is refused by name, not
    reused; files written before the version was recorded count as version 1."""
    from envs import tasks
    from experiments.prepare import check_expert_versions
    from gem3d_jax.errors import DataError

    root = str(tmp_path)
    assert tasks.task_class("turn_tap").expert_version == 2 and tasks.task_class("meat_on_grill").expert_version == 1
    old = episodes.write_atomic(os.path.join(root, "turn_tap", "episode_0_00000.npz"), _arrays())
    episodes.write_atomic(os.path.join(root, "meat_on_grill", "episode_0_00000.npz"), _arrays())
    assert episodes.expert_version(old) == 1
    check_expert_versions(root, ["meat_on_grill", "close_jar"])  # version 1 and no files: nothing to refuse
    with pytest.raises(DataError, match=r"turn_tap's expert version 1, and this code's expert is version 2") as e:
        check_expert_versions(root, ["meat_on_grill", "turn_tap"])
    assert os.path.join(root, "turn_tap") in str(e.value) and os.path.exists(old)  # named, and nothing deleted
    episodes.write_atomic(old, dict(_arrays(), expert_version=2))
    check_expert_versions(root, ["turn_tap"])
    assert episodes.expert_version(old) == 2
