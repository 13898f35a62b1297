"""Kosmos-2's image-to-text connector: a latent-query cross-attention resampler (257 -> 64 tokens)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.layers import MultiHeadAttention, dense_init


class ImageToTextProjection(nn.Module):
    """HF ``Kosmos2ImageToTextProjection``.

    ``dense`` maps every vision token to the text width; the ``latent_query_num`` learned queries
    then attend (one multi-head attention, no mask, no inner LayerNorm) over the concatenation of
    the projected vision tokens and the queries themselves.
    """

    config: Kosmos2Config

    @nn.compact
    def __call__(self, features: jax.Array, *, deterministic: bool = True) -> jax.Array:
        """(N, T, Wv) normalised vision tokens -> (N, latent_query_num, D) float32 image tokens."""
        c, t = self.config, self.config.text
        x = nn.Dense(
            t.width, dtype=c.dtype, param_dtype=c.param_dtype, kernel_init=dense_init, name="dense"
        )(features).astype(jnp.float32)
        latents = self.param(
            "latent_query",
            nn.initializers.normal(1.0),
            (c.latent_query_num, t.width),
            c.param_dtype,
        )
        latents = jnp.broadcast_to(latents.astype(jnp.float32)[None], (x.shape[0],) + latents.shape)
        keys = jnp.concatenate([x, latents], axis=1)
        return MultiHeadAttention(
            width=t.width,
            heads=t.heads,
            dropout_rate=t.attention_dropout,
            deterministic=deterministic,
            dtype=c.dtype,
            param_dtype=c.param_dtype,
            attention_impl=c.attention_impl,
            name="x_attn",
        )(latents, keys)
