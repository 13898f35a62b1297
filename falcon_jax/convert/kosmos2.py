"""Hugging Face ``Kosmos2ForConditionalGeneration`` weights -> the falcon_jax ``Kosmos2`` tree.

The mapping is a declarative plan (one entry per falcon_jax leaf: the HF key(s), the HF shape and a
layout transform), executed through :class:`falcon_jax.convert.common.StateDict`, so every HF key
must be consumed and every shape must match, and the result is checked with
:func:`check_tree_shapes` against ``jax.eval_shape`` of the module. The same plan runs on
shape-only inputs (``jax.ShapeDtypeStruct`` or torch ``meta`` tensors), which lets the full-size key
list be verified without allocating 6.7 GB.

Key facts (HF ``modeling_kosmos2.py``): per-layer q/k/v/out projections (no fused qkv), CLIP's
``pre_layrnorm`` typo (here ``pre_layernorm``), ``text_model.lm_head.weight`` tied to the token
embeddings (verified equal when present, never stored twice), non-persistent buffers
(``embed_positions.weights``, ``embeddings.position_ids``) tolerated if an old export has them.

Public parity API: :func:`load_kosmos2` -> :class:`OfficialKosmos2`.
"""

from __future__ import annotations

import dataclasses
import glob
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.convert.common import (
    ConversionError,
    ConversionReport,
    StateDict,
    check_tree_shapes,
    conv2d_kernel,
    count_params,
    load_tensors,
    to_numpy,
    unflatten_tree,
)
from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.kosmos2 import Kosmos2, kosmos2_param_shapes

FALCON_PREFIX = "model.backbone."
LM_HEAD_KEY = "text_model.lm_head.weight"
EMBED_KEY = "text_model.model.embed_tokens.weight"
# Buffers that are non-persistent in HF (recomputed at load time) but may appear in old exports.
ALLOWED_UNUSED = (
    r"text_model\.model\.embed_positions\.weights",
    r"vision_model\.model\.embeddings\.position_ids",
)


@dataclasses.dataclass(frozen=True)
class _Leaf:
    """One falcon_jax parameter: where it comes from and how its layout changes.

    Attributes:
      path: '/'-joined falcon_jax path under ``params``.
      keys: HF keys (one per layer for a scanned leaf, stacked on a new leading axis).
      hf_shape: expected PyTorch shape of each key.
      layout: "same", "linear" (``[out, in]`` -> ``[in, out]``) or "conv" (``[O, I, kh, kw]`` ->
        ``[kh, kw, I, O]``).
      stacked: True for scanned layers.
    """

    path: str
    keys: tuple
    hf_shape: tuple
    layout: str = "same"
    stacked: bool = False

    @property
    def out_shape(self) -> tuple:
        s = self.hf_shape
        if self.layout == "linear":
            s = (s[1], s[0])
        elif self.layout == "conv":
            s = (s[2], s[3], s[1], s[0])
        return ((len(self.keys),) + s) if self.stacked else s


def _relayout(x: np.ndarray, layout: str) -> np.ndarray:
    if layout == "linear":
        return x.T
    if layout == "conv":
        return conv2d_kernel(x)
    return x


