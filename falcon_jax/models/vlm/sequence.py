"""The FALCON multimodal sequence: ``[BOS][image_1 ...][image_2 ...][text ...][ACT][EOS]``.

Official ``BaseRoboVLM.forward_continuous`` (falcon_official.md §1.4) inserts each view's 64 image
tokens right after BOS (the wrist view is inserted second, at the same index, so it ends up *before*
the static view) and the action token(s) at ``seq_len - 1`` of the image-merged sequence
(``eos_offset`` 1). The official tokenizer pads with ``padding="longest"``, so ``seq_len`` is
``1 + M + L_max - 1`` with ``L_max`` the batch's longest prompt (BOS … EOS): ACT lands at index
``M + L_max - 1`` — before the longest row's EOS, after ``</s>`` and the pads of every shorter row
(B9) — and, with position ids counted over every slot (``create_position_ids_from_inputs_embeds``),
gets position id ``padding_idx + 1 + M + L_max - 1``. A padded training batch therefore sees a
different layout (and action position id) than the unpadded inference call. ``placement=
"before_eos"`` (the default) inserts the action token(s) right before each sample's own EOS, so a
padded batch reproduces the inference layout exactly; ``placement="official"`` reproduces the
released code (needed for training parity): ``L_max`` is the longest ``text_mask`` row of the
batch, whatever fixed length L the text is padded to here (the slots past ``L_max`` are masked
pads after ACT, invisible to it under the causal mask). The official "batch" is what one GPU's
tokenizer call saw; here it is the rows passed in (the whole jitted batch).

Everything is static-shaped and jittable: the output is a per-row gather from the concatenation of
the token, image and action embeddings.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.models.vlm.kosmos2 import concrete_value

PLACEMENTS = ("before_eos", "official")


def build_falcon_sequence(
    token_embeds: jax.Array,
    text_mask: jax.Array,
    image_embeds: Sequence[jax.Array],
    action_embeds: jax.Array,
    placement: str = "before_eos",
) -> tuple:
    """Assembles the decoder input of FALCON.

    Args:
      token_embeds: (N, L, D) raw token embeddings of right-padded ids ``[BOS] text [EOS] [PAD]...``.
      text_mask: (N, L) bool; a prefix of Trues of length n_i >= 2 per row (BOS ... EOS). Checked
        when concrete; under ``jit`` the caller guarantees it (tokenizer ``batch`` output does).
      image_embeds: image token blocks in sequence order, each (N, M_i, D) (FALCON: [wrist, static]
        when the wrist camera is used, else [static]). May be empty.
      action_embeds: (N, A, D) the action token(s), A >= 1.
      placement: "before_eos" (ACT right before each row's EOS) or "official" (every row's ACT
        at ``sum(M) + L_max - 1``, L_max = the longest row of ``text_mask``, B9).

    Returns:
      ``(inputs_embeds, attention_mask, action_positions)``: (N, L', D) with L' = L + sum(M_i) + A,
      (N, L') bool (images and actions always True, text positions carry ``text_mask``), and
      (N, A) int32 indices of the action tokens in the sequence.
    """
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    if token_embeds.ndim != 3:
        raise ValueError(f"token_embeds: expected (N, L, D), got {tuple(token_embeds.shape)}")
    n, length, dim = token_embeds.shape
    if tuple(text_mask.shape) != (n, length):
        raise ValueError(f"text_mask: expected {(n, length)}, got {tuple(text_mask.shape)}")
    if length < 2:
        raise ValueError(
            f"token_embeds: the text needs at least BOS and EOS (L >= 2), got L = {length}"
        )
    image_embeds = list(image_embeds)
    for i, block in enumerate(image_embeds):
        if block.ndim != 3 or block.shape[0] != n or block.shape[2] != dim:
            raise ValueError(
                f"image_embeds[{i}]: expected ({n}, M, {dim}), got {tuple(block.shape)}"
            )
    if (
        action_embeds.ndim != 3
        or action_embeds.shape[0] != n
        or action_embeds.shape[2] != dim
        or action_embeds.shape[1] < 1
    ):
        raise ValueError(
            f"action_embeds: expected ({n}, A >= 1, {dim}), got {tuple(action_embeds.shape)}"
        )
    text_mask = text_mask.astype(bool)
    _check_right_padded(text_mask)

    num_image = sum(int(b.shape[1]) for b in image_embeds)
    num_action = int(action_embeds.shape[1])
    dtype = token_embeds.dtype
    # Source rows: [tokens (L) | image blocks (sum M) | actions (A)].
    source = jnp.concatenate(
        [token_embeds] + [b.astype(dtype) for b in image_embeds] + [action_embeds.astype(dtype)],
        axis=1,
    )
    source_mask = jnp.concatenate([text_mask, jnp.ones((n, num_image + num_action), bool)], axis=1)

    # `eos` = index (in the text) before which ACT goes: the row's EOS, or (official) the last
    # slot of the batch-longest prompt.
    text_lengths = jnp.sum(text_mask, axis=1).astype(jnp.int32)
    if placement == "before_eos":
        eos = text_lengths - 1
    else:
        eos = jnp.full((n,), jnp.max(text_lengths) - 1, jnp.int32)
    eos = eos[:, None]
    p = jnp.arange(length + num_image + num_action, dtype=jnp.int32)[None, :]
    act_start = num_image + eos  # first ACT slot in the output
    token_before = p - num_image  # text tokens 1 .. eos-1
    token_after = p - num_image - num_action  # text tokens eos .. L-1
    index = jnp.where(
        p == 0,
        0,
        jnp.where(
            p <= num_image,
            length + p - 1,
            jnp.where(
                p < act_start,
                token_before,
                jnp.where(
                    p < act_start + num_action, length + num_image + (p - act_start), token_after
                ),
            ),
        ),
    )
    inputs_embeds = jnp.take_along_axis(source, index[..., None], axis=1)
    attention_mask = jnp.take_along_axis(source_mask, index, axis=1)
    action_positions = act_start + jnp.arange(num_action, dtype=jnp.int32)[None, :]
    return inputs_embeds, attention_mask, action_positions


def gather_positions(hidden_states: jax.Array, positions: jax.Array) -> jax.Array:
    """(N, L', D) hidden states, (N, A) indices -> (N, A, D) (e.g. the action feature)."""
    return jnp.take_along_axis(hidden_states, positions[..., None].astype(jnp.int32), axis=1)


def _check_right_padded(text_mask: jax.Array) -> None:
    mask = concrete_value(text_mask)
    if mask is None:
        return
    counts = mask.sum(axis=1)
    prefix = np.arange(mask.shape[1])[None, :] < counts[:, None]
    bad = np.nonzero(np.any(prefix != mask, axis=1) | (counts < 2))[0]
    if bad.size:
        raise ValueError(
            "text_mask: every row must be right-padded (a prefix of Trues) with at least BOS and EOS; "
            f"rows {bad.tolist()} are not, e.g. row {int(bad[0])} = {mask[bad[0]].astype(int).tolist()}"
        )
