"""Kosmos-2's image-to-text connector: a latent-query cross-attention resampler (257 -> 64 tokens)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.layers import dense, tower_attention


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
        x = dense(t.width, c.dtype, c.param_dtype, "dense")(features).astype(jnp.float32)
        latents = self.param(
            "latent_query",
            nn.initializers.normal(1.0),
            (c.latent_query_num, t.width),
            c.param_dtype,
        )
        latents = jnp.broadcast_to(latents.astype(jnp.float32)[None], (x.shape[0],) + latents.shape)
        keys = jnp.concatenate([x, latents], axis=1)
        return tower_attention(c, t, deterministic=deterministic, name="x_attn")(latents, keys)
