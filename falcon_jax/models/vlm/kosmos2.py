"""The Kosmos-2 vision-language model as one Flax module, plus parameter helpers.

Methods (call them through ``apply(..., method=...)`` or ``self.vlm.<method>`` from a parent):

- ``encode_images(pixel_values)``: (N, H, W, 3) CLIP-normalised -> (N, num_image_tokens, D)
- ``embed_tokens(ids)``: (N, L) -> (N, L, D) raw token embeddings
- ``decode(inputs_embeds, attention_mask, position_ids=None)``: -> (N, L, D) final hidden states
- ``__call__(pixel_values, input_ids, attention_mask, image_embeds_position_mask)``: HF semantics
- ``logits(hidden_states)``: the tied LM head (not used by FALCON)
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.connector import ImageToTextProjection
from falcon_jax.models.vlm.text import TextDecoder
from falcon_jax.models.vlm.vision import VisionTower
from falcon_jax.tree import count_params


def concrete_value(x: Any) -> np.ndarray | None:
    """``x`` as numpy when its value is known (eager call), None while it is being traced.

    Used to validate data-dependent preconditions eagerly; under ``jit`` they are the caller's
    responsibility (documented on each function).
    """
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def position_ids_from_input_ids(input_ids: jax.Array, padding_idx: int) -> jax.Array:
    """fairseq ``make_positions``: non-pad tokens count from ``padding_idx + 1``, pads get ``padding_idx``.

    (N, L) int -> (N, L) int32 (HF ``create_position_ids_from_input_ids``).
    """
    not_pad = (input_ids != padding_idx).astype(jnp.int32)
    return jnp.cumsum(not_pad, axis=1) * not_pad + padding_idx


def place_image_embeds(
    token_embeds: jax.Array, image_embeds: jax.Array, position_mask: jax.Array
) -> jax.Array:
    """Writes image tokens where ``position_mask`` is True (HF ``inputs_embeds[mask] = image_embeds``).

    Args:
      token_embeds: (N, L, D).
      image_embeds: (N, M, D); row n's k-th True position receives ``image_embeds[n, k]``.
      position_mask: (N, L) bool with exactly M True entries per row (checked when concrete).

    Returns:
      (N, L, D).
    """
    n, length, _ = token_embeds.shape
    m = image_embeds.shape[1]
    if tuple(position_mask.shape) != (n, length) or image_embeds.shape[0] != n:
        raise ValueError(
            f"image_embeds_position_mask: expected {(n, length)} for {n} images, got mask "
            f"{tuple(position_mask.shape)} and image_embeds {tuple(image_embeds.shape)}"
        )
    check_image_positions(position_mask, m)
    mask = position_mask.astype(bool)
    slot = jnp.clip(jnp.cumsum(mask, axis=1) - 1, 0, m - 1)
    gathered = jnp.take_along_axis(image_embeds.astype(token_embeds.dtype), slot[..., None], axis=1)
    return jnp.where(mask[..., None], gathered, token_embeds)


def check_image_positions(position_mask: jax.Array, num_image_tokens: int) -> None:
    """Raises unless every row of a concrete (N, L) mask marks exactly ``num_image_tokens`` positions."""
    counts = concrete_value(jnp.sum(position_mask.astype(bool), axis=1))
    if counts is not None and np.any(counts != num_image_tokens):
        raise ValueError(
            f"image_embeds_position_mask: every row must mark exactly {num_image_tokens} image positions, "
            f"got {counts.tolist()}"
        )


def l2_normalize(x: jax.Array, eps: float = 1e-12) -> jax.Array:
    """``torch.nn.functional.normalize(x, dim=-1)``: x / max(||x||, eps)."""
    norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=-1, keepdims=True))
    return x / jnp.maximum(norm, eps)


class Kosmos2(nn.Module):
    """Kosmos-2 (HF ``Kosmos2ForConditionalGeneration`` minus the tied LM head parameter)."""

    config: Kosmos2Config

    def setup(self):
        self.vision_model = VisionTower(self.config)
        self.image_to_text_projection = ImageToTextProjection(self.config)
        self.text_model = TextDecoder(self.config)

    def encode_images(self, pixel_values: jax.Array, *, deterministic: bool = True) -> jax.Array:
        """Image tokens for the text decoder.

        vision tower -> ``post_layernorm`` on all tokens -> L2-normalise each token ->
        ``image_to_text_projection``.

        Args:
          pixel_values: (N, H, W, 3) CLIP-normalised RGB at ``config.image_size``.

        Returns:
          (N, num_image_tokens, D) float32.
        """
        features = self.vision_model(pixel_values, deterministic=deterministic)
        return self.image_to_text_projection(l2_normalize(features), deterministic=deterministic)

    def embed_tokens(self, input_ids: jax.Array) -> jax.Array:
        """(N, L) int ids -> (N, L, D) raw, unscaled token embeddings (float32)."""
        ids = concrete_value(input_ids)
        vocab = self.config.text.vocab_size
        if ids is not None and ids.size and (ids.min() < 0 or ids.max() >= vocab):
            raise ValueError(
                f"input_ids: values must lie in [0, {vocab}), got range [{ids.min()}, {ids.max()}]"
            )
        return self.text_model.embed(input_ids)

    def decode(self, inputs_embeds: jax.Array, attention_mask: jax.Array, *args, **kwargs):
        """Text decoder on raw embeddings -> (N, L, D) final hidden states; the rest of the
        arguments (``position_ids``, ``deterministic``) and their meaning are ``TextDecoder.decode``'s."""
        return self.text_model.decode(inputs_embeds, attention_mask, *args, **kwargs)

    def logits(self, hidden_states: jax.Array) -> jax.Array:
        """(N, L, D) -> (N, L, vocab) through the LM head tied to ``embed_tokens``."""
        return self.text_model.logits(hidden_states)

    def __call__(
        self,
        pixel_values: jax.Array,
        input_ids: jax.Array,
        attention_mask: jax.Array,
        image_embeds_position_mask: jax.Array,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """HF ``Kosmos2ForConditionalGeneration.forward`` -> ``hidden_states[-1]``.

        Args:
          pixel_values: (N, H, W, 3) CLIP-normalised, one image per row.
          input_ids: (N, L) int token ids (the processor's image placeholders included).
          attention_mask: (N, L) bool / {0, 1}.
          image_embeds_position_mask: (N, L) bool, exactly ``num_image_tokens`` True per row.

        Returns:
          (N, L, D) float32 hidden states after the final LayerNorm.
        """
        check_image_positions(
            image_embeds_position_mask, self.config.num_image_tokens
        )  # fail before the towers
        image_embeds = self.encode_images(pixel_values, deterministic=deterministic)
        embeds = place_image_embeds(
            self.embed_tokens(input_ids), image_embeds, image_embeds_position_mask
        )
        positions = position_ids_from_input_ids(input_ids, self.config.text.pad_token_id)
        return self.decode(embeds, attention_mask, positions, deterministic=deterministic)


# ----------------------------------------------------------------------------- parameters


def dummy_inputs(config: Kosmos2Config, batch: int = 1) -> tuple:
    """Smallest valid ``__call__`` arguments (for ``init`` / ``eval_shape``)."""
    v, m = config.vision, config.num_image_tokens
    length = m + 2
    pixels = jnp.zeros((batch, v.image_size, v.image_size, v.num_channels), jnp.float32)
    ids = jnp.full((batch, length), config.text.bos_token_id, jnp.int32)
    mask = jnp.ones((batch, length), bool)
    image_mask = jnp.zeros((batch, length), bool).at[:, 1 : m + 1].set(True)
    return pixels, ids, mask, image_mask


def init_kosmos2_params(config: Kosmos2Config, rng: jax.Array) -> dict:
    """Freshly initialised ``{'params': ...}`` of ``Kosmos2(config)`` (one compiled call)."""
    return jax.jit(Kosmos2(config).init)(rng, *dummy_inputs(config))


def kosmos2_param_shapes(config: Kosmos2Config) -> dict:
    """``jax.ShapeDtypeStruct`` tree of ``{'params': ...}`` without allocating anything."""
    return jax.eval_shape(lambda r: init_kosmos2_params(config, r), jax.random.key(0))


def kosmos2_param_count(config: Kosmos2Config) -> int:
    """Number of parameters (1,664,485,376 at ``full()``: HF Kosmos-2 with the tied LM head once)."""
    return count_params(kosmos2_param_shapes(config)["params"])
