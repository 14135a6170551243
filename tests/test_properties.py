"""Property tests (hypothesis): random config overrides, in and out of the fields' domains, raise nothing but the
project's ConfigError and never leave a field outside its domain; random rigs and geom poses into the ray caster (one
compiled shape) raise nothing but the project's errors and never give NaN for valid inputs. Small example counts keep
these within a few seconds (the compile of the caster dominates)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")  # the test extra (pyproject.toml)
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from gem3d_jax import config as config_lib  # noqa: E402
from gem3d_jax.errors import ConfigError, ConfigWarning, Gem3dError  # noqa: E402

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _leaf_paths(cfg, prefix=""):
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out += _leaf_paths(v, f"{prefix}{f.name}.")
        else:
            out.append((f"{prefix}{f.name}", v))
    return out


def _presets():
    from experiments import configs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConfigWarning)
        return {"pretrain": configs.pretrain_preset("tiny"), "policy": configs.policy_preset("tiny")}


PRESETS = _presets()
PATHS = {k: _leaf_paths(v) for k, v in PRESETS.items()}

# Values a user might type: numbers of every sign and size, non-finite ones, words, lists and the field's own value
# nudged (mostly inside the domain).
WORDS = st.sampled_from(["", "none", "true", "no", "nan", "inf", "-inf", "1e400", "0x10", "close_jar", "cosine",
                         "all", "front", "peract", "1,2", "0,0,0,-1,1,1", "-0.3,-0.3,0,0.3,0.3,0.6", "3.5", "-1", "0"])
NUMBERS = st.one_of(st.integers(-10, 10**6), st.floats(allow_nan=True, allow_infinity=True, width=32),
                    st.floats(-1e3, 1e3))


def _nudge(current, draw):
    if isinstance(current, bool):
        return str(not current)
    if isinstance(current, int):
        return str(current + draw(st.integers(-3, 3)))
    if isinstance(current, float):
        return repr(current * draw(st.sampled_from([0.0, 0.5, 1.0, 2.0, -1.0])))
    if isinstance(current, tuple):
        return ",".join(str(x) for x in current[: draw(st.integers(0, len(current)))])
    return str(current)


@st.composite
def overrides(draw, kind):
    argv = []
    for _ in range(draw(st.integers(1, 3))):
        path, current = draw(st.sampled_from(PATHS[kind]))
        how = draw(st.sampled_from(["word", "number", "nudge"]))
        value = draw(WORDS) if how == "word" else str(draw(NUMBERS)) if how == "number" else _nudge(current, draw)
        argv += [f"--{path}", value]
    return argv


def _in_domains(cfg):
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            _in_domains(v)
        elif f.name in getattr(type(cfg), "_domains", {}):
            assert type(cfg)._domains[f.name].check(v) is None, (type(cfg).__name__, f.name, v)


@pytest.mark.parametrize("kind", ["pretrain", "policy"])
@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_random_overrides_give_a_valid_config_or_a_config_error(kind, data):
    argv = data.draw(overrides(kind))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConfigWarning)
        try:
            run = config_lib.apply_overrides(PRESETS[kind], argv)
        except ConfigError as e:
            assert e.field and "\n" not in str(e)  # names a field, on one line (what the CLI prints)
            return
        _in_domains(run)
        back = config_lib.from_dict(type(run), config_lib.to_dict(run))  # and it survives its config.json
    assert config_lib.diff(back, run) == []


def test_every_config_field_declares_a_domain():
    """A field added without a domain (or a domain naming no field) fails here, naming it."""
    from gem3d_jax.config import CollectConfig
    from gem3d_jax.policy import config as pol
    from gem3d_jax.pretrain import config as pre

    classes = [CollectConfig] + [getattr(pre, n) for n in pre.__all__ if isinstance(getattr(pre, n), type)] + \
        [getattr(pol, n) for n in ("PolicyConfig", "PolicyDataConfig", "PolicyTrainConfig", "EvalConfig", "PolicyRun")]
    missing = {c.__name__: config_lib.undeclared_fields(c) for c in classes}
    assert {k: v for k, v in missing.items() if v} == {}


def test_shift_names_match_the_cameras():
    from envs import cameras
    from gem3d_jax.policy.config import SHIFT_NAMES

    assert tuple(cameras.SHIFT_LEVELS) == SHIFT_NAMES


# ------------------------------------------------------------------------------------------------ ray caster

H = W = 12
XML = """<mujoco><worldbody><light pos="0 0 2" dir="0 0 -1"/>
  <geom type="plane" size="1 1 0.1"/><geom type="box" size="0.1 0.05 0.02" pos="0.1 0 0.05"/>
  <geom type="sphere" size="0.05"/><geom type="capsule" size="0.03 0.05"/><geom type="cylinder" size="0.04 0.03"/>
  <geom type="ellipsoid" size="0.05 0.03 0.02"/></worldbody></mujoco>"""


@pytest.fixture(scope="module")
def caster():
    import mujoco

    from envs.render import RayCaster

    return RayCaster(mujoco.MjModel.from_xml_string(XML))


def _quat_to_mat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


finite = st.floats(-1.0, 1.0, allow_nan=False)
quat = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


@st.composite
def scenes(draw, valid: bool):
    """(geom_xpos (6, 3), geom_xmat (6, 9), K (2, 3, 3), cam2world (2, 4, 4)): two cameras looking at random points
    from random eyes with random fields of view; with ``valid`` False one value is spoiled."""
    from envs import cameras

    pos = np.array([[draw(finite) for _ in range(3)] for _ in range(6)]) * 0.3
    mat = np.stack([_quat_to_mat(np.asarray(draw(quat))).reshape(9) for _ in range(6)])
    Ks, c2ws = [], []
    for _ in range(2):
        eye = np.array([draw(st.floats(-3, 3)) for _ in range(3)])
        target = eye + np.array([draw(finite) for _ in range(3)])
        if np.linalg.norm(target - eye) < 1e-3:
            target = eye + np.array([0.0, 0.0, -1.0])
        Ks.append(cameras.intrinsics(draw(st.floats(5.0, 170.0)), H, W))
        c2ws.append(cameras.look_at(eye, target))
    K, c2w = np.stack(Ks), np.stack(c2ws)
    if not valid:
        spoil = draw(st.sampled_from(["pos_nan", "mat_inf", "K_neg", "K_nan", "rot_skew", "c2w_nan", "size"]))
        if spoil == "pos_nan":
            pos[draw(st.integers(0, 5)), 0] = np.nan
        elif spoil == "mat_inf":
            mat[draw(st.integers(0, 5)), 4] = np.inf
        elif spoil == "K_neg":
            K[1, 0, 0] = -abs(K[1, 0, 0])
        elif spoil == "K_nan":
            K[0, 1, 2] = np.nan
        elif spoil == "rot_skew":
            c2w[0, :3, 0] *= 1.5
        elif spoil == "c2w_nan":
            c2w[1, 2, 3] = np.nan
        return pos, mat, K, c2w, spoil
    return pos, mat, K, c2w, None


@settings(max_examples=25, **SETTINGS)
@given(s=scenes(valid=True))
def test_ray_caster_gives_finite_images_for_valid_scenes(caster, s):
    from gem3d_jax.geometry import Rig

    pos, mat, K, c2w, _ = s
    rig = Rig(K=K.astype(np.float32), cam2world=c2w.astype(np.float32))
    obs = caster.render(pos.astype(np.float32), mat.astype(np.float32), rig, H, W)
    rgb, depth, seg = (np.asarray(x) for x in obs)
    assert rgb.shape == (2, H, W, 3) and np.isfinite(rgb).all() and np.isfinite(depth).all()
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0 and depth.min() >= 0.0
    assert ((seg == -1) == (depth == 0)).all() and seg.max() < 6


@settings(max_examples=25, **SETTINGS)
@given(s=scenes(valid=False))
def test_ray_caster_refuses_invalid_scenes_with_project_errors(caster, s):
    from gem3d_jax.geometry import Rig

    pos, mat, K, c2w, spoil = s
    height = 0 if spoil == "size" else H
    with pytest.raises(Gem3dError):
        caster.render(pos, mat, Rig(K=K, cam2world=c2w), height, W)
