"""DPT dense head (depth + confidence, or world points + confidence), channels-last.

Structure (official ``DPTHead``): for each of 4 selected layers the patch tokens go through one
shared LayerNorm, a 1×1 projection, a ×0.1 sin-cos UV pos-embed and a resize (ConvT ×4, ConvT ×2,
identity, 3×3 stride-2 conv), then a 3×3 ``layer{k}_rn``. RefineNet fusion from coarse to fine
(``refinenet4`` has no first residual unit), ``output_conv1``, an align-corners bilinear upsampling
to the image size, the pos-embed again, ``output_conv2`` (3×3 → ReLU → 1×1) and the activation.

Official quirks reproduced: the residual units add ``relu(x)``, not ``x`` (in-place ReLU);
align_corners=True bilinear resizes (written by hand: ``jax.image.resize`` has no such mode).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.models.esm.config import ESMConfig
from falcon_jax.models.esm.layers import PatchMatmul, layer_norm

# ----------------------------------------------------------------------------- fixed functions


def resize_bilinear_align_corners(x: jax.Array, out_hw: tuple[int, int]) -> jax.Array:
    """Bilinear resize of (N, H, W, C) with align_corners=True (corner pixels map onto corners).

    Source coordinate of output index i is i·(in − 1)/(out − 1); written as gathers and lerps so
    the result does not depend on the matmul precision.
    """

    def axis_weights(n_in: int, n_out: int):
        if n_out == 1 or n_in == 1:
            src = np.zeros((n_out,), np.float64)
        else:
            src = np.arange(n_out, dtype=np.float64) * ((n_in - 1) / (n_out - 1))
        i0 = np.clip(np.floor(src).astype(np.int32), 0, n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        frac = (src - i0).astype(np.float32)
        return i0, i1, frac

    h_out, w_out = out_hw
    _, h, w, _ = x.shape
    if (h, w) == (h_out, w_out):
        return x
    i0, i1, fy = axis_weights(h, h_out)
    fy = jnp.asarray(fy, x.dtype)[None, :, None, None]
    x = jnp.take(x, i0, axis=1) * (1 - fy) + jnp.take(x, i1, axis=1) * fy
    j0, j1, fx = axis_weights(w, w_out)
    fx = jnp.asarray(fx, x.dtype)[None, None, :, None]
    return jnp.take(x, j0, axis=2) * (1 - fx) + jnp.take(x, j1, axis=2) * fx


def uv_pos_embed(grid_h: int, grid_w: int, channels: int, aspect_ratio: float) -> np.ndarray:
    """(grid_h, grid_w, channels) sin-cos embedding of a UV grid normalised by the image diagonal.

    x spans ±ar/√(ar²+1)·(w−1)/w and y ±1/√(ar²+1)·(h−1)/h (ar = W/H of the image); the first half
    of the channels embeds x, the second y, each as [sin(p·ω), cos(p·ω)], ω_j = 100^(−j/(C/4)).
    Evaluated in float64 and rounded to float32 once, at trace time.
    """
    diag = (aspect_ratio**2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    xs = np.linspace(
        -span_x * (grid_w - 1) / grid_w, span_x * (grid_w - 1) / grid_w, grid_w, dtype=np.float32
    )
    ys = np.linspace(
        -span_y * (grid_h - 1) / grid_h, span_y * (grid_h - 1) / grid_h, grid_h, dtype=np.float32
    )

    def embed(pos, dim):
        omega = 1.0 / 100.0 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
        out = pos.astype(np.float64)[..., None] * omega
        return np.concatenate([np.sin(out), np.cos(out)], axis=-1)

    half = channels // 2
    ex = embed(np.broadcast_to(xs[None, :], (grid_h, grid_w)), half)
    ey = embed(np.broadcast_to(ys[:, None], (grid_h, grid_w)), half)
    return np.concatenate([ex, ey], axis=-1).astype(np.float32)


def inverse_log(x: jax.Array) -> jax.Array:
    """sign(x)·(exp|x| − 1), the point head's ``inv_log`` activation (exponent clamped, see safe_exp)."""
    return jnp.sign(x) * jnp.expm1(jnp.minimum(jnp.abs(x), MAX_EXPONENT))


