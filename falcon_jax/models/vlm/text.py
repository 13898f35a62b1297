"""Kosmos-2's text decoder: pre-LN blocks with sub-LN (``inner_attn_ln``, ``ffn_layernorm``)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.layers import (
    dense,
    dense_init,
    exact_gelu,
    layer_norm,
    scanned,
    sinusoidal_positions,
    tower_attention,
)


class TextFFN(nn.Module):
    """``fc1`` -> GELU -> dropout -> ``ffn_layernorm`` -> ``fc2`` -> dropout (HF ``Kosmos2TextFFN``)."""

    config: Kosmos2Config
    deterministic: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, t = self.config, self.config.text
        h = exact_gelu(dense(t.ffn_dim, c.dtype, c.param_dtype, "fc1")(x).astype(jnp.float32))
        h = nn.Dropout(t.activation_dropout)(h, deterministic=self.deterministic)
        h = layer_norm(t.layer_norm_eps, c.param_dtype, "ffn_layernorm")(h)
        h = dense(t.width, c.dtype, c.param_dtype, "fc2")(h).astype(jnp.float32)
        return nn.Dropout(t.dropout)(h, deterministic=self.deterministic)


class TextBlock(nn.Module):
    """One decoder block (HF ``Kosmos2TextBlock``); scanned over depth."""

    config: Kosmos2Config
    deterministic: bool = True

    @nn.compact
    def __call__(self, x: jax.Array, key_mask: jax.Array):
        """(N, L, D) float32, key_mask (N, L) bool -> ((N, L, D) float32, None)."""
        c, t = self.config, self.config.text
        h = layer_norm(t.layer_norm_eps, c.param_dtype, "self_attn_layer_norm")(x)
        h = tower_attention(
            c,
            t,
            deterministic=self.deterministic,
            name="self_attn",
            inner_layernorm=True,
            layer_norm_eps=t.layer_norm_eps,
            fused_qkv=c.fused_qkv,
        )(h, key_mask=key_mask, is_causal=True)
        x = x + nn.Dropout(t.dropout)(h, deterministic=self.deterministic)
        h = layer_norm(t.layer_norm_eps, c.param_dtype, "final_layer_norm")(x)
        x = x + TextFFN(c, deterministic=self.deterministic, name="ffn")(h)
        return x, None


class TextDecoder(nn.Module):
    """Token embeddings + sinusoidal positions + blocks + final LayerNorm (HF ``Kosmos2TextTransformer``).

    The LM head is tied to ``embed_tokens`` in HF and unused by FALCON, so it has no parameter
    here; ``logits`` computes it from the embeddings when needed.
    """

    config: Kosmos2Config

    def setup(self):
        c, t = self.config, self.config.text
        # Output float32: the residual stream starts here.
        self.embed_tokens = nn.Embed(
            t.vocab_size,
            t.width,
            embedding_init=dense_init,
            dtype=jnp.float32,
            param_dtype=c.param_dtype,
        )
        self.layer_norm = nn.LayerNorm(
            epsilon=t.layer_norm_eps, dtype=jnp.float32, param_dtype=c.param_dtype
        )

    def embed(self, input_ids: jax.Array) -> jax.Array:
        """(N, L) int ids -> (N, L, D) raw (unscaled) token embeddings, float32."""
        return self.embed_tokens(input_ids)

    def logits(self, hidden_states: jax.Array) -> jax.Array:
        """(N, L, D) final hidden states -> (N, L, vocab) with the tied LM head."""
        return self.embed_tokens.attend(hidden_states.astype(jnp.float32))

    @nn.compact
    def decode(
        self,
        inputs_embeds: jax.Array,
        attention_mask: jax.Array,
        position_ids: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """Runs the decoder on raw embeddings (HF ``forward`` with ``inputs_embeds``).

        Args:
          inputs_embeds: (N, L, D) unscaled embeddings (token, image or action); scaled by
            ``sqrt(D)`` here, as HF scales ``inputs_embeds``.
          attention_mask: (N, L) bool / {0, 1}; False keys are never attended.
          position_ids: (N, L) int; default ``2 .. L + 1`` for every row, HF's
            ``create_position_ids_from_inputs_embeds`` (pads included, official behaviour B9).
          deterministic: False enables dropout (``dropout`` rng).

        Returns:
          (N, L, D) float32 hidden states after the final LayerNorm (HF ``hidden_states[-1]``).
        """
        c, t = self.config, self.config.text
        if inputs_embeds.ndim != 3 or inputs_embeds.shape[-1] != t.width:
            raise ValueError(
                f"inputs_embeds: expected (N, L, {t.width}), got {tuple(inputs_embeds.shape)}"
            )
        n, length = inputs_embeds.shape[:2]
        if tuple(attention_mask.shape) != (n, length):
            raise ValueError(
                f"attention_mask: expected {(n, length)}, got {tuple(attention_mask.shape)}"
            )
        if position_ids is None:
            position_ids = jnp.broadcast_to(
                jnp.arange(length, dtype=jnp.int32) + t.pad_token_id + 1, (n, length)
            )
        elif tuple(position_ids.shape) != (n, length):
            raise ValueError(
                f"position_ids: expected {(n, length)}, got {tuple(position_ids.shape)}"
            )

        x = inputs_embeds.astype(jnp.float32) * t.embed_scale
        x = x + sinusoidal_positions(position_ids, t.width, t.pad_token_id)
        # HF applies the embedding dropout twice (in forward_embedding and again in forward).
        x = nn.Dropout(t.dropout)(x, deterministic=deterministic)
        x = nn.Dropout(t.dropout)(x, deterministic=deterministic)
        x, _ = scanned(TextBlock, c, length=t.layers, deterministic=deterministic)(
            x, attention_mask.astype(bool)
        )
        return self.layer_norm(x)