def _plan(config: Kosmos2Config) -> list:
    v, t = config.vision, config.text
    plan: list = []

    def single(path, key, shape, layout="same"):
        plan.append(_Leaf(path, (key,), tuple(shape), layout))

    def layered(path, key_fmt, n, shape, layout="same"):
        plan.append(
            _Leaf(path, tuple(key_fmt.format(i=i) for i in range(n)), tuple(shape), layout, True)
        )

    def dense(path, key, d_in, d_out, n=None):
        if n is None:
            single(f"{path}/kernel", f"{key}.weight", (d_out, d_in), "linear")
            single(f"{path}/bias", f"{key}.bias", (d_out,))
        else:
            layered(f"{path}/kernel", f"{key}.weight", n, (d_out, d_in), "linear")
            layered(f"{path}/bias", f"{key}.bias", n, (d_out,))

    def norm(path, key, dim, n=None):
        if n is None:
            single(f"{path}/scale", f"{key}.weight", (dim,))
            single(f"{path}/bias", f"{key}.bias", (dim,))
        else:
            layered(f"{path}/scale", f"{key}.weight", n, (dim,))
            layered(f"{path}/bias", f"{key}.bias", n, (dim,))

    def attention(path, key, width, n=None):
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            dense(f"{path}/{proj}", f"{key}.{proj}", width, width, n)

    # Vision tower.
    vm = "vision_model.model"
    single("vision_model/class_embedding", f"{vm}.embeddings.class_embedding", (v.width,))
    single(
        "vision_model/patch_embedding/kernel",
        f"{vm}.embeddings.patch_embedding.weight",
        (v.width, v.num_channels, v.patch_size, v.patch_size),
        "conv",
    )
    single(
        "vision_model/position_embedding",
        f"{vm}.embeddings.position_embedding.weight",
        (v.num_positions, v.width),
    )
    norm("vision_model/pre_layernorm", f"{vm}.pre_layrnorm", v.width)
    vl = f"{vm}.encoder.layers.{{i}}"
    attention("vision_model/layers/self_attn", f"{vl}.self_attn", v.width, v.layers)
    norm("vision_model/layers/layer_norm1", f"{vl}.layer_norm1", v.width, v.layers)
    norm("vision_model/layers/layer_norm2", f"{vl}.layer_norm2", v.width, v.layers)
    dense("vision_model/layers/mlp/fc1", f"{vl}.mlp.fc1", v.width, v.mlp_dim, v.layers)
    dense("vision_model/layers/mlp/fc2", f"{vl}.mlp.fc2", v.mlp_dim, v.width, v.layers)
    norm("vision_model/post_layernorm", f"{vm}.post_layernorm", v.width)

    # Connector.
    dense("image_to_text_projection/dense", "image_to_text_projection.dense", v.width, t.width)
    single(
        "image_to_text_projection/latent_query",
        "image_to_text_projection.latent_query",
        (config.latent_query_num, t.width),
    )
    attention("image_to_text_projection/x_attn", "image_to_text_projection.x_attn", t.width)

    # Text decoder.
    tm = "text_model.model"
    single("text_model/embed_tokens/embedding", EMBED_KEY, (t.vocab_size, t.width))
    tl = f"{tm}.layers.{{i}}"
    attention("text_model/layers/self_attn", f"{tl}.self_attn", t.width, t.layers)
    norm(
        "text_model/layers/self_attn/inner_attn_ln",
        f"{tl}.self_attn.inner_attn_ln",
        t.width,
        t.layers,
    )
    norm("text_model/layers/self_attn_layer_norm", f"{tl}.self_attn_layer_norm", t.width, t.layers)
    dense("text_model/layers/ffn/fc1", f"{tl}.ffn.fc1", t.width, t.ffn_dim, t.layers)
    norm("text_model/layers/ffn/ffn_layernorm", f"{tl}.ffn.ffn_layernorm", t.ffn_dim, t.layers)
    dense("text_model/layers/ffn/fc2", f"{tl}.ffn.fc2", t.ffn_dim, t.width, t.layers)
    norm("text_model/layers/final_layer_norm", f"{tl}.final_layer_norm", t.width, t.layers)
    norm("text_model/layer_norm", f"{tm}.layer_norm", t.width)
    return plan


def hf_key_shapes(config: Kosmos2Config, *, include_lm_head: bool = True) -> dict:
    """Every HF key the converter reads, with its PyTorch shape (the HF ``state_dict()`` layout)."""
    out = {k: leaf.hf_shape for leaf in _plan(config) for k in leaf.keys}
    if include_lm_head:
        out[LM_HEAD_KEY] = (config.text.vocab_size, config.text.width)
    return out


def _is_shape_only(value: Any) -> bool:
    return isinstance(value, jax.ShapeDtypeStruct) or bool(getattr(value, "is_meta", False))


