"""Camera head: iterative refinement of a 9-d pose per frame from the last layer's camera token."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.esm.config import ESMConfig
from falcon_jax.models.esm.layers import Mlp, block_kwargs, block_stack, dense, layer_norm


def activate_pose(raw: jax.Array) -> jax.Array:
    """Official activations: translation and quaternion linear (not normalised), FoV ReLU."""
    return jnp.concatenate([raw[..., :7], jax.nn.relu(raw[..., 7:])], axis=-1)


class CameraHead(nn.Module):
    """VGGT camera head (adaLN-modulated trunk, ``camera_iterations`` refinement steps).

    Each iteration embeds the previous raw estimate (``empty_pose_tokens`` first; gradients stopped),
    turns it into (shift, scale, gate) with SiLU → Linear, modulates the affine-free LayerNorm of the
    normalised camera tokens x as ``gate·(LN(x)·(1 + scale) + shift) + x`` (x itself is never
    updated), runs the trunk across the S frames, and adds ``pose_branch(trunk_norm(·))``.
    """

    config: ESMConfig

    @nn.compact
    def __call__(self, camera_tokens: jax.Array) -> jax.Array:
        """camera_tokens: (B, S, 2C) (token 0 of the last layer) → (iterations, B, S, 9) activated."""
        cfg = self.config
        d = cfg.token_dim
        dt, pdt = cfg.dtypes("head")
        empty = self.param("empty_pose_tokens", nn.initializers.zeros, (1, 1, cfg.pose_dim), pdt)
        embed_pose = dense(d, dt, pdt, "embed_pose")
        modulation = dense(3 * d, dt, pdt, "poseLN_modulation")
        trunk_blocks = block_kwargs(
            cfg, cfg.camera_num_heads, cfg.camera_mlp_ratio, cfg.camera_init_values, dtype=dt
        )
        trunk = block_stack(cfg, cfg.camera_trunk_depth, trunk_blocks, name="trunk")
        trunk_norm = layer_norm(1e-5, "trunk_norm", pdt)
        pose_branch = Mlp(d // 2, cfg.pose_dim, dt, pdt, name="pose_branch")

        x = layer_norm(1e-5, "token_norm", pdt)(camera_tokens.astype(jnp.float32))
        normed = layer_norm(1e-6, "adaln_norm", pdt, affine=False)(x)
        b, s, _ = x.shape
        raw = None
        outputs = []
        for _ in range(cfg.camera_iterations):
            if raw is None:
                pose_in = jnp.broadcast_to(empty.astype(jnp.float32), (b, s, cfg.pose_dim))
            else:
                pose_in = jax.lax.stop_gradient(raw)
            mod = modulation(jax.nn.silu(embed_pose(pose_in))).astype(jnp.float32)
            shift, scale, gate = jnp.split(mod, 3, axis=-1)
            h = gate * (normed * (1.0 + scale) + shift) + x
            h = trunk(h)
            delta = pose_branch(trunk_norm(h)).astype(jnp.float32)
            raw = delta if raw is None else raw + delta
            outputs.append(activate_pose(raw))
        return jnp.stack(outputs, axis=0)
