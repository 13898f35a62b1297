"""Alternating-attention aggregator with depth and camera-pose conditioning (``ReplaceAggregator_Depth``).

Per frame the token sequence is [camera (1), registers (R), patches (P)]. Camera and register tokens
come in two learned versions: index 0 for frame 0 of each sample, index 1 for every later frame —
the only thing that tells frames apart (there is no temporal position). Depth conditioning adds the
depth-patch embedding to the patch tokens of depth frames and the learned ``depth_placeholder`` to
every other frame, also when no depth is used at all (B6). Camera conditioning *replaces* the camera
token of camera frames by ``pose_embedding(pose9)``.

Then ``depth`` times: a frame block on (B·S, T, C) and a global block on (B, S·T, C), frame-major,
both with QK-norm and the same 2-D RoPE grid for every frame. Layer i of the output is
``concat[frame_out_i, global_out_i]`` (B, S, T, 2C). The pairs run as one ``nn.scan``; only the
layers asked for are kept (a carried buffer), so the policy path holds one layer, not 24.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.models.esm.config import ESMConfig
from falcon_jax.models.esm.dino import DinoPatchEmbed, PatchEmbed
from falcon_jax.models.esm.layers import (
    Block,
    block_kwargs,
    dense,
    rope_positions,
    rope_tables,
)
from falcon_jax.nn.precision import canonical_dtype


def expand_first_frame_tokens(tokens: jax.Array, batch: int, frames: int) -> jax.Array:
    """(1, 2, X, C) learned tokens → (B, S, X, C): version 0 for frame 0, version 1 for the rest."""
    first = jnp.broadcast_to(tokens[:, :1], (batch, 1) + tokens.shape[2:])
    rest = jnp.broadcast_to(tokens[:, 1:], (batch, frames - 1) + tokens.shape[2:])
    return jnp.concatenate([first, rest], axis=1)


class AlternatingLayer(nn.Module):
    """One (frame block, global block) pair; the scan body. Params: ``frame_blocks``, ``global_blocks``."""

    config: ESMConfig

    @nn.compact
    def __call__(self, carry, slot, rope_frame, rope_global):
        tokens, kept = carry  # (B, S, T, C), (n_keep, B, S, T, 2C)
        cfg = self.config
        b, s, t, c = tokens.shape
        dt = canonical_dtype(cfg.dtype)
        kwargs = block_kwargs(
            cfg, cfg.num_heads, cfg.mlp_ratio, cfg.init_values, dtype=dt, qk_norm=True
        )
        cls = nn.remat(Block) if cfg.remat else Block
        frame_out = cls(**kwargs, name="frame_blocks")(tokens.reshape(b * s, t, c), *rope_frame)
        frame_out = frame_out.reshape(b, s, t, c)
        global_out = cls(**kwargs, name="global_blocks")(
            frame_out.reshape(b, s * t, c), *rope_global
        )
        global_out = global_out.reshape(b, s, t, c)
        if kept.shape[0]:
            layer = jnp.concatenate([frame_out, global_out], axis=-1)
            idx = jnp.maximum(slot, 0)
            current = jax.lax.dynamic_index_in_dim(kept, idx, 0, keepdims=False)
            kept = jax.lax.dynamic_update_index_in_dim(
                kept, jnp.where(slot >= 0, layer, current), idx, 0
            )
        return (global_out, kept), None


class Aggregator(nn.Module):
    """DINOv2 patch embed + conditioning + alternating attention. Param names follow ``aggregator.*``."""

    config: ESMConfig

    @nn.compact
    def __call__(
        self,
        images: jax.Array,
        *,
        depth_input: jax.Array | None = None,
        depth_frames: jax.Array | None = None,
        pose_encoding: jax.Array | None = None,
        camera_frames: jax.Array | None = None,
        keep_layers: Sequence[int] = (),
        dino_tokens: jax.Array | None = None,
        patch_tokens_only: bool = False,
    ):
        """Runs the aggregator.

        Args:
          images: (B, S, H, W, 3) ImageNet-normalised images.
          depth_input: (B, S, H, W, 2) [normalised depth, mask], or None.
          depth_frames: (B, S) bool, frames whose depth is used (with ``depth_input``).
          pose_encoding: (B, S, 9) normalised GT pose encodings, or None.
          camera_frames: (B, S) bool, frames whose camera token is replaced (with ``pose_encoding``).
          keep_layers: indices of the aggregated layers to return (static).
          dino_tokens: (B, S, P, C) DINOv2 patch tokens of ``images`` computed earlier (a policy's
            per-frame cache); the patch embed is skipped and ``images`` only gives the shapes.
          patch_tokens_only: return the (B, S, P, C) DINOv2 patch tokens and stop there.

        Returns:
          dict layer index → (B, S, T, 2C) float32, T = 1 + R + P (or the patch tokens).
        """
        cfg = self.config
        b, s, h, w, _ = images.shape
        c = cfg.embed_dim
        p = cfg.patch_size
        gh, gw = h // p, w // p
        dt, pdt = cfg.dtypes("trunk")

        if dino_tokens is None:
            patch_tokens = DinoPatchEmbed(cfg, name="patch_embed")(images.reshape(b * s, h, w, 3))
            patch_tokens = patch_tokens.reshape(b, s, gh * gw, c)
            if patch_tokens_only:
                return patch_tokens
        else:
            if tuple(dino_tokens.shape) != (b, s, gh * gw, c):
                raise ValueError(
                    f"dino_tokens: expected (B, S, P, C) = {(b, s, gh * gw, c)} for images "
                    f"{tuple(images.shape)}, got {tuple(dino_tokens.shape)}"
                )
            patch_tokens = dino_tokens.astype(jnp.float32)
        self.sow("intermediates", "dino_patch_tokens", patch_tokens)

        # Depth conditioning: depth token on depth frames, learned placeholder on every other frame.
        placeholder = self.param("depth_placeholder", nn.initializers.zeros, (1, 1, c), pdt).astype(
            jnp.float32
        )
        if depth_input is not None:
            depth_tokens = (
                PatchEmbed(c, p, dt, pdt, name="depth_patch_embed")(
                    depth_input.reshape(b * s, h, w, 2)
                )
                .astype(jnp.float32)
                .reshape(b, s, gh * gw, c)
            )
            self.sow("intermediates", "depth_tokens", depth_tokens)
            added = jnp.where(depth_frames[:, :, None, None], depth_tokens, placeholder[None])
        else:
            added = jnp.broadcast_to(placeholder[None], (b, s, gh * gw, c))
        patch_tokens = patch_tokens + added

        small = nn.initializers.normal(1e-6)
        camera_token = self.param("camera_token", small, (1, 2, 1, c), pdt).astype(jnp.float32)
        register_token = self.param(
            "register_token", small, (1, 2, cfg.num_register_tokens, c), pdt
        ).astype(jnp.float32)
        camera = expand_first_frame_tokens(camera_token, b, s)
        if pose_encoding is not None:
            gt = dense(c, jnp.float32, pdt, "pose_embedding")(pose_encoding.astype(jnp.float32))
            self.sow("intermediates", "camera_token_gt", gt)
            camera = jnp.where(camera_frames[:, :, None, None], gt[:, :, None, :], camera)
        registers = expand_first_frame_tokens(register_token, b, s)
        tokens = jnp.concatenate([camera, registers, patch_tokens], axis=2)
        self.sow("intermediates", "block0_input", tokens)
        t = tokens.shape[2]

        pos = rope_positions(gh, gw, cfg.num_special_tokens)
        cos, sin = rope_tables(pos, c // cfg.num_heads, cfg.rope_freq)
        rope_frame = (jnp.asarray(cos), jnp.asarray(sin))
        # Global attention: every frame reuses the same grid (no temporal position).
        rope_global = (jnp.asarray(np.tile(cos, (s, 1))), jnp.asarray(np.tile(sin, (s, 1))))

        keep = sorted(set(int(i) for i in keep_layers))
        bad = [i for i in keep if not 0 <= i < cfg.depth]
        if bad:
            raise ValueError(f"keep_layers {bad} out of range for depth {cfg.depth}")
        slots = np.full((cfg.depth,), -1, np.int32)
        for j, i in enumerate(keep):
            slots[i] = j
        kept = jnp.zeros((len(keep), b, s, t, 2 * c), jnp.float32)

        scanned = nn.scan(
            AlternatingLayer,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(0, nn.broadcast, nn.broadcast),
            length=cfg.depth,
            unroll=min(max(int(cfg.scan_unroll), 1), cfg.depth),
        )
        (_, kept), _ = scanned(cfg, name="aa_layers")(
            (tokens, kept), jnp.asarray(slots), rope_frame, rope_global
        )
        return {i: kept[j] for j, i in enumerate(keep)}