def _shape_only_view(value: Any) -> np.ndarray:
    # A zero-strided broadcast: has the right shape for every StateDict check, owns 4 bytes.
    return np.broadcast_to(np.zeros((), np.float32), tuple(int(s) for s in value.shape))


def read_hf_tensors(path: str | os.PathLike) -> dict:
    """Tensors of an HF checkpoint: one ``.safetensors`` / ``.bin`` / ``.pt`` file or a directory of
    (possibly sharded) ``*.safetensors`` files."""
    path = os.fspath(path)
    if os.path.isdir(path):
        files = sorted(glob.glob(os.path.join(path, "*.safetensors")))
        if not files:
            raise FileNotFoundError(f"{path}: no *.safetensors files in the directory")
        tensors: dict = {}
        for f in files:
            for k, val in load_tensors(f).items():
                if k in tensors:
                    raise ConversionError(f"{path}: key {k!r} appears in more than one shard")
                tensors[k] = val
        return tensors
    return load_tensors(path)


def convert_hf_state_dict(
    tensors: Mapping[str, Any] | str | os.PathLike,
    config: Kosmos2Config,
    *,
    prefix: str = "",
    source: str | None = None,
) -> tuple:
    """Converts HF Kosmos-2 tensors into the ``params`` tree of ``Kosmos2(config)``.

    Args:
      tensors: ``{key: array}`` (numpy, torch, jax; or all shape-only: ``jax.ShapeDtypeStruct`` /
        torch meta tensors), or a checkpoint path (see :func:`read_hf_tensors`).
      config: the architecture to convert into (e.g. ``Kosmos2Config.from_hf(hf_config)``).
      prefix: prepended to every HF key: ``""`` for an HF checkpoint, ``"model.backbone."``
        (:data:`FALCON_PREFIX`) for a FALCON / RoboVLMs state dict, whose other keys are left to the
        caller.
      source: name used in error messages (default: the path, or "state dict").

    Returns:
      ``(params, report)``: ``params`` a nested dict of float32 numpy arrays (of
      ``jax.ShapeDtypeStruct`` for shape-only input), ``report`` a :class:`ConversionReport`.

    Raises:
      ConversionError: a key is missing, unexpected (under ``prefix``) or mis-shaped, or the LM head
        is not tied to the token embeddings; the message names the key.
    """
    if isinstance(tensors, (str, os.PathLike)):
        source = source or os.fspath(tensors)
        tensors = read_hf_tensors(tensors)
    if not isinstance(tensors, Mapping):
        raise ConversionError(
            f"tensors: expected a mapping or a path, got {type(tensors).__name__}"
        )
    source = source or "state dict"
    flags = {_is_shape_only(val) for k, val in tensors.items() if k.startswith(prefix)}
    if len(flags) > 1:
        raise ConversionError(
            f"{source}: mixes shape-only and real tensors under prefix {prefix!r}"
        )
    shape_only = flags == {True}
    if shape_only:
        tensors = {
            k: (_shape_only_view(val) if k.startswith(prefix) else val)
            for k, val in tensors.items()
        }

    sd = StateDict(tensors, source=source, prefix=prefix)
    flat: dict = {}
    for leaf in _plan(config):
        parts = [_relayout(sd.take(k, leaf.hf_shape), leaf.layout) for k in leaf.keys]
        if shape_only:
            flat[leaf.path] = jax.ShapeDtypeStruct(leaf.out_shape, jnp.float32)
        else:
            value = np.stack(parts) if leaf.stacked else parts[0]
            flat[leaf.path] = np.ascontiguousarray(value, dtype=np.float32)

    if LM_HEAD_KEY in sd:
        embed_shape = (config.text.vocab_size, config.text.width)
        lm_head = sd.take(LM_HEAD_KEY, embed_shape)
        if not shape_only:
            embed = flat["text_model/embed_tokens/embedding"]
            if not np.array_equal(lm_head, embed):
                diff = float(np.max(np.abs(lm_head.astype(np.float32) - embed)))
                raise ConversionError(
                    f"{source}: {prefix + LM_HEAD_KEY!r} is not tied to {prefix + EMBED_KEY!r} "
                    f"(max abs difference {diff:g}); falcon_jax has one shared embedding"
                )

    params = unflatten_tree(flat)
    check_tree_shapes(
        params,
        kosmos2_param_shapes(config)["params"],
        what=f"{source}: converted Kosmos-2 parameters",
    )
    report = sd.finish(allow_unused=ALLOWED_UNUSED, num_params=count_params(params))
    return params, report


