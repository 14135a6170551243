"""Multi-head scaled dot-product attention (cross and self) and a pre-norm transformer block around it.

Shapes: queries (B, Nq, Cq), context (B, Nk, Ck); an optional key mask (B, Nk) bool (True = attend).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax.nn.layers import MLP

__all__ = ["MultiHeadAttention", "AttentionBlock", "masked_softmax"]


def masked_softmax(logits: jax.Array, mask: jax.Array | None, axis: int = -1) -> jax.Array:
    """Softmax along ``axis`` that ignores entries where ``mask`` is False.

    A row with no valid entry returns all zeros (not NaN): such a query attends to nothing."""
    if mask is None:
        return jax.nn.softmax(logits, axis=axis)
    neg = jnp.finfo(logits.dtype).min
    z = jnp.where(mask, logits, neg)
    z = z - jax.lax.stop_gradient(jnp.max(z, axis=axis, keepdims=True))
    e = jnp.where(mask, jnp.exp(z), 0.0)
    s = jnp.sum(e, axis=axis, keepdims=True)
    return e / jnp.where(s > 0, s, 1.0)


class MultiHeadAttention(nnx.Module):
    """Multi-head attention: softmax(q k^T / sqrt(head_dim)) v with separate q / k / v / out projections.

    q: (B, Nq, q_dim), kv: (B, Nk, kv_dim), mask: (B, Nk) bool or None -> (B, Nq, out_dim).
    Self-attention is ``attn(x, x)``.
    """

    def __init__(
        self,
        q_dim: int,
        kv_dim: int,
        num_heads: int,
        head_dim: int,
        out_dim: int | None = None,
        *,
        rngs: nnx.Rngs,
    ):
        inner = num_heads * head_dim
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.to_q = nnx.Linear(q_dim, inner, use_bias=False, rngs=rngs)
        self.to_kv = nnx.Linear(kv_dim, 2 * inner, use_bias=False, rngs=rngs)  # keys and values in one matmul
        self.to_out = nnx.Linear(inner, out_dim or q_dim, rngs=rngs)

    def __call__(self, q: jax.Array, kv: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        h, dh = self.num_heads, self.head_dim
        qh = self.to_q(q).reshape(*q.shape[:-1], h, dh)  # (B, Nq, H, dh)
        kvh = self.to_kv(kv).reshape(*kv.shape[:-1], 2, h, dh)  # (B, Nk, 2, H, dh)
        kh, vh = kvh[..., 0, :, :], kvh[..., 1, :, :]
        logits = jnp.einsum("bqhd,bkhd->bhqk", qh, kh) / jnp.sqrt(jnp.asarray(dh, q.dtype))
        m = None if mask is None else mask[:, None, None, :]
        attn = masked_softmax(logits, m, axis=-1)
        out = jnp.einsum("bhqk,bkhd->bqhd", attn, vh).reshape(*q.shape[:-1], h * dh)
        return self.to_out(out)


class AttentionBlock(nnx.Module):
    """Pre-norm transformer block: x + Attn(LN(x), LN(ctx)); then x + FFN(LN(x)) with FFN = Linear-GELU-Linear.

    x: (B, Nq, dim), ctx: (B, Nk, ctx_dim) (None = self-attention on x), mask: (B, Nk) -> (B, Nq, dim).
    """

    def __init__(
        self,
        dim: int,
        ctx_dim: int | None,
        num_heads: int,
        *,
        head_dim: int | None = None,
        ffn_mult: int = 2,
        rngs: nnx.Rngs,
    ):
        ctx_dim = dim if ctx_dim is None else ctx_dim
        head_dim = head_dim or max(1, dim // num_heads)
        self.norm_q = nnx.LayerNorm(dim, rngs=rngs)
        self.norm_kv = nnx.LayerNorm(ctx_dim, rngs=rngs)
        self.attn = MultiHeadAttention(dim, ctx_dim, num_heads, head_dim, dim, rngs=rngs)
        self.norm_ff = nnx.LayerNorm(dim, rngs=rngs)
        self.ffn = MLP(dim, [ffn_mult * dim], dim, act="gelu", rngs=rngs)

    def __call__(self, x: jax.Array, ctx: jax.Array | None = None, mask: jax.Array | None = None) -> jax.Array:
        xn = self.norm_q(x)
        cn = xn if ctx is None else self.norm_kv(ctx)
        x = x + self.attn(xn, cn, mask)
        return x + self.ffn(self.norm_ff(x))
