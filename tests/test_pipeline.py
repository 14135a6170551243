"""End to end on the tiny preset: collection -> pretraining -> policy -> closed-loop evaluation.

The session fixture ``tiny`` (conftest.py) runs the real CLIs once; these tests check what they produced."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from envs import episodes, tasks
from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax.train_utils import read_metrics

from conftest import POLICY_DATA_ARGS, POLICY_EVAL_ARGS, POLICY_TASK, PRETRAIN_TASK


def test_collection_wrote_valid_episodes(tiny):
    for task, root, rig in ((PRETRAIN_TASK, tiny["pretrain_data"], "surround8"), (POLICY_TASK, tiny["policy_data"], "front")):
        files = episodes.list_episodes(root, task)
        assert files, f"no episodes under {root}/{task}"
        ep = episodes.read(files[0])
        V = 9 if rig == "surround8" else 1
        assert ep["rgb"].shape[1] == V and ep["rgb"].dtype == np.uint8
        assert ep["depth"].shape == ep["rgb"].shape[:-1]
        assert str(ep["rig"]) == rig
        assert set(ep.keyframes.tolist()) <= set(ep.image_frames.tolist())
        assert ep.image_frames[0] == 0 and np.all(np.diff(ep.image_frames) > 0)
        assert bool(ep["success"])
        assert int(ep["expert_version"]) == tasks.task_class(task).expert_version
        # every 10th frame has images (demo augmentation starts)
        assert set(range(0, ep.num_frames, episodes.IMAGE_EVERY)) <= set(ep.image_frames.tolist())


def test_pretraining_learns_and_depends_on_input(tiny):
    rows = read_metrics(os.path.join(tiny["teacher"], "metrics.jsonl"))
    rec = np.array([r["rec"] for r in rows])
    first, last = rec[:2].mean(), rec[-3:].mean()
    assert last <= 0.7 * first, f"Chamfer {first:.4f} -> {last:.4f}: lost less than 30%"
    ev = json.load(open(os.path.join(tiny["teacher"], "eval.json")))
    assert ev["input_dependence_pairs"] > 0.5, ev
    assert ev["chamfer_full"] < ev["chamfer_mean_cloud"], ev
    assert np.isfinite(ev["psnr"]) and ev["novel_views"] == 18
    assert os.path.exists(os.path.join(tiny["teacher"], "novel_views.png"))


def test_pretraining_checkpoint_and_config(tiny):
    with ckpt_lib.Checkpointer(tiny["teacher"]) as ck:
        assert ck.all_steps(), "no orbax checkpoint"
    cfg = ckpt_lib.read_config_dict(tiny["teacher"])
    assert cfg["preset"] == "tiny" and cfg["model"]["extractor"]["D"] == 32
    size = os.path.getsize(os.path.join(tiny["teacher"], "export", "params.npz"))
    assert size < 16 * 2**20


@pytest.fixture(scope="module")
def fit(tiny):
    from gem3d_jax.policy.agent import Agent
    from gem3d_jax.policy.fit import keyframe_fit

    return keyframe_fit(Agent.load(tiny["policy"]), per_transition=True)


def test_training_fit_reports_fractions(fit):
    """The fit report (experiments/fit.py, gem3d_jax/policy/fit.py) covers every training keyframe, gives fractions,
    and 'both' never exceeds either part."""
    r = fit
    assert r["n"] > 20, r
    for k in ("trans", "rot", "both", "grip", "prior_rot"):
        assert 0.0 <= r[k] <= 1.0, (k, r)
    assert r["both"] <= min(r["trans"], r["rot"]) + 1e-9, r
    # the meat's yaw changes per episode and the rotation labels follow it: the prior is well below 1
    assert r["prior_rot"] < 0.5, r


def test_per_keyframe_table_splits_the_demonstrations_chain(fit):
    """``experiments.fit --per-keyframe``: one row per keyframe k; every demonstration's chain starts at k = 0; the
    rows count the chain transitions once each; a fit on all three rotation axes never exceeds one axis's, and the
    rows' gripper fractions, weighted by their counts, give the chain's."""
    from experiments.fit import per_keyframe_table

    rows = fit["rows"]
    assert len(rows) == fit["n"] and all(len(r["rot_err_axes"]) == 3 for r in rows)
    assert all(r["rot_err"] == max(r["rot_err_axes"]) for r in rows)
    body = [[c.strip() for c in ln.split("|")[1:-1]] for ln in per_keyframe_table(rows)[2:]]
    ks, ns = [int(c[0]) for c in body], [int(c[1]) for c in body]
    episodes = {(r["task"], r["episode"]) for r in rows}
    assert ks == list(range(len(ks))) and len(ks) >= 4 and ns[0] == len(episodes)
    assert sum(ns) == fit["n_chain"] == sum(r["chain"] for r in rows)
    pct = lambda c: float(c.rstrip("%"))  # noqa: E731
    for c in body:
        assert pct(c[6]) <= min(pct(x) for x in c[3:6]) + 0.5, c
    chain = [r for r in rows if r["chain"]]
    grip = sum(pct(c[7]) * n for c, n in zip(body, ns)) / sum(ns)
    assert abs(grip - 100 * sum(r["grip_ok"] for r in chain) / len(chain)) < 0.6  # rows rounded to 1%


def test_policy_learned_beyond_its_label_prior(fit):
    """The heads read the scene, not only the label frequencies (the rotation prior is ~25-34%; with the options of
    2026-12-17 CI's 300 steps gave translation 41%, rotation 64%, gripper 80%)."""
    r = fit
    assert r["rot"] >= r["prior_rot"] + 0.3, r
    assert r["grip"] >= 0.8 and r["trans"] >= 0.6, r


def test_policy_learned_its_training_keyframes(fit):
    """The learning-speed criterion (results/policy_learning.md, "Adopted in the tiny preset"), strict: after the tiny
    preset's 600 steps (batch 2) the translation argmax is within 1 voxel and every rotation bin within +-1 on
    >= 70% of the 73 training keyframes; seeds 0-2 give >= 80% on this task on 2-core CPUs (the margin is for
    another platform's float rounding)."""
    r = fit
    assert r["both"] >= 0.7, f"only {r['both']:.2f} of {r['n']} training keyframes within 1 voxel / 1 bin: {r}"


def test_policy_reproduces_its_demonstrations_in_closed_loop(tiny):
    """The tiny policy, run in closed loop by the CLI from its 6 demonstrations' initial layouts (the fixture's
    ``POLICY_EVAL_ARGS``: env seed = the collection's, episodes 0-5), succeeds on at least half of them: 6 of 6 on
    seeds 0-2 (2026-12-24); the tiny preset before the learning study's options succeeded on none."""
    ev = json.load(open(os.path.join(tiny["policy"], "eval.json")))
    assert len(ev) == 1 and ev[0]["seed"] == 0 and ev[0]["episodes"] == 6, ev
    assert sum(ev[0]["successes"]) >= 3, ev


def test_policy_run_files_and_eval(tiny):
    d = tiny["policy"]
    for f in ("config.json", "tokenizer.json", "teacher.json", "metrics.jsonl", "eval.json"):
        assert os.path.exists(os.path.join(d, f)), f
    with ckpt_lib.Checkpointer(d) as ck:
        steps = ck.all_steps()
    T = ckpt_lib.read_config_dict(d)["train"]["steps"]
    assert steps == sorted({int(round(0.8 * T)), T}), steps  # the paper's 80% and final checkpoints
    ev = json.load(open(os.path.join(d, "eval.json")))
    assert len(ev) == 1 and ev[0]["task"] == POLICY_TASK and ev[0]["shift"] == "none", ev
    assert ev[0]["success"] == pytest.approx(np.mean(ev[0]["successes"]))
    assert ev[0]["ci_low"] <= ev[0]["success"] <= ev[0]["ci_high"]


def test_teacher_mismatch_is_refused(tiny, tmp_path):
    """A teacher with another D is refused when it loads, naming both values."""
    import dataclasses

    from experiments import configs
    from gem3d_jax.policy import train as ptrain

    run = configs.policy_preset("tiny")
    bad = run.policy.replace(D=16, patch=4)
    with pytest.raises(ValueError, match="teacher D=32 differs from the policy's D=16"):
        ptrain.load_teacher(tiny["teacher"], bad)


def test_config_mismatch_is_refused(tiny, tmp_path):
    import dataclasses

    from experiments import configs
    from gem3d_jax.pretrain import train as ptrain

    run = configs.pretrain_preset("tiny")
    run = dataclasses.replace(run, workdir=tiny["teacher"], train=dataclasses.replace(run.train, lr=3e-4))
    with pytest.raises(ckpt_lib.ConfigMismatchError, match=r"train\.lr: 0\.001 != 0\.0003"):
        ptrain.train(run, progress=False)


def test_policy_cli_rerun_passes_the_workdir_check(tiny):
    """The policy CLI run again with the same arguments is the same run (its derived fields, the tokenizer's
    vocab_size and the teacher, are compared as training writes them), so a finished run reruns and a killed one
    resumes; a changed setting is still refused, by name."""
    from experiments import policy, prepare

    argv = ["--task", POLICY_TASK, "--workdir", tiny["policy"], "--teacher", tiny["teacher"],
            "--data.root", tiny["policy_data"], *POLICY_DATA_ARGS, *POLICY_EVAL_ARGS]
    _, run = policy.parse(argv)
    prepare.check_workdir(prepare._resolved(run))
    _, changed = policy.parse(argv + ["--policy.lr", "0.5"])
    with pytest.raises(ckpt_lib.ConfigMismatchError, match=r"policy\.lr"):
        prepare.check_workdir(prepare._resolved(changed))


def test_policy_cli_tiny_note_names_presets_that_act():
    """After a tiny run the policy CLI says that tiny does not act and names the presets that do: they exist, and
    they are the ones with the local translation head and augmentation."""
    from experiments import configs, policy

    for name in ("tiny20", "small"):
        assert f"--preset {name}" in policy.TINY_NOTE and name in configs.PRESETS
        pol = configs.policy_preset(name).policy
        assert not pol.trans_tokens and pol.augment
    assert configs.policy_preset("tiny").policy.trans_tokens


def test_fit_cli_names_bad_steps(tiny, tmp_path, capsys):
    from experiments import fit as fit_cli

    assert fit_cli.main(["--checkpoint", tiny["policy"], "--steps", "7"]) == 2
    assert re.search(r"--steps=\[7\]: must be saved steps: .* has checkpoints at \[480, 600\]", capsys.readouterr().err)
    assert fit_cli.main(["--checkpoint", str(tmp_path)]) == 2
    assert "not a run directory (no config.json)" in capsys.readouterr().err
