"""Exact resume of the one training loop (gem3d_jax/trainer.py) on a toy train step (one compile, a few ms a step):
metrics.jsonl after kills equals the uninterrupted run's (steps and losses), a truncated newest checkpoint is skipped
with a warning naming it, and a finished run reruns without pretending to train (docs/CONTRACTS.md §8)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
T = 23  # steps of the toy run
SAVES = (5, 10, 15, 20)

# The toy run, importable by the test and runnable as a script (the kill -9 test): SGD on a quadratic whose target is
# drawn from (seed, step), so every step's loss depends on the whole history of the parameters.
TOY = '''
import sys, time
import jax, jax.numpy as jnp
from gem3d_jax import parallel, trainer

MESH = parallel.make_mesh(1)


@jax.jit
def step_fn(state, batch, key):
    g = state.params["w"] - batch["x"].mean(0)
    loss = jnp.sum(g ** 2)
    return state.replace(step=state.step + 1, params={"w": state.params["w"] - 0.2 * g}), {"loss": loss}


def batch_for(step, delay=0.0):
    time.sleep(delay)
    x = jax.random.normal(jax.random.fold_in(jax.random.key(0), step), (2, 3))
    return parallel.put_batch({"x": x}, MESH), step


def run(workdir, total, saves, stop_after=None, delay=0.0, log_every=1):
    state = trainer.TrainState(step=jnp.int32(0), params={"w": jnp.zeros(3)}, rest={}, opt_state={})
    out = trainer.run(workdir=workdir, state=state, mesh=MESH, total_steps=total, step_for=lambda s: step_fn,
                      batch_for=lambda s: batch_for(s, delay), key=jax.random.key(0), save_steps=saves,
                      log_every=log_every, progress=False, stop_after=stop_after)
    out.pop("state")
    return out


if __name__ == "__main__":
    run(sys.argv[1], int(sys.argv[2]), [int(s) for s in sys.argv[3].split(",")], delay=float(sys.argv[4]))
'''


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    d = tmp_path_factory.mktemp("toy_module")
    (d / "toy_run.py").write_text(TOY)
    sys.path.insert(0, str(d))
    try:
        import toy_run
    finally:
        sys.path.remove(str(d))
    return toy_run, d / "toy_run.py"


def _lines(workdir) -> list[tuple[int, float]]:
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [(r["step"], r["loss"]) for r in map(json.loads, f)]


@pytest.fixture(scope="module")
def reference(toy, tmp_path_factory):
    run, _ = toy
    d = str(tmp_path_factory.mktemp("uninterrupted"))
    out = run.run(d, T, SAVES)
    assert out["steps"] == T and out["resumed_from"] is None
    lines = _lines(d)
    assert [s for s, _ in lines] == list(range(T))
    return lines


def test_two_random_interruptions_leave_the_uninterrupted_metrics(toy, reference, tmp_path):
    run, _ = toy
    rng = np.random.default_rng(14)
    a = int(rng.integers(1, 12))
    b = int(rng.integers(1, 9))
    run.run(str(tmp_path), T, SAVES, stop_after=a)  # killed after step a - 1: lines up to a - 1, checkpoint <= a
    s1 = run.run(str(tmp_path), T, SAVES, stop_after=b)  # resumed from the last checkpoint, killed again
    assert s1["resumed_from"] == max([s for s in SAVES if s <= a] or [0]) or s1["resumed_from"] is None
    s2 = run.run(str(tmp_path), T, SAVES)
    assert s2["steps"] == T
    assert _lines(str(tmp_path)) == reference  # no duplicated, missing or changed line


def test_kill_9_mid_run_then_resume_is_exact(toy, reference, tmp_path):
    """A real ``kill -9`` at a random step (between the first and the third checkpoint) of a subprocess."""
    run, script = toy
    kill_at = int(np.random.default_rng(9).integers(7, 15))
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    p = subprocess.Popen([sys.executable, str(script), str(tmp_path), str(T), ",".join(map(str, SAVES)), "0.05"],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    metrics = tmp_path / "metrics.jsonl"
    t0 = time.time()
    try:
        while time.time() - t0 < 120:
            if metrics.exists() and len(metrics.read_text().splitlines()) >= kill_at:
                break
            if p.poll() is not None:
                pytest.fail(f"the toy run ended before the kill: {p.stderr.read().decode()[-2000:]}")
            time.sleep(0.01)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert 0 < len(_lines(str(tmp_path))) < T
    out = run.run(str(tmp_path), T, SAVES)
    assert out["resumed_from"] in SAVES and out["steps"] == T
    assert _lines(str(tmp_path)) == reference


def test_truncated_newest_checkpoint_falls_back_with_a_warning(toy, reference, tmp_path):
    run, _ = toy
    run.run(str(tmp_path), T, SAVES, stop_after=17)  # checkpoints 5, 10, 15
    for f in (tmp_path / "ckpt" / "15").rglob("*"):
        if f.is_file():
            f.write_bytes(b"")  # every file of the newest checkpoint truncated to nothing
    with pytest.warns(RuntimeWarning, match=r"checkpoint step 15 of .* does not restore.*resuming from step 10"):
        out = run.run(str(tmp_path), T, SAVES)
    assert out["resumed_from"] == 10 and out["steps"] == T
    assert _lines(str(tmp_path)) == reference
    assert [p.name.split("_")[0] for p in (tmp_path / "ckpt_unreadable").iterdir()] == ["15"]  # set aside, not lost


def test_no_checkpoint_restores_names_them_and_moves_nothing(toy, tmp_path):
    from gem3d_jax.checkpoint import CheckpointError
    from gem3d_jax.errors import DataError

    run, _ = toy
    run.run(str(tmp_path), 12, (5, 10), stop_after=11)
    for f in (tmp_path / "ckpt").rglob("*"):
        if f.is_file():
            f.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"no checkpoint of .* restores \(steps \[5, 10\]\)") as e:
        run.run(str(tmp_path), 12, (5, 10))
    assert isinstance(e.value, DataError)
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["10", "5"]
    assert not (tmp_path / "ckpt_unreadable").exists()


def test_finished_run_reruns_without_training(toy, reference, tmp_path):
    run, _ = toy
    run.run(str(tmp_path), T, SAVES)
    out = run.run(str(tmp_path), T, SAVES)
    assert out["already_finished"] and out["done"] == 0 and out["first"] is None and out["last"] is None
    assert _lines(str(tmp_path)) == reference  # the log is left as it was


@pytest.mark.parametrize("cli", ["pretrain", "policy"])
def test_finished_run_cli_says_already_trained(cli, tmp_path, monkeypatch, capsys):
    """The CLIs print 'already trained (N steps)' for a finished run, not 'trained ... nan -> nan'."""
    import importlib

    from experiments import prepare

    mod = importlib.import_module(f"experiments.{cli}")
    lib = importlib.import_module(f"gem3d_jax.{cli}.train")
    summary = dict(first=None, last=None, steps=100, done=0, wall_s=0.0, resumed_from=100, already_finished=True,
                   transitions=7)
    monkeypatch.setattr(lib, "train", lambda run, **k: summary)
    monkeypatch.setattr(prepare, "pretrain_data" if cli == "pretrain" else "policy_run",
                        lambda run, *a, **k: None if cli == "pretrain" else run)
    assert mod.main(["--workdir", str(tmp_path / "w"), "--no-eval"]) == 0
    out = capsys.readouterr().out
    assert "already trained (100 steps)" in out and "nan" not in out


def test_compile_ahead_compiles_the_next_phase_in_the_background(toy):
    """Pretraining's two phases (gem3d_jax.pretrain.train.compile_ahead): the first phase's first call starts
    compiling the second phase's step for the same shapes in a background thread, once; the compiled program gives
    what the plain jitted step gives."""
    from concurrent.futures import Future, ThreadPoolExecutor

    import jax
    import jax.numpy as jnp

    from gem3d_jax import trainer
    from gem3d_jax.pretrain.train import compile_ahead

    run, _ = toy

    @jax.jit
    def half(state, batch, key):  # the "second phase": half the step size
        g = state.params["w"] - batch["x"].mean(0)
        return state.replace(step=state.step + 1, params={"w": state.params["w"] - 0.1 * g}), {"loss": jnp.sum(g ** 2)}

    out: dict = {}
    with ThreadPoolExecutor(1) as pool:
        first = compile_ahead(run.step_fn, half, pool, out)
        state = trainer.TrainState(step=jnp.int32(0), params={"w": jnp.zeros(3)}, rest={}, opt_state={})
        batch, _ = run.batch_for(0)
        key = jax.random.key(0)
        s1, m1 = first(state, batch, key)
        ref1, _ = run.step_fn(state, batch, key)
        np.testing.assert_array_equal(s1.params["w"], ref1.params["w"])
        started = out["later"]
        assert isinstance(started, Future)
        first(s1, batch, key)
        assert out["later"] is started  # one background compile, not one per call
        compiled = started.result(timeout=120)
    assert isinstance(compiled, jax.stages.Compiled)
    s2, m2 = compiled(s1, batch, key)
    r2, n2 = half(s1, batch, key)
    np.testing.assert_array_equal(s2.params["w"], r2.params["w"])
    assert float(m2["loss"]) == float(n2["loss"]) and int(s2.step) == 2


def test_orbax_save_wait_notice_is_dropped_and_other_absl_warnings_kept(tmp_path):
    """The trainers' synchronous saves make orbax log "Waiting for previous save to complete" as an absl warning;
    a Checkpointer drops that one message (it means nothing to a user) and keeps every other."""
    import io
    import logging

    from gem3d_jax import checkpoint as ckpt_lib

    ckpt_lib.Checkpointer(str(tmp_path))
    absl_logger = logging.getLogger("absl")
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    absl_logger.addHandler(handler)
    try:
        absl_logger.warning("Waiting for previous save to complete took 1.7 seconds. If this number is high, ...")
        absl_logger.warning("a real problem")
    finally:
        absl_logger.removeHandler(handler)
    assert buf.getvalue() == "a real problem\n"
