"""Bad input, as a new user would give it, through the CLIs (``main()`` in-process) and the public API: each is refused
with the project's own error type and a message naming the field, flag or file (a CLI prints one line and exits 2),
nothing is compiled, and nothing is written for inputs refused at the door (the working directory stays empty)."""

from __future__ import annotations

import importlib
import json
import os
import shutil

import numpy as np
import pytest

from gem3d_jax.errors import (ConfigError, DataError, Gem3dError, InputError, MissingDataError, UnknownNameError)

FIX = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "old_runs")
PRE, POL = os.path.join(FIX, "pretrain"), os.path.join(FIX, "policy")


def _cli(module: str, argv, capsys) -> tuple[int, str]:
    """Exit code and stderr of ``python -m experiments.<module> argv`` run in-process (argparse's own refusals, e.g. an
    unknown --preset choice, exit 2 through SystemExit)."""
    main = importlib.import_module(f"experiments.{module}").main
    try:
        rc = main(list(argv))
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err


# (module, argv, what the one line must name). Every case runs in an empty working directory that must stay empty.
CLI_CASES = [
    ("pretrain", ["--train.steps", "0"], "train.steps=0: must be an int >= 1"),
    ("pretrain", ["--train.steps", "-5"], "train.steps=-5"),
    ("pretrain", ["--train.ckpt_every", "0"], "train.ckpt_every=0"),
    ("pretrain", ["--train.log_every", "0"], "train.log_every=0"),
    ("pretrain", ["--train.batch_size", "0"], "train.batch_size=0"),
    ("pretrain", ["--train.lr", "nan"], "train.lr=nan"),
    ("pretrain", ["--train.lr", "-1e-3"], "train.lr=-0.001"),
    ("pretrain", ["--collect.height", "4"], "collect.height=4: must be an int in [16, 512]"),
    ("pretrain", ["--collect.height", "16", "--collect.width", "64"], "collect.width=64"),
    ("pretrain", ["--model.extractor.D", "0"], "model.extractor.D=0"),
    ("pretrain", ["--model.extractor.bounds", "0,0,0,-1,1,1"], "model.extractor.bounds"),
    ("pretrain", ["--model.recon.d", "x"], "model.recon.d='x': must be an integer"),
    ("pretrain", ["--data.tasks", "close_jars"], "data.tasks"),
    ("pretrain", ["--train.nope", "1"], "train.nope"),
    ("pretrain", ["--data.heldout_episodes", "10"], "data.heldout_episodes=10: must be < collect.episodes=10"),
    ("pretrain", ["--method", "manigaussian", "--data.num_sup_views", "0"], "data.num_sup_views"),
    ("pretrain", ["--model.loss.background", "0,0,2"], "model.loss.background"),
    ("pretrain", ["--preset", "huge"], "invalid choice: 'huge'"),
    ("pretrain", ["--method", "nerf"], "invalid choice: 'nerf'"),
    ("policy", ["--task", "close_jars"], "task='close_jars': is not a task"),
    ("policy", ["--policy.lr", "inf"], "policy.lr=inf"),
    ("policy", ["--train.steps", "0"], "train.steps=0"),
    ("policy", ["--policy.D", "50"], "policy.D=50: must be divisible by patch=4"),
    ("policy", ["--policy.aug_max_yaw_deg", "400"], "policy.aug_max_yaw_deg=400.0: must be a number in [0, 180]"),
    ("policy", ["--policy.rot_res_deg", "7"], "policy.rot_res_deg=7"),
    ("policy", ["--eval.shifts", "huge"], "eval.shifts"),
    ("policy", ["--policy.distill", "two_step"], "policy.distill='two_step'"),
    ("policy", ["--teacher", "no/such/dir"], "teacher: no/such/dir: no such run directory"),
    ("policy", ["--teacher", POL], "is a policy run directory (config.json kind 'policy'), not a pretraining run"),
    ("policy", ["--teacher", PRE, "--policy.D", "16"], "policy.D=16: must equal the teacher's D=32"),
    ("collect", ["--task", "close_jar", "--batch-size", "0"], "--batch-size=0: must be an int >= 1"),
    ("collect", ["--task", "close_jar", "--height", "4"], "--height=4"),
    ("collect", ["--task", "nope"], "task='nope': is not a task"),
    ("evaluate", ["--checkpoint", PRE, "--task", "meat_on_grill"],
     "is a pretraining run directory (config.json kind 'pretrain'), not a policy run"),
    ("evaluate", ["--checkpoint", POL, "--task", "meat_on_grill", "--azimuth", "nan"], "--azimuth=nan"),
    ("evaluate", ["--agent", "oracle", "--task", "meat_on_grill", "--elevation", "80"], "--elevation=80.0"),
    ("evaluate", ["--agent", "oracle", "--task", "meat_on_grill", "--episodes", "0"], "--episodes=0"),
    ("evaluate", ["--agent", "oracle", "--task", "meat_on_grill", "--height", "8"], "--height=8"),
    ("evaluate", ["--task", "meat_on_grill"], "--checkpoint=None: is required for --agent policy"),
    ("evaluate", ["--agent", "oracle", "--task", "nope"], "task='nope'"),
    ("evaluate", ["--checkpoint", POL, "--task", "meat_on_grill", "--oracle-parts", "yaw"], "--oracle-parts='yaw'"),
    ("evaluate", ["--agent", "oracle", "--task", "meat_on_grill", "--oracle-parts", "rot"], "applies to --agent policy"),
    ("fit", ["--checkpoint", PRE], "is a pretraining run directory"),
    ("fit", ["--checkpoint", POL, "--steps", "7"], "--steps=[7]: must be saved steps"),
    ("table", ["--preset", "huge"], "--preset='huge'"),
    ("table", ["--methods", "nope"], "unknown method(s) ['nope']"),
    ("learning", ["--steps", "0"], "--steps=0"),
    ("expert_success", ["--episodes", "0"], "--episodes=0"),
    ("tolerance", ["--episodes", "0"], "--episodes=0: must be an int >= 1"),
    ("tolerance", ["--tasks", "turn_taps"], "--tasks='turn_taps': must be one of"),
    ("tolerance", ["--yaw-deg", "5,x"], "--yaw-deg='5,x': must be comma-separated numbers"),
    ("tolerance", ["--trans-cm", "-1"], "--trans-cm='-1': must be one or more non-negative numbers"),
    ("pictures", ["--size", "4"], "--size=4"),
    ("pictures", ["--tasks", "nope"], "task='nope'"),
]


