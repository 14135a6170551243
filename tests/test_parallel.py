"""Data parallelism (gem3d_jax.parallel) on CPU with 2 forced host devices.

The multi-device work runs in subprocesses (``tests/_parallel_cases.py``), because the host device count must be set
before jax is imported and this pytest process has already imported it with one device. Two 2-device processes run
at once (pretraining; policy + envs + renderer), then a 1-device process restores the 2-device checkpoint. Each
writes its numbers to JSON; the assertions are here.

Checked: the same losses within 1e-5 for 3 steps on 1 and 2 devices (GEM3D pretraining step, rendering off, and the
policy step), each device holding half the batch rows, the 2-device programs all-reducing (and never all-gathering),
the state replicated, a checkpoint saved from 2 devices restoring on 1 (and training on from it with the same loss),
env scenes split over the devices with no collective, and the per-device renderer matching the vmapped one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from gem3d_jax import parallel

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SCRIPT = os.path.join(HERE, "_parallel_cases.py")
TOL = 1e-5  # the bound on the loss difference between 1 and N devices
TIMEOUT_S = 900


def _launch(case: str, out: str, devices: int) -> subprocess.Popen:
    env = dict(os.environ)
    # XLA_FLAGS pass through (conftest's fast compile level); the script replaces only the device count
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    log = open(os.path.join(out, f"{case}.log"), "w")
    return subprocess.Popen([sys.executable, SCRIPT, case, out, "--devices", str(devices)], cwd=ROOT, env=env,
                            stdout=log, stderr=subprocess.STDOUT)


def _wait(case: str, proc: subprocess.Popen, out: str) -> dict:
    try:
        rc = proc.wait(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = "timeout"
    path = os.path.join(out, f"{case}.json")
    if rc != 0 or not os.path.exists(path):
        with open(os.path.join(out, f"{case}.log")) as f:
            tail = f.read()[-4000:]
        pytest.fail(f"tests/_parallel_cases.py {case} failed (exit {rc}):\n{tail}")
    with open(path) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict:
    out = str(tmp_path_factory.mktemp("parallel"))
    procs = {case: _launch(case, out, 2) for case in ("pretrain", "policy_env")}  # concurrently: 2 cores
    res = {case: _wait(case, p, out) for case, p in procs.items()}
    res["restore"] = _wait("restore", _launch("restore", out, 1), out)
    return res


HALF = {"cpu:0": 1, "cpu:1": 1}


# ------------------------------------------------------------------------------------------------- pretraining


def test_pretrain_step_same_losses_on_1_and_2_devices(results):
    r = results["pretrain"]
    assert r["devices"] == 2
    l1, l2 = r["losses"]["1"], r["losses"]["2"]
    assert len(l1) == len(l2) == 3 and all(np.isfinite(l1))
    assert l1[2] < l1[0]  # it trains
    assert r["max_loss_diff"] <= TOL, (l1, l2)
    assert r["max_metric_diff"] <= TOL  # rec, cd_i, grad/update/param norms


def test_pretrain_batch_split_state_replicated_and_all_reduce(results):
    r = results["pretrain"]
    for name, rows in r["rows_2"].items():
        assert rows == HALF, name  # each device holds half the rows of every batch array
    for name, rows in r["rows_1"].items():
        assert rows == {"cpu:0": 2}, name
    assert r["state_replicated_2"]
    assert r["collectives_2"]["all-reduce"] >= 1  # the gradient (and metric) sums over devices
    assert r["collectives_2"]["all-gather"] == 0  # nothing is gathered: pure data parallelism
    assert sum(r["collectives_1"].values()) == 0


def test_checkpoint_from_2_devices_restores_on_1(results):
    r = results["pretrain"]
    assert r["restore_1_step"] == 3 and r["restore_1_max_diff"] == 0.0
    assert r["restore_1_devices"] == ["cpu:0"]
    # training on from the restored state on 1 device gives the 2-device run's next loss
    assert abs(r["step4_loss_1_after_restore"] - r["step4_loss_2"]) <= TOL
    # and in a process that only has one device
    q = results["restore"]
    assert q["devices"] == 1 and q["steps_on_disk"] == [3] and q["step"] == 3
    assert q["num_leaves"][0] == q["num_leaves"][1] > 10
    assert q["max_diff"] == 0.0 and q["restored_devices"] == ["cpu:0"]


# ------------------------------------------------------------------------------------------------- policy


def test_policy_step_same_losses_on_1_and_2_devices(results):
    r = results["policy_env"]
    l1, l2 = r["policy_losses"]["1"], r["policy_losses"]["2"]
    assert len(l1) == len(l2) == 3 and all(np.isfinite(l1))
    assert r["policy_max_loss_diff"] <= TOL, (l1, l2)
    for name, rows in r["policy_rows_2"].items():
        assert rows == HALF, name
    assert r["policy_state_replicated_2"]
    assert r["policy_collectives_2"]["all-reduce"] >= 1 and r["policy_collectives_2"]["all-gather"] == 0
    assert sum(r["policy_collectives_1"].values()) == 0


# ------------------------------------------------------------------------------------------------- envs, render


def test_env_scene_axis_sharded(results):
    r = results["policy_env"]
    assert r["env_reset_max_diff"] == 0.0 and r["env_success_equal"]
    assert r["env_rows"]["qpos"] == {"cpu:0": 2, "cpu:1": 2} == r["env_rows"]["key"]
    assert r["env_success_rows"] == {"cpu:0": 2, "cpu:1": 2}
    assert sum(r["env_reset_collectives"].values()) == 0  # each device resets its own scenes
    # envs.rollout's shared compiled functions follow the placement of their inputs
    # (the 1- and 2-device programs are compiled separately: at the suite's fast XLA level, which the subprocess
    # inherits, their float rounding may differ by an ulp; at XLA's default level they agreed exactly)
    assert r["env_compiled_rows"] == {"cpu:0": 2, "cpu:1": 2} and r["env_compiled_max_diff"] <= TOL
    assert r["env_padded"] == [3, 4, 3] and r["env_padded_max_diff"] <= TOL
    errs = r["indivisible_errors"]  # 3 scenes on 2 devices: a ValueError naming the leaf and the counts
    assert "['x'] has 3 rows, not divisible by 2 devices" in errs["put_batch"]
    assert "(3,)" in errs["scene_parallel"] and "2 devices" in errs["scene_parallel"]
    # a vmapped while_loop all-reduces its "any scene left" test under plain GSPMD; scene_parallel does not
    assert r["while_plain_collectives"]["all-reduce"] >= 1
    assert sum(r["while_scene_parallel_collectives"].values()) == 0
    assert r["while_values"] == [1.0, 1.5, 2.25, 3.375]


def test_sharded_render_matches_plain_render(results):
    r = results["policy_env"]
    lp, ls = r["render_loss"]
    assert abs(lp - ls) <= 1e-6 * max(1.0, abs(lp))
    assert r["render_grad_scale"] > 1e-4  # the gradients are not trivially zero
    assert r["render_grad_max_diff"] <= 1e-6 * r["render_grad_scale"] + 1e-9
    assert r["render_rows"] == HALF and r["render_overflow_rows"] == HALF
    assert r["render_output_type"] == "SplatOutput"
    # each device renders only its scenes; the plain batched renderer under GSPMD gathers across devices instead
    assert r["render_collectives"]["all-gather"] == 0 and r["render_collectives"]["collective-permute"] == 0
    assert r["render_collectives_plain"]["all-gather"] + r["render_collectives_plain"]["collective-permute"] >= 1


# ------------------------------------------------------------------------------------------------- in process


def test_helpers_validate_and_pad():
    n = jax.device_count()
    with pytest.raises(ValueError, match="device"):
        parallel.make_mesh(n + 1)
    mesh = parallel.make_mesh(1)
    assert parallel.global_batch_size(1, mesh) == 1 and parallel.global_batch_size(3, mesh) == 3
    with pytest.raises(ValueError, match="per-device batch"):
        parallel.global_batch_size(0, mesh)
    with pytest.raises(ValueError, match=r"\['step'\].*scalar"):
        parallel.put_batch({"x": np.zeros((2, 3)), "step": np.int32(1)}, mesh)
    tree = {"a": np.arange(5), "b": np.arange(10).reshape(5, 2)}
    padded, b = parallel.pad_scenes(tree, 4)
    assert b == 5 and padded["a"].tolist() == [0, 1, 2, 3, 4, 4, 4, 4] and padded["b"].shape == (8, 2)
    assert parallel.unpad_scenes(padded, b)["b"].tolist() == tree["b"].tolist()
    assert parallel.pad_scenes(tree, 5)[0] is tree
    with pytest.raises(ValueError, match="in_axes"):
        parallel.scene_parallel(lambda x: x, mesh, in_axes=(1,))
    with pytest.raises(ValueError, match="batch_argnums"):
        parallel.shard_step(lambda s, b, k: (s, b), mesh, batch_argnums=(3,))
    text = "%x = f32[4] all-reduce(f32[4] %a), to_apply=%add\n%y = f32[8] all-gather(f32[4] %x)"
    assert parallel.collectives(text)["all-reduce"] == 1 and parallel.collectives(text)["all-gather"] == 1
    assert "global batch 2 = 2 x 1" in parallel.describe(mesh, 2)