# ----------------------------------------------------------------------------- parity API


class OfficialKosmos2:
    """A converted Kosmos-2 called like HF's model; runs the real ``Kosmos2`` module, jitted.

    Attributes:
      config: the falcon_jax ``Kosmos2Config``.
      params: the converted parameter tree (jax arrays).
      report: the conversion report.
    """

    def __init__(
        self, params: Mapping, config: Kosmos2Config, report: ConversionReport | None = None
    ):
        self.config = config
        self.params = jax.tree.map(jnp.asarray, params)
        self.report = report
        self.module = Kosmos2(config)
        self._forward = jax.jit(lambda p, *args: self.module.apply({"params": p}, *args))

    def __call__(
        self, pixel_values, input_ids, attention_mask, image_embeds_position_mask
    ) -> np.ndarray:
        """HF ``hidden_states[-1]`` of ``Kosmos2ForConditionalGeneration``.

        Args:
          pixel_values: (B, 3, H, W) CLIP-normalised, channels-first (HF layout).
          input_ids: (B, L) int token ids.
          attention_mask: (B, L) {0, 1}.
          image_embeds_position_mask: (B, L) {0, 1}, ``num_image_tokens`` ones per row.

        Returns:
          (B, L, D) float32 numpy final hidden states.
        """
        v = self.config.vision
        pixels = to_numpy(pixel_values).astype(np.float32)
        if pixels.ndim != 4 or pixels.shape[1:] != (v.num_channels, v.image_size, v.image_size):
            raise ValueError(
                f"pixel_values: expected (B, {v.num_channels}, {v.image_size}, {v.image_size}) channels-first, "
                f"got {pixels.shape}"
            )
        ids = to_numpy(input_ids).astype(np.int32)
        mask = to_numpy(attention_mask).astype(bool)
        image_mask = to_numpy(image_embeds_position_mask).astype(bool)
        b = pixels.shape[0]
        for name, arr in (
            ("input_ids", ids),
            ("attention_mask", mask),
            ("image_embeds_position_mask", image_mask),
        ):
            if arr.ndim != 2 or arr.shape[0] != b or arr.shape != ids.shape:
                raise ValueError(
                    f"{name}: expected ({b}, L) matching input_ids {ids.shape}, got {arr.shape}"
                )
        counts = image_mask.sum(axis=1)
        if np.any(counts != self.config.num_image_tokens):
            raise ValueError(
                f"image_embeds_position_mask: every row must mark {self.config.num_image_tokens} image positions, "
                f"got {counts.tolist()}"
            )
        if ids.min() < 0 or ids.max() >= self.config.text.vocab_size:
            raise ValueError(
                f"input_ids: values must lie in [0, {self.config.text.vocab_size}), "
                f"got range [{ids.min()}, {ids.max()}]"
            )
        out = self._forward(self.params, np.transpose(pixels, (0, 2, 3, 1)), ids, mask, image_mask)
        return np.asarray(out)


def load_kosmos2(state_dict: Mapping[str, Any], hf_config: dict) -> OfficialKosmos2:
    """Parity entry point: HF ``Kosmos2ForConditionalGeneration`` state dict + ``config.to_dict()``.

    Keys may carry the FALCON prefix ``model.backbone.`` (detected when no plain HF key is present).
    """
    config = Kosmos2Config.from_hf(hf_config)
    prefix = (
        FALCON_PREFIX
        if (EMBED_KEY not in state_dict and FALCON_PREFIX + EMBED_KEY in state_dict)
        else ""
    )
    params, report = convert_hf_state_dict(state_dict, config, prefix=prefix)
    return OfficialKosmos2(params, config, report)
