"""Fusion of the VLM action feature with the ESM spatial tokens (the paper's ablation variants).

- ``add`` (paper, official): ``f = t_act + D(pool(T_spl))`` with the zero-initialised adapter D.
- ``film``: the adapter predicts a per-channel scale and shift, ``f = t_act·(1 + γ) + β``
  (zero-initialised, so it starts as the identity).
- ``cross_attention``: the action feature queries the adapted spatial tokens,
  ``f = t_act + W_o·MHA(t_act, D(T_spl))`` with ``W_o`` zero-initialised.
- ``vlm_tokens``: the spatial tokens are pooled into K tokens, adapted, and inserted into the VLM
  sequence (before the action token) instead of being fused in the head; here ``f = t_act``.

The official release implements only ``add``; the other three are ours (see docs/model.md).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.head.adapter import dense
from falcon_jax.nn.attention import dot_product_attention
from falcon_jax.nn.precision import canonical_dtype


def pool_tokens(tokens: jax.Array, how: str) -> jax.Array:
    """(B, T, P, Ds) → (B, T, Ds) max or mean over the P spatial tokens."""
    if how == "max":
        return jnp.max(tokens, axis=-2)
    if how == "mean":
        return jnp.mean(tokens.astype(jnp.float32), axis=-2).astype(tokens.dtype)
    raise ValueError(f"unknown pooling {how!r}")


def pool_to_k_tokens(tokens: jax.Array, k: int) -> jax.Array:
    """(B, T, P, Ds) → (B, T, K, Ds): max over K contiguous groups of P/K tokens (AdaptiveMaxPool1d)."""
    p = tokens.shape[-2]
    if p % k:
        raise ValueError(f"vlm_tokens fusion: {p} spatial tokens are not divisible into {k} groups")
    return jnp.max(tokens.reshape(*tokens.shape[:-2], k, p // k, tokens.shape[-1]), axis=-2)


class CrossAttentionFusion(nn.Module):
    """t_act (B, T, D) attends to adapted spatial tokens (B, T, P, D); returns the residual update."""

    num_heads: int
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, query: jax.Array, tokens: jax.Array) -> jax.Array:
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        b, t, d = query.shape
        p = tokens.shape[-2]
        h = self.num_heads
        q = dense(d, "q_proj", dt, pdt)(query).reshape(b * t, 1, h, d // h)
        k = dense(d, "k_proj", dt, pdt)(tokens).reshape(b * t, p, h, d // h)
        v = dense(d, "v_proj", dt, pdt)(tokens).reshape(b * t, p, h, d // h)
        out = dot_product_attention(q, k, v, implementation="xla").reshape(b, t, d)
        return dense(d, "out_proj", dt, pdt, zero=True)(out)