@pytest.mark.parametrize("module,argv,names", CLI_CASES, ids=[f"{m}:{' '.join(a)[:40]}" for m, a, _ in CLI_CASES])
def test_cli_refuses_with_one_line_and_writes_nothing(module, argv, names, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    fixtures_before = sorted(os.walk(FIX))
    rc, err = _cli(module, argv, capsys)
    assert rc == 2, (rc, err)
    assert names in err, err
    if "invalid choice" not in names and "unknown method" not in names:  # ours, not argparse's usage + error
        assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert os.listdir(tmp_path) == []  # no workdir, data folder or output written
    assert sorted(os.walk(FIX)) == fixtures_before  # a directory given as input is left as it was


@pytest.mark.parametrize("module", ["pretrain", "policy"])
def test_show_config_lists_flags_that_round_trip(module, tmp_path, monkeypatch, capsys):
    """``--show-config`` prints every config field as a flag with its value (after the flags given) and does no work;
    feeding those lines back as flags gives the same run config."""
    monkeypatch.chdir(tmp_path)
    mod = importlib.import_module(f"experiments.{module}")
    assert mod.main(["--show-config", "--train.steps", "7"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "--train.steps 7" in out and "--preset tiny" in out and len(out) > 30
    assert os.listdir(tmp_path) == []
    flags = []
    for ln in out:
        k, _, v = ln.partition(" ")
        if k not in ("--preset", "--workdir", "--teacher", "--method") and v:  # the CLI's own flags, and empty ones
            flags.append(f"{k}={v}")
    _, run = mod.parse(["--train.steps", "7"])
    _, again = mod.parse(flags)
    from gem3d_jax import config as config_lib

    assert config_lib.diff(run, again, ignore=("workdir",)) == []


def test_debug_flag_and_environment_show_the_traceback(tmp_path, monkeypatch):
    from experiments import pretrain

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"train\.steps=0"):
        pretrain.main(["--train.steps", "0", "--debug"])
    monkeypatch.setenv("GEM3D_DEBUG", "1")
    with pytest.raises(ConfigError, match=r"train\.ckpt_every=0"):
        pretrain.main(["--train.ckpt_every", "0"])
    assert os.listdir(tmp_path) == []


def test_workdir_of_the_other_kind_is_refused_before_collecting(tmp_path, monkeypatch, capsys):
    """A policy run directory given as a pretraining --workdir: refused by its kind, nothing collected or written."""
    wd = tmp_path / "pol"
    shutil.copytree(POL, wd)
    before = sorted(os.walk(wd))
    monkeypatch.chdir(tmp_path)
    rc, err = _cli("pretrain", ["--workdir", str(wd), "--data.root", str(tmp_path / "data")], capsys)
    assert rc == 2 and "is a policy run directory, not a pretrain one" in err, err
    assert sorted(os.walk(wd)) == before and not (tmp_path / "data").exists()


# ------------------------------------------------------------------------------------------------ public API


def test_config_classes_refuse_values_outside_their_domains():
    from gem3d_jax.config import CollectConfig
    from gem3d_jax.policy.config import PolicyConfig, PolicyTrainConfig
    from gem3d_jax.pretrain.config import Extractor3DConfig, PretrainTrainConfig

    for build, field in ((lambda: PolicyConfig(lr=float("nan")), "PolicyConfig.lr=nan"),
                         (lambda: PretrainTrainConfig(lr=float("inf")), "PretrainTrainConfig.lr=inf"),
                         (lambda: PretrainTrainConfig(ckpt_every=0), "PretrainTrainConfig.ckpt_every=0"),
                         (lambda: PolicyTrainConfig(save_fractions=(0.0, 1.0)), "PolicyTrainConfig.save_fractions"),
                         (lambda: CollectConfig(batch_size=0), "CollectConfig.batch_size=0"),
                         (lambda: Extractor3DConfig(min_points=9, fps_sample_num=8), "Extractor3DConfig.min_points"),
                         (lambda: PolicyConfig(aug_yaw_step_deg=float("nan")), "PolicyConfig.aug_yaw_step_deg")):
        with pytest.raises(ConfigError, match=field.replace(".", r"\.").replace("(", r"\(")):
            build()


def test_config_json_of_a_run_directory_is_checked(tmp_path):
    from gem3d_jax import rundir
    from gem3d_jax.pretrain.train import restore_model

    with open(os.path.join(PRE, "config.json")) as f:
        d = json.load(f)
    d["train"]["steps"] = 0
    (tmp_path / "config.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match=r"config\.json: train\.steps=0: must be an int >= 1"):
        restore_model(str(tmp_path))
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(DataError, match=r"config\.json: cannot be read as JSON"):
        rundir.read_run(str(tmp_path))
    (tmp_path / "config.json").write_text(json.dumps({"steps": 3}))
    with pytest.raises(DataError, match=r"not a pretraining or policy run config .*\['steps'\]"):
        rundir.read_run(str(tmp_path))
    with pytest.raises(MissingDataError, match="no config.json"):
        rundir.read_run(str(tmp_path / ".."), "policy")


def test_old_directories_are_recognised_by_their_fields():
    from gem3d_jax import rundir

    for path, kind in ((PRE, "pretrain"), (POL, "policy")):
        d = rundir.read_config(path)
        assert "kind" not in d and rundir.run_kind(d) == kind  # written before config.json recorded its kind
        assert rundir.read_run(path).kind == kind


def test_training_without_its_episodes_writes_nothing(tmp_path):
    import dataclasses

    from experiments import configs
    from gem3d_jax.pretrain import train

    run = configs.pretrain_preset("tiny")
    run = dataclasses.replace(run, workdir=str(tmp_path / "w"), data=dataclasses.replace(run.data, root=str(tmp_path)))
    with pytest.raises(MissingDataError, match=r"no episodes of \['meat_off_grill'\] under .* \(data\.root\)"):
        train.train(run, progress=False)
    assert os.listdir(tmp_path) == []


def test_collect_refuses_bad_arguments_before_writing(tmp_path):
    from envs.collect import collect

    with pytest.raises(ConfigError, match=r"^batch_size=0: must be an int >= 1"):
        collect("close_jar", 2, str(tmp_path / "out"), batch_size=0)
    with pytest.raises(ConfigError, match=r"width=128: must be within a factor 2 of height=16"):
        collect("close_jar", 2, str(tmp_path / "out"), height=16, width=128)
    with pytest.raises(UnknownNameError, match="task='nope'"):
        collect("nope", 2, str(tmp_path / "out"))
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("kw,names", [
    (dict(num_episodes=0), "num_episodes=0"), (dict(height=4, width=4), "height=4"),
    (dict(shift="huge"), "shift='huge'"), (dict(shift=float("nan")), "shift=nan"),
    (dict(elevation_deg=80.0), "elevation_deg=80.0"), (dict(distance_m=-0.9), "distance_m=-0.9"),
    (dict(max_keyframes=0), "max_keyframes=0")])
def test_evaluation_refuses_bad_arguments_before_compiling(kw, names):
    from gem3d_jax.evaluation import run_episodes

    args = dict(dict(task="t", instruction_of=str, num_episodes=2), **kw)
    with pytest.raises(ConfigError, match=names.replace("(", r"\(")):
        run_episodes(None, None, **args)  # the env and agent are never touched


@pytest.fixture(scope="module")
def small_obs():
    import jax.numpy as jnp

    from envs import cameras
    from gem3d_jax.policy.config import PolicyConfig

    rig = cameras.front_rig(16, 16)
    obs = {"rgb": np.full((2, 16, 16, 3), 0.5, np.float32), "depth": np.ones((2, 16, 16), np.float32),
           "K": np.repeat(np.asarray(rig.K), 2, 0), "cam2world": np.repeat(np.asarray(rig.cam2world), 2, 0),
           "proprio": np.zeros((2, 4), np.float32), "lang_ids": np.zeros((2, 8), np.int32),
           "lang_mask": np.ones((2, 8), bool)}
    return obs, PolicyConfig(), jnp


def test_agent_observation_is_checked(small_obs):
    from gem3d_jax.policy.agent import check_obs

    obs, cfg, jnp = small_obs
    check_obs(obs, cfg)
    check_obs({k: jnp.asarray(v) for k, v in obs.items()}, cfg)
    for key, edit, names in (("rgb", lambda a: a.__setitem__((1, 3, 4, 0), np.nan), r"observation\['rgb'\].*frame 1"),
                             ("rgb", lambda a: a.__setitem__((0, 0, 0, 0), 255.0), r"\[0, 1\].*frame 0"),
                             ("depth", lambda a: a.__setitem__((1, 0, 0), -1.0), r"depth.*>= 0.*frame 1"),
                             ("cam2world", lambda a: a.__setitem__((1, 0, 0), 3.0), r"frame 1: bad camera"),
                             ("proprio", lambda a: a.__setitem__((0, 2), np.inf), r"proprio.*frame 0")):
        bad = {k: np.array(v) for k, v in obs.items()}
        edit(bad[key])
        with pytest.raises(InputError, match=names):
            check_obs(bad, cfg)
    with pytest.raises(InputError, match=r"missing \['depth'\]"):
        check_obs({k: v for k, v in obs.items() if k != "depth"}, cfg)
    with pytest.raises(InputError, match=r"observation\['proprio'\] must have shape"):
        check_obs({**obs, "proprio": obs["proprio"][:, :3]}, cfg)


@pytest.fixture(scope="module")
def tiny_extractor():
    from flax import nnx

    from gem3d_jax.pretrain.config import Encoder2DConfig, Extractor3DConfig
    from gem3d_jax.pretrain.extractor import Extractor3D

    cfg = Extractor3DConfig(D=4, fps_sample_num=8, min_points=1, unet_channels=(2,), feat_dim=2,
                            encoder2d=Encoder2DConfig(out_dim=2, cnn_width=2))
    return nnx.jit(lambda: Extractor3D(cfg, rngs=nnx.Rngs(0)))()  # one compiled init, not op by op


def _frames(b=2, h=4):
    rgb = np.full((b, h, h, 3), 0.5, np.float32)
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (b, h, h, 3)).astype(np.float32)
    return rgb, pts, np.ones((b, h, h), bool)


def test_pretraining_forward_refuses_a_nan_pixel(tiny_extractor):
    """One NaN pixel used to make every output NaN silently; now the concrete call names the frame and pixel."""
    rgb, pts, valid = _frames()
    rgb[1, 2, 3, 0] = np.nan
    with pytest.raises(InputError, match=r"rgb holds 1 NaN / Inf value\(s\); the first at frame 1 \(index \[1, 2, 3, 0"):
        tiny_extractor(rgb, pts, valid)
    rgb, pts, valid = _frames()
    pts[0, 1, 1] = np.inf
    with pytest.raises(InputError, match=r"points .* frame 0"):
        tiny_extractor(rgb, pts, valid)


def test_pretraining_forward_inside_jit_flags_bad_frames(tiny_extractor):
    """Traced values cannot be checked on the host: the forward returns aux['bad_input'] per frame instead."""
    from flax import nnx

    rgb, pts, valid = _frames()
    rgb[1, 0, 0, 2] = np.nan
    pts[0, 1, 1], valid[0, 1, 1] = np.inf, False  # a non-finite point where there is no depth hit: masked, fine
    F, flag = nnx.jit(lambda m, r, p, v: (lambda o: (o[0], o[1]["bad_input"]))(m(r, p, v)))(tiny_extractor, rgb, pts,
                                                                                               valid)
    assert np.asarray(flag).tolist() == [False, True] and np.isfinite(np.asarray(F)[0]).all()


def test_ray_caster_names_the_bad_geom_and_camera():
    import mujoco

    from envs import cameras
    from envs.render import RayCaster

    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="box" size="0.1 0.1 0.1"/>'
                                       '<geom type="sphere" size="0.05" pos="0 0 0.2"/></worldbody></mujoco>')
    rc = RayCaster(m)
    rig = cameras.front_rig(16, 16)
    pos, mat = np.zeros((2, 3)), np.tile(np.eye(3).reshape(1, 9), (2, 1))
    pos[1, 2] = np.nan
    with pytest.raises(InputError, match="geom_xpos of geom 1"):
        rc.check_inputs(pos, mat, rig, 16, 16)
    bad = cameras.Rig(K=rig.K, cam2world=rig.cam2world.at[0, 0, 0].set(2.0))
    with pytest.raises(InputError, match="camera 0: cam2world rotation is not orthonormal"):
        rc.check_inputs(np.zeros((2, 3)), mat, bad, 16, 16)
    with pytest.raises(InputError, match="height must be a positive integer"):
        rc.check_inputs(np.zeros((2, 3)), mat, rig, 0, 16)


def test_error_types_are_the_expected_builtins():
    """Callers that catch ValueError / KeyError / FileNotFoundError / FloatingPointError keep working."""
    from gem3d_jax.checkpoint import CheckpointError, ConfigMismatchError
    from gem3d_jax.train_utils import NonFiniteLossError

    assert issubclass(ConfigError, ValueError) and issubclass(UnknownNameError, KeyError)
    assert issubclass(MissingDataError, FileNotFoundError) and issubclass(InputError, ValueError)
    assert issubclass(NonFiniteLossError, FloatingPointError)
    for t in (ConfigError, InputError, DataError, CheckpointError, ConfigMismatchError, NonFiniteLossError):
        assert issubclass(t, Gem3dError)
    assert str(UnknownNameError("task", "x", "is not a task")) == "task='x': is not a task"  # no KeyError quotes