# exp(80) ≈ 5.5e34 is still finite in float32. The official activations do not clamp; the clamp
# changes nothing for |x| < 80 (any trained model) but keeps an exploding early-training step from
# producing inf, whose gradient (inf · 0 through the losses' NaN guards) would be NaN.
MAX_EXPONENT = 80.0


def safe_exp(x: jax.Array) -> jax.Array:
    """exp(min(x, MAX_EXPONENT))."""
    return jnp.exp(jnp.minimum(x, MAX_EXPONENT))


# ----------------------------------------------------------------------------- layers


def conv(
    features: int,
    kernel: int,
    name: str,
    stride: int = 1,
    bias: bool = True,
    dtype: Any = jnp.float32,
    param_dtype: Any = jnp.float32,
) -> nn.Conv:
    """PyTorch-style Conv2d (padding (k−1)/2 on each side) in NHWC."""
    pad = (kernel - 1) // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=bias,
        dtype=dtype,
        param_dtype=param_dtype,
        name=name,
    )


class PatchConvTranspose(PatchMatmul):
    """ConvTranspose2d with kernel = stride = ``patch_size`` (no overlap): a per-pixel matmul +
    depth-to-space.

    ``out[n, s·i + a, s·j + b, o] = bias[o] + Σ_c x[n, i, j, c] · kernel[a, b, c, o]``; ``kernel`` is
    (s, s, C_in, C_out), i.e. the PyTorch weight [C_in, C_out, s, s] transposed by (2, 3, 0, 1).
    """

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n, h, w, c = x.shape
        s = self.patch_size
        kernel, bias = self.kernel_and_bias(c)
        y = jnp.einsum("nijc,abco->niajbo", x.astype(self.dtype), kernel.astype(self.dtype))
        return y.reshape(n, h * s, w * s, self.features) + bias.astype(self.dtype)


class ResidualConvUnit(nn.Module):
    """relu → conv3×3 → relu → conv3×3, plus relu(x) (the official in-place-ReLU skip)."""

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = jax.nn.relu(x)
        out = conv(self.features, 3, "conv1", dtype=self.dtype, param_dtype=self.param_dtype)(x)
        out = conv(self.features, 3, "conv2", dtype=self.dtype, param_dtype=self.param_dtype)(
            jax.nn.relu(out)
        )
        return out + x


class FusionBlock(nn.Module):
    """RefineNet fusion: RCU₂(x + RCU₁(skip)), align-corners upsample to ``out_hw``, 1×1 ``out_conv``."""

    features: int
    has_residual: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, skip=None, *, out_hw):
        if self.has_residual:
            x = x + ResidualConvUnit(
                self.features, self.dtype, self.param_dtype, name="resConfUnit1"
            )(skip)
        x = ResidualConvUnit(self.features, self.dtype, self.param_dtype, name="resConfUnit2")(x)
        x = resize_bilinear_align_corners(x, out_hw)
        return conv(self.features, 1, "out_conv", dtype=self.dtype, param_dtype=self.param_dtype)(x)


