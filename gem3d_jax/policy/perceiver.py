"""PerceiverIO, used as the policy's latent dynamics model (paper §3.2; PerAct's Perceiver-IO, docs/PAPER.md §2.3).

Structure (PerAct's ``PerceiverVoxelLangEncoder`` core, re-expressed in Flax NNX):

  latents (N, C_l) learned  --cross-attn (PreNorm on both sides; 1 head x 64 in PerAct)--> + residual -> GEGLU FFN
  -> ``depth`` x [self-attn (heads x dim_head) + residual, GEGLU FFN + residual]
  -> decoder cross-attn: queries = the input token sequence, context = the latents, output width = token width,
     no residual (as PerAct) -> one output token per input token.

The decoder output over the token grid (language positions cropped out by the caller) is GEM3D's x_{t+1}.
Attention logits and softmax are computed in float32 whatever the matmul dtype. Dropout is explicit: pass a
``jax.random`` key to apply it (training), or ``None`` (inference / no dropout).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

__all__ = ["Attention", "GEGLUFeedForward", "PerceiverIO", "dropout", "fan_in_uniform"]


def fan_in_uniform(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
    """Kernel initialiser of every Linear / Conv of the policy: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in =
    prod(shape[:-1]) (PyTorch's default for nn.Linear / nn.Conv3d, which PerAct and GEM3D use; biases: we use 0).

    The numbers are drawn as a flat vector and reshaped: XLA:CPU compiles random bits for 5-D conv kernels very
    slowly (seconds per shape), a flat draw compiles in a fraction of that.
    """
    fan_in = int(np.prod(shape[:-1])) if len(shape) > 1 else int(shape[0])
    bound = 1.0 / math.sqrt(max(fan_in, 1))
    n = int(np.prod(shape))
    return jax.random.uniform(key, (n,), jnp.float32, -bound, bound).reshape(shape).astype(dtype)


def dropout(x: jax.Array, rate: float, key: jax.Array | None) -> jax.Array:
    """Inverted dropout; identity when ``key`` is None or ``rate`` == 0."""
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros((), x.dtype))


class Attention(nnx.Module):
    """Multi-head attention from queries x (B, N, C_q) to context (B, M, C_k) -> (B, N, C_q).

    q, k, v projections have no bias and the output projection has one (as PerAct). ``mask`` (B, M) bool marks
    context positions that may be attended to. Dropout (rate ``dropout_rate``) acts on the attention weights.
    """

    def __init__(self, query_dim: int, context_dim: int, heads: int, dim_head: int, *, dropout_rate: float = 0.0,
                 dtype=jnp.float32, rngs: nnx.Rngs):
        inner = heads * dim_head
        self.heads, self.dim_head, self.dropout_rate = heads, dim_head, float(dropout_rate)
        self.to_q = nnx.Linear(query_dim, inner, use_bias=False, kernel_init=fan_in_uniform, dtype=dtype, rngs=rngs)
        self.to_kv = nnx.Linear(context_dim, 2 * inner, use_bias=False, kernel_init=fan_in_uniform, dtype=dtype,
                                rngs=rngs)
        self.to_out = nnx.Linear(inner, query_dim, kernel_init=fan_in_uniform, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, context: jax.Array, mask: jax.Array | None = None, *,
                 key: jax.Array | None = None) -> jax.Array:
        b, n, _ = x.shape
        m = context.shape[1]
        q = self.to_q(x).reshape(b, n, self.heads, self.dim_head)
        k, v = jnp.split(self.to_kv(context), 2, axis=-1)
        k = k.reshape(b, m, self.heads, self.dim_head)
        v = v.reshape(b, m, self.heads, self.dim_head)
        logits = jnp.einsum("bnhd,bmhd->bhnm", q, k, preferred_element_type=jnp.float32)
        logits = logits * (1.0 / math.sqrt(self.dim_head))
        if mask is not None:
            logits = jnp.where(mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
        w = jax.nn.softmax(logits, axis=-1)
        w = dropout(w, self.dropout_rate, key)
        out = jnp.einsum("bhnm,bmhd->bnhd", w.astype(v.dtype), v)
        return self.to_out(out.reshape(b, n, self.heads * self.dim_head))


class GEGLUFeedForward(nnx.Module):
    """PreNorm'ed by the caller: Linear(C, 2 m C) -> a * gelu(gate) -> Linear(m C, C). (B, N, C) -> (B, N, C)."""

    def __init__(self, dim: int, mult: int = 4, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(dim, 2 * mult * dim, kernel_init=fan_in_uniform, dtype=dtype, rngs=rngs)
        self.fc2 = nnx.Linear(mult * dim, dim, kernel_init=fan_in_uniform, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        a, gate = jnp.split(self.fc1(x), 2, axis=-1)
        return self.fc2(a * jax.nn.gelu(gate, approximate=False))


def _ln(dim: int, rngs: nnx.Rngs) -> nnx.LayerNorm:
    # LayerNorm statistics in float32 even when the matmuls run in bfloat16.
    return nnx.LayerNorm(dim, epsilon=1e-5, dtype=jnp.float32, rngs=rngs)


class _SelfBlock(nnx.Module):
    def __init__(self, dim: int, heads: int, dim_head: int, mult: int, dropout_rate: float, dtype, rngs: nnx.Rngs):
        self.norm1 = _ln(dim, rngs)
        self.attn = Attention(dim, dim, heads, dim_head, dropout_rate=dropout_rate, dtype=dtype, rngs=rngs)
        self.norm2 = _ln(dim, rngs)
        self.ff = GEGLUFeedForward(dim, mult, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, key: jax.Array | None) -> jax.Array:
        h = self.norm1(x).astype(x.dtype)
        x = x + self.attn(h, h, key=key).astype(x.dtype)
        return x + self.ff(self.norm2(x).astype(x.dtype)).astype(x.dtype)


class PerceiverIO(nnx.Module):
    """PerceiverIO over a token sequence.

    Args (sizes; paper/PerAct values in brackets):
      token_dim: width C of the input tokens [128 = 2 x im_channels 64].
      num_latents, latent_dim: the learned latent array [2048 x 512].
      depth: self-attention layers [6]; latent_heads x latent_dim_head [8 x 64].
      cross_heads x cross_dim_head: encoder and decoder cross-attention [1 x 64].
      ffn_mult: GEGLU expansion [4].
      input_dropout: dropout on the encoder cross-attention weights [0.1]; attn_dropout: on self-attention [0.1].
      dtype: matmul dtype (float32 or bfloat16); parameters stay float32.

    Call: tokens (B, S, C), mask (B, S) bool (False = padding, never attended to), key (dropout) or None
      -> (out (B, S, C) decoder output, one per input token; latents (B, N, C_l)).
    """

    def __init__(self, token_dim: int, num_latents: int, latent_dim: int, depth: int, latent_heads: int,
                 latent_dim_head: int, cross_heads: int = 1, cross_dim_head: int = 64, ffn_mult: int = 4,
                 input_dropout: float = 0.0, attn_dropout: float = 0.0, *, decoder_residual: bool = False,
                 dtype=jnp.float32, rngs: nnx.Rngs):
        self.dtype = dtype
        self.decoder_residual = bool(decoder_residual)
        # PerAct: latents ~ N(0, 1).
        self.latents = nnx.Param(jax.random.normal(rngs.params(), (num_latents, latent_dim), jnp.float32))
        self.enc_norm_q = _ln(latent_dim, rngs)
        self.enc_norm_ctx = _ln(token_dim, rngs)
        self.enc_attn = Attention(latent_dim, token_dim, cross_heads, cross_dim_head, dropout_rate=input_dropout,
                                  dtype=dtype, rngs=rngs)
        self.enc_norm_ff = _ln(latent_dim, rngs)
        self.enc_ff = GEGLUFeedForward(latent_dim, ffn_mult, dtype=dtype, rngs=rngs)
        self.blocks = nnx.List([_SelfBlock(latent_dim, latent_heads, latent_dim_head, ffn_mult, attn_dropout, dtype,
                                           rngs) for _ in range(depth)])
        self.dec_norm_q = _ln(token_dim, rngs)
        self.dec_norm_ctx = _ln(latent_dim, rngs)
        self.dec_attn = Attention(token_dim, latent_dim, cross_heads, cross_dim_head, dtype=dtype, rngs=rngs)

    def __call__(self, tokens: jax.Array, mask: jax.Array | None = None, *,
                 key: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        b = tokens.shape[0]
        keys = [None] * (len(self.blocks) + 1) if key is None else list(jax.random.split(key, len(self.blocks) + 1))
        x = jnp.broadcast_to(self.latents[...], (b,) + self.latents.shape).astype(self.dtype)
        ctx = self.enc_norm_ctx(tokens).astype(self.dtype)
        x = x + self.enc_attn(self.enc_norm_q(x).astype(self.dtype), ctx, mask, key=keys[0]).astype(self.dtype)
        x = x + self.enc_ff(self.enc_norm_ff(x).astype(self.dtype)).astype(self.dtype)
        for blk, k in zip(self.blocks, keys[1:]):
            x = blk(x, k)
        out = self.dec_attn(self.dec_norm_q(tokens).astype(self.dtype), self.dec_norm_ctx(x).astype(self.dtype))
        if self.decoder_residual:  # Perceiver IO's query residual (PerAct leaves it out)
            out = out + tokens.astype(out.dtype)
        return out, x
