"""DINOv2-with-registers ViT used by the ESM as its per-frame patch embed."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.esm.config import DINO_LAYER_NORM_EPS, ESMConfig
from falcon_jax.models.esm.layers import PatchMatmul, block_kwargs, block_stack, layer_norm


class PatchConv(PatchMatmul):
    """Non-overlapping p×p patchify convolution as one matmul (official ``PatchEmbed.proj``).

    ``kernel`` has the Flax conv layout (p, p, C_in, C_out), so a PyTorch Conv2d weight converts
    with the usual transpose.
    """

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (N, H, W, C_in) → (N, H/p, W/p, features)."""
        n, h, w, c = x.shape
        p = self.patch_size
        kernel, bias = self.kernel_and_bias(c)
        patches = x.reshape(n, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
        patches = patches.reshape(n, h // p, w // p, p * p * c)
        y = jnp.dot(
            patches.astype(self.dtype), kernel.reshape(p * p * c, self.features).astype(self.dtype)
        )
        return y + bias.astype(self.dtype)


class PatchEmbed(PatchMatmul):
    """:class:`PatchConv` (same fields) under the official sub-module name (``<name>.proj``)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return PatchConv(self.features, self.patch_size, self.dtype, self.param_dtype, name="proj")(
            x
        )


def interpolate_pos_embed(pos_embed: jax.Array, grid: int, out_hw: tuple[int, int]) -> jax.Array:
    """Resizes a (1, 1 + grid², C) pos-embed to (1, 1 + h·w, C) for an h × w patch grid.

    Bicubic with antialiasing (Keys a = −0.5 kernel widened by the downscale factor), as
    ``F.interpolate(..., size=(h, w), mode="bicubic", antialias=True)`` with DINOv2's
    ``interpolate_offset=0``; computed in float32. The CLS row is kept as is.
    """
    h, w = out_hw
    if (h, w) == (grid, grid):
        return pos_embed
    cls_pos = pos_embed[:, :1].astype(jnp.float32)
    patch_pos = pos_embed[:, 1:].astype(jnp.float32).reshape(1, grid, grid, -1)
    patch_pos = jax.image.resize(
        patch_pos, (1, h, w, patch_pos.shape[-1]), method="bicubic", antialias=True
    )
    out = jnp.concatenate([cls_pos, patch_pos.reshape(1, h * w, -1)], axis=1)
    return out.astype(pos_embed.dtype)


class DinoPatchEmbed(nn.Module):
    """DINOv2 ViT with registers; returns the normalised patch tokens (``x_norm_patchtokens``).

    Token order inside: [CLS, registers, patches]. The pos-embed is added to CLS and patches before
    the registers are inserted (registers get none). LayerNorm eps 1e-6, LayerScale, no QK-norm,
    no RoPE. Param names follow the official ``aggregator.patch_embed.*``.
    """

    config: ESMConfig

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        """images: (N, H, W, 3) ImageNet-normalised → patch tokens (N, H/p · W/p, C) float32."""
        cfg = self.config
        c = cfg.embed_dim
        dt, pdt = cfg.dtypes("trunk")
        x = PatchEmbed(c, cfg.patch_size, dt, pdt, name="patch_embed")(images).astype(jnp.float32)
        n, h, w, _ = x.shape
        x = x.reshape(n, h * w, c)
        grid = cfg.pos_embed_grid
        small = nn.initializers.normal(1e-6)
        cls_token = self.param("cls_token", small, (1, 1, c), pdt)
        pos_embed = self.param(
            "pos_embed", nn.initializers.truncated_normal(0.02), (1, 1 + grid * grid, c), pdt
        )
        register_tokens = self.param(
            "register_tokens", small, (1, cfg.dino_num_register_tokens, c), pdt
        )
        pos = interpolate_pos_embed(pos_embed, grid, (h, w)).astype(jnp.float32)
        self.sow("intermediates", "dino_pos_embed_interp", pos)
        x = (
            jnp.concatenate([jnp.broadcast_to(cls_token.astype(jnp.float32), (n, 1, c)), x], axis=1)
            + pos
        )
        regs = jnp.broadcast_to(
            register_tokens.astype(jnp.float32), (n, cfg.dino_num_register_tokens, c)
        )
        x = jnp.concatenate([x[:, :1], regs, x[:, 1:]], axis=1)
        dino = block_kwargs(
            cfg,
            cfg.dino_num_heads,
            cfg.dino_mlp_ratio,
            cfg.dino_init_values,
            eps=DINO_LAYER_NORM_EPS,
            dtype=dt,
        )
        x = block_stack(cfg, cfg.dino_depth, dino, name="blocks")(x)
        x = layer_norm(DINO_LAYER_NORM_EPS, "norm", pdt)(x)
        return x[:, 1 + cfg.dino_num_register_tokens :]
