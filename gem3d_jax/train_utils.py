"""Shared training-loop utilities: metrics JSONL, the NaN guard, device meshes and batch sharding.

Train steps are plain ``jax.jit`` functions whose batch axis is sharded over a 1-D ``('data',)`` mesh with
``NamedSharding`` (parameters and optimizer state replicated); the same code runs on 1..N devices. No pmap.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from gem3d_jax.errors import ConfigError, NonFiniteLossError  # noqa: F401  (defined with the other error types)


def check_finite(metrics: dict, step: int, scenes: Sequence[Any], last_checkpoint: int | None, workdir: str) -> None:
    bad = {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0 and not math.isfinite(float(v))}
    if bad:
        ck = f"step {last_checkpoint} in {workdir}/ckpt" if last_checkpoint is not None else "none saved yet"
        raise NonFiniteLossError(
            f"non-finite loss at step {step} ({bad}) on scene(s) {list(scenes)}; last good checkpoint: {ck}"
        )


class MetricsLog:
    """Append-only JSONL of per-step metrics; on resume from checkpoint N, the lines of steps >= N are dropped."""

    def __init__(self, path: str, resume_step: int | None = None):
        self.path = path
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        if resume_step is not None and os.path.exists(path):
            keep = []
            with open(path) as f:
                for line in f:
                    try:
                        # checkpoint N is the state after steps 0..N-1: the resumed run logs step N onwards
                        if json.loads(line).get("step", -1) < resume_step:
                            keep.append(line)
                    except json.JSONDecodeError:
                        break  # a torn last line from an interrupted run
            with open(path, "w") as f:
                f.writelines(keep)
        elif resume_step is None and os.path.exists(path):
            os.remove(path)
        self._f = open(path, "a")

    def write(self, step: int, metrics: dict, **extra) -> None:
        row = {"step": int(step), "time": time.time(), **extra}
        for k, v in metrics.items():
            a = np.asarray(v)
            row[k] = float(a) if a.ndim == 0 else a.tolist()
        self._f.write(json.dumps(row) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_metrics(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


# ------------------------------------------------------------------------------------------- devices


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D ('data',) mesh over the first ``num_devices`` devices (default: all visible)."""
    devs = jax.devices()
    n = len(devs) if num_devices in (None, 0, -1) else int(num_devices)
    if n < 1 or n > len(devs):
        raise ConfigError("train.devices", num_devices, f"must be 0 (all) or 1 to {len(devs)}: {len(devs)} device(s) "
                                                        f"visible ({[str(d) for d in devs]})")
    return Mesh(np.asarray(devs[:n]), ("data",))


def data_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


# XLA:CPU spends most of a small train step's compile time in LLVM's optimisation passes; at level 0 (and without
# the fusion emitters) our tiny steps compile ~5x faster for a small run-time cost (measured, README "Benchmarks").
CPU_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}


def build_module(ctor: Callable[[], Any]) -> Any:
    """``ctor()`` (an ``nnx.Module``), its initialisers run as one compiled program.

    Eager construction runs (and on a cold cache compiles) one small program per parameter shape: the tiny GEM3D
    teacher's 84 initialisers took 75 s on 2 CPU cores, 70 s of it XLA compiling truncated normals; built inside
    one ``jax.jit`` at the fast-compile level it takes 17 s (measured 2026-12-22). The draws are the same keys and
    ops, so the parameters equal the eager ones up to float rounding (7e-9 measured), not bit for bit.
    """
    from flax import nnx

    graphdef, _ = nnx.split(nnx.eval_shape(ctor))
    state = jax.jit(lambda: nnx.state(ctor()), compiler_options=cpu_compile_options(fast=True))()
    return nnx.merge(graphdef, state)


# XLA:CPU's own defaults, stated explicitly where a program must keep them even when XLA_FLAGS asks for the fast
# level process-wide (the test suite does: tests/conftest.py): the MJX physics (envs.world.physics_options) and the
# train steps whose config turns fast_compile off.
CPU_DEFAULT_COMPILE = {"xla_backend_optimization_level": 3, "xla_cpu_use_fusion_emitters": True}


def cpu_compile_options(fast: bool) -> dict | None:
    """On a CPU backend: ``CPU_FAST_COMPILE`` when ``fast``, else ``CPU_DEFAULT_COMPILE`` (XLA's defaults, explicitly,
    so a process-wide XLA_FLAGS does not change them); None on other backends."""
    if jax.default_backend() != "cpu":
        return None
    return dict(CPU_FAST_COMPILE if fast else CPU_DEFAULT_COMPILE)


def compiler_options(train_cfg) -> dict | None:
    """XLA options for a run's train step: ``cpu_compile_options(train_cfg.fast_compile)``."""
    return cpu_compile_options(bool(getattr(train_cfg, "fast_compile", False)))
