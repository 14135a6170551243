"""Multi-step distillation from the frozen pretrained 3D extractor (paper §3.2, App. A.3; docs/PAPER.md §1.9).

  teacher F_t, F_{t+1} (B, D, D, D, C_f = 128)  --patchify_mean (p^3 average pooling)-->  x~ (B, T, C_f)
  policy x_t (encoder token grid, (B, T, C)), x_{t+1} (Perceiver decoder output over the grid, (B, T, C))
    --one linear map C -> C_f (shared by both terms)-->  z_t, z_{t+1}
  L_distill = (1 - cos(z_t, x~_t)) + (1 - cos(z_{t+1}, x~_{t+1})), each term a mean over tokens (and batch)
  L = L_action + lambda(step) * L_distill

The paper writes "cos"; we read L_cos as 1 - cosine similarity (so each term is 0 for identical and 2 for opposite
tokens). Modes (``PolicyConfig.distill``):
  'multi_step'        both terms (GEM3D);
  'single_step'       the x_t term only (the paper's ablation);
  'none'              no distillation, no teacher (PerAct);
  'pretrain_finetune' no distillation; the pretrained extractor is the policy's encoder, fine-tuned end to end.

lambda schedule: the paper lists lambda_distill = [1, 0.5, 0.3, 0.2, 0.1, 0.05] and gives no boundaries. We step
through the list over equal parts of ``total_steps`` (12K steps -> a new value every 2K steps); steps past the end
keep the last value. Whether the x_t token is read before or after the proprio concatenation is not given either:
we use the full encoder token (patch features + tiled proprio, before language and positions), so that x_t and
x_{t+1} have the same width and one linear map serves both.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from gem3d_jax.policy.config import DISTILL_MODES, TEACHER_MODES  # noqa: F401  (re-exported)
from gem3d_jax.policy.encoder import patchify_mean_batch

__all__ = ["DISTILL_MODES", "TEACHER_MODES", "cosine_distance", "distill_lambda", "teacher_tokens",
           "distill_terms", "teacher_token_table"]



def cosine_distance(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    """1 - cos(a, b) along the last axis: (..., C), (..., C) -> (...,), in [0, 2]. Computed in float32."""
    a = a.astype(jnp.float32)
    b = b.astype(jnp.float32)
    na = jnp.sqrt(jnp.sum(a * a, axis=-1))
    nb = jnp.sqrt(jnp.sum(b * b, axis=-1))
    return 1.0 - jnp.sum(a * b, axis=-1) / jnp.maximum(na * nb, eps)


def distill_lambda(step: jax.Array | int, total_steps: int,
                   schedule: Sequence[float] = (1.0, 0.5, 0.3, 0.2, 0.1, 0.05)) -> jax.Array:
    """Piecewise-constant lambda(step): ``schedule[min(step * len(schedule) // total_steps, len - 1)]``. float32."""
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}")
    if not schedule:
        raise ValueError("the lambda schedule is empty")
    n = len(schedule)
    step = jnp.clip(jnp.asarray(step, jnp.int32), 0, total_steps)  # integer arithmetic: exact boundaries
    part = jnp.minimum(step * n // total_steps, n - 1)
    return jnp.asarray(schedule, jnp.float32)[part]


def teacher_tokens(F: jax.Array, patch: int) -> jax.Array:
    """Teacher volume F (B, D, D, D, C_f) -> reference tokens x~ (B, T, C_f), T = (D / p)^3, C-order (x, y, z)."""
    g = patchify_mean_batch(F, patch)
    return g.reshape(g.shape[0], -1, g.shape[-1])


def distill_terms(z_t: jax.Array, ref_t: jax.Array, z_next: jax.Array | None = None,
                  ref_next: jax.Array | None = None) -> dict[str, jax.Array]:
    """The two cosine terms, before lambda, each the mean over batch and tokens.

    z_t, ref_t: (B, T, C_f) projected policy tokens and teacher tokens of o_t; z_next, ref_next the same for
    x_{t+1} vs o_{t+1} (None -> that term is 0, single-step mode). The teacher side is wrapped in stop_gradient.
    Returns dict(distill_t (), distill_next (), distill () = their sum).
    """
    if z_t.shape != ref_t.shape:
        raise ValueError(f"policy tokens {tuple(z_t.shape)} and teacher tokens {tuple(ref_t.shape)} differ in shape")
    t = jnp.mean(cosine_distance(z_t, jax.lax.stop_gradient(ref_t)))
    if z_next is None:
        nxt = jnp.zeros((), jnp.float32)
    else:
        if z_next.shape != ref_next.shape:
            raise ValueError(f"policy tokens {tuple(z_next.shape)} and teacher tokens {tuple(ref_next.shape)} "
                             "differ in shape")
        nxt = jnp.mean(cosine_distance(z_next, jax.lax.stop_gradient(ref_next)))
    return dict(distill_t=t, distill_next=nxt, distill=t + nxt)


def teacher_token_table(teacher_graphdef, teacher_state, frames: dict, patch: int, chunk: int = 8) -> jax.Array:
    """The frozen teacher's reference tokens of every stored frame, computed once: (F, T, C_f) float32.

    Without SE(3) augmentation a frame's teacher tokens never change, so the train step can read them from this
    table instead of running the teacher on o_t and o_{t+1} at every step (``data.make_batch`` gathers them as
    ``teacher_tokens`` / ``next_teacher_tokens``). frames: the device frame table of ``data.TransitionTable``.
    """
    from flax import nnx

    from gem3d_jax.policy.data import frame_observations

    n = int(frames["rgb"].shape[0])

    @jax.jit
    def run(state, rows):
        rgb, pts, valid = frame_observations(frames, rows)
        F, _ = nnx.merge(teacher_graphdef, state)(rgb, pts, valid)
        return teacher_tokens(F.astype(jnp.float32), patch)

    out = []
    for s in range(0, n, chunk):
        rows = jnp.minimum(jnp.arange(s, s + chunk), n - 1)  # one shape: the last chunk repeats the last frame
        out.append(run(teacher_state, rows)[: min(chunk, n - s)])
    return jnp.concatenate(out)