class DPTScratch(nn.Module):
    """The official ``scratch`` sub-module: layer{k}_rn, refinenet{k}, output_conv1, output_conv2."""

    features: int
    output_dim: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    def setup(self):
        f, dt, pdt = self.features, self.dtype, self.param_dtype
        self.layer1_rn = conv(f, 3, None, bias=False, dtype=dt, param_dtype=pdt)
        self.layer2_rn = conv(f, 3, None, bias=False, dtype=dt, param_dtype=pdt)
        self.layer3_rn = conv(f, 3, None, bias=False, dtype=dt, param_dtype=pdt)
        self.layer4_rn = conv(f, 3, None, bias=False, dtype=dt, param_dtype=pdt)
        self.refinenet1 = FusionBlock(f, True, dt, pdt)
        self.refinenet2 = FusionBlock(f, True, dt, pdt)
        self.refinenet3 = FusionBlock(f, True, dt, pdt)
        self.refinenet4 = FusionBlock(f, False, dt, pdt)
        self.output_conv1 = conv(f // 2, 3, None, dtype=dt, param_dtype=pdt)
        self.output_conv2_0 = conv(32, 3, None, dtype=dt, param_dtype=pdt)
        self.output_conv2_2 = conv(self.output_dim, 1, None, dtype=dt, param_dtype=pdt)

    def fuse(self, features: Sequence[jax.Array]) -> jax.Array:
        """4 maps, finest first → fused map at 2× the finest resolution, after ``output_conv1``."""
        l1 = self.layer1_rn(features[0])
        l2 = self.layer2_rn(features[1])
        l3 = self.layer3_rn(features[2])
        l4 = self.layer4_rn(features[3])
        out = self.refinenet4(l4, out_hw=l3.shape[1:3])
        out = self.refinenet3(out, l3, out_hw=l2.shape[1:3])
        out = self.refinenet2(out, l2, out_hw=l1.shape[1:3])
        out = self.refinenet1(out, l1, out_hw=(2 * l1.shape[1], 2 * l1.shape[2]))
        return self.output_conv1(out)

    def output(self, x: jax.Array) -> jax.Array:
        return self.output_conv2_2(jax.nn.relu(self.output_conv2_0(x)))

    def __call__(self, features):
        return self.output(self.fuse(features))


class DPTHead(nn.Module):
    """DPT head on 4 aggregated layers.

    Attributes:
      config: ESM config (features, out channels, patch size, dtypes).
      output_dim: 2 for depth (+ conf), 4 for world points (+ conf).
      activation: "exp" (depth) or "inv_log" (points); the confidence is always 1 + exp(c).
    """

    config: ESMConfig
    output_dim: int = 2
    activation: str = "exp"

    def setup(self):
        cfg = self.config
        dt, pdt = cfg.dtypes("head")
        oc = cfg.dpt_out_channels
        self.norm = layer_norm(1e-5, None, pdt)
        self.projects = [conv(c, 1, None, dtype=dt, param_dtype=pdt) for c in oc]
        self.resize_layers_0 = PatchConvTranspose(oc[0], 4, dt, pdt)
        self.resize_layers_1 = PatchConvTranspose(oc[1], 2, dt, pdt)
        self.resize_layers_3 = conv(oc[3], 3, None, stride=2, dtype=dt, param_dtype=pdt)
        self.scratch = DPTScratch(cfg.dpt_features, self.output_dim, dt, pdt)

    def __call__(self, layers: Sequence[jax.Array], image_hw: tuple[int, int]):
        """Dense prediction.

        Args:
          layers: 4 aggregated layers (B, S, T, 2C) (those of ``config.dpt_layers``).
          image_hw: (H, W) of the input images.

        Returns:
          (values (B, S, H, W, output_dim − 1), confidence (B, S, H, W)), float32.
        """
        cfg = self.config
        h, w = image_hw
        p = cfg.patch_size
        gh, gw = h // p, w // p
        b, s = layers[0].shape[:2]
        start = cfg.num_special_tokens
        ar = w / h
        feats = []
        for k, tokens in enumerate(layers):
            x = tokens[:, :, start:].reshape(b * s, gh, gw, tokens.shape[-1])
            x = self.norm(x.astype(jnp.float32))
            x = self.projects[k](x).astype(jnp.float32)
            x = x + 0.1 * jnp.asarray(uv_pos_embed(gh, gw, x.shape[-1], ar))
            if k == 0:
                x = self.resize_layers_0(x)
            elif k == 1:
                x = self.resize_layers_1(x)
            elif k == 3:
                x = self.resize_layers_3(x)
            feats.append(x.astype(jnp.float32))
        out = self.scratch.fuse(feats).astype(jnp.float32)
        out = resize_bilinear_align_corners(out, (h, w))
        out = out + 0.1 * jnp.asarray(uv_pos_embed(h, w, out.shape[-1], ar))
        out = self.scratch.output(out).astype(jnp.float32).reshape(b, s, h, w, self.output_dim)
        values, conf = out[..., :-1], out[..., -1]
        values = safe_exp(values) if self.activation == "exp" else inverse_log(values)
        return values, 1.0 + safe_exp(conf)
