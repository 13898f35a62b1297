"""Named model sizes below the official one: one row per size and family, from which the family
configs follow (:func:`model_configs`).

Sizes:

- ``fixture``: the sizes of the official golden fixtures and the converter tests (each family's
  ``tiny()`` constructor: ``ESMConfig.tiny()``, ``Kosmos2Config.tiny()``, ``HeadConfig.tiny()``).
- ``micro``: the smallest FALCON that still has every part (one layer per stack; the model,
  policy and evaluation tests).
- ``tiny``: configs/tiny.py (the fixture-size VLM with a narrower ESM and head; training tests).
- ``demo``: configs/demo.py, the experiments' ``tiny`` size (56² images, a 2-core CPU).
- ``small``: the experiments' ``small`` size (one GPU, 112² images, ≈ 30 M parameters); it keeps
  the base config's vocabulary and chunk (falcon_jax/experiments/sizes.py).

What follows from other numbers is not written in the rows: both Kosmos-2 towers share the width,
depth, heads and MLP width (text ``ffn_dim`` = vision ``mlp_dim``) and text dropout = attention
dropout; the DINOv2 patch embed and the camera head have the aggregator's heads; the head reads
the VLM's width (``feature_dim``) and the ESM's token width (``spatial_dim`` = 2 x ESM width).
Every other field is the family config's default (patch size 14, mlp ratios, ...).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from falcon_jax.models.esm.config import ESMConfig
from falcon_jax.models.head.config import HeadConfig
from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig


def _split(size: Any, fields: Mapping[str, Any]) -> tuple[Any, dict]:
    """``size`` with the given size fields replaced, and the remaining (config) fields."""
    own = {f.name for f in dataclasses.fields(size)}
    resized = dataclasses.replace(size, **{k: v for k, v in fields.items() if k in own})
    return resized, {k: v for k, v in fields.items() if k not in own}


@dataclasses.dataclass(frozen=True)
class VLMSize:
    """Kosmos-2 at one size (both towers alike).

    Attributes:
      width, layers, heads, mlp_dim: of the CLIP tower and the text decoder alike.
      image_size: the VLM's input side (pixels; a multiple of the 14-pixel patch).
      vocab_size: the text decoder's token embedding rows.
      latent_query_num: image tokens per image (the connector's latent queries).
      max_position_embeddings: HF bookkeeping of the text decoder (positions are computed).
      dropout: the text decoder's residual and attention dropout at train time.
    """

    width: int
    layers: int
    heads: int
    mlp_dim: int
    image_size: int
    vocab_size: int
    latent_query_num: int
    max_position_embeddings: int
    dropout: float

    def config(self, **fields) -> Kosmos2Config:
        """The Kosmos2Config; ``fields``: this size's fields to change, then Kosmos2Config's own
        (``dtype``, ``remat``, ...)."""
        s, options = _split(self, fields)
        tower = dict(width=s.width, layers=s.layers, heads=s.heads)
        vision = Kosmos2VisionConfig(**tower, mlp_dim=s.mlp_dim, image_size=s.image_size)
        text_only = dict(vocab_size=s.vocab_size, max_position_embeddings=s.max_position_embeddings)
        text = Kosmos2TextConfig(
            **tower, **text_only, ffn_dim=s.mlp_dim, dropout=s.dropout, attention_dropout=s.dropout
        )
        towers = dict(vision=vision, text=text, latent_query_num=s.latent_query_num)
        return Kosmos2Config(**{**towers, **options})


@dataclasses.dataclass(frozen=True)
class ESMSize:
    """The ESM at one size (ESMConfig's field names; DINOv2 and camera heads = ``num_heads``)."""

    img_size: int
    embed_dim: int
    depth: int
    num_heads: int
    dino_depth: int
    camera_trunk_depth: int
    dpt_features: int
    dpt_out_channels: tuple[int, int, int, int]
    dpt_layers: tuple[int, int, int, int]

    def config(self, **fields) -> ESMConfig:
        """The ESMConfig; ``fields``: this size's fields to change (the DINOv2 and camera heads
        follow ``num_heads``), then ESMConfig's others (``dino_num_heads``, ``dtype``, ...)."""
        s, options = _split(self, fields)
        heads = dict(dino_num_heads=s.num_heads, camera_num_heads=s.num_heads)
        return ESMConfig(**{**dataclasses.asdict(s), **heads, **options})


@dataclasses.dataclass(frozen=True)
class HeadSize:
    """The action head at one size (HeadConfig's field names; its input widths follow the VLM
    and the ESM)."""

    chunk: int
    hidden_size: int
    adapter_widths: tuple[int, int]
    mlp_head_widths: tuple[int, int, int]
    cross_attention_heads: int
    vlm_tokens: int

    def config(self, *, feature_dim: int, spatial_dim: int, **fields) -> HeadConfig:
        """The HeadConfig reading a ``feature_dim``-wide action feature and ``spatial_dim``-wide
        spatial tokens; ``fields``: any HeadConfig field (``predictor``, ``fusion``, ...)."""
        widths = dict(feature_dim=feature_dim, spatial_dim=spatial_dim)
        return HeadConfig(**{**dataclasses.asdict(self), **widths, **fields})


# One row per size; columns aligned so that the sizes read side by side.
VLM_SIZES = {
    "fixture": VLMSize(width=32,  layers=2, heads=4, mlp_dim=64,   image_size=28,  vocab_size=1200, latent_query_num=4,  max_position_embeddings=512,  dropout=0.1),
    "micro":   VLMSize(width=16,  layers=1, heads=2, mlp_dim=32,   image_size=28,  vocab_size=64,   latent_query_num=2,  max_position_embeddings=2048, dropout=0.0),
    "demo":    VLMSize(width=64,  layers=2, heads=4, mlp_dim=128,  image_size=56,  vocab_size=256,  latent_query_num=8,  max_position_embeddings=256,  dropout=0.0),
    "small":   VLMSize(width=384, layers=4, heads=6, mlp_dim=1536, image_size=112, vocab_size=256,  latent_query_num=16, max_position_embeddings=256,  dropout=0.0),
}  # fmt: skip
VLM_SIZES["tiny"] = VLM_SIZES["fixture"]  # configs/tiny.py trains the fixture-size Kosmos-2
ESM_SIZES = {
    "fixture": ESMSize(img_size=70,  embed_dim=64,  depth=2, num_heads=4, dino_depth=2, camera_trunk_depth=2, dpt_features=16, dpt_out_channels=(16, 32, 64, 64), dpt_layers=(0, 0, 1, 1)),
    "micro":   ESMSize(img_size=70,  embed_dim=16,  depth=1, num_heads=2, dino_depth=1, camera_trunk_depth=1, dpt_features=8,  dpt_out_channels=(8, 8, 8, 8),     dpt_layers=(0, 0, 0, 0)),
    "tiny":    ESMSize(img_size=70,  embed_dim=32,  depth=2, num_heads=2, dino_depth=1, camera_trunk_depth=1, dpt_features=8,  dpt_out_channels=(8, 8, 16, 16),   dpt_layers=(0, 0, 1, 1)),
    "demo":    ESMSize(img_size=56,  embed_dim=48,  depth=2, num_heads=4, dino_depth=2, camera_trunk_depth=1, dpt_features=16, dpt_out_channels=(16, 16, 32, 32), dpt_layers=(0, 0, 1, 1)),
    "small":   ESMSize(img_size=112, embed_dim=256, depth=6, num_heads=4, dino_depth=4, camera_trunk_depth=2, dpt_features=32, dpt_out_channels=(32, 32, 64, 64), dpt_layers=(1, 2, 3, 5)),
}  # fmt: skip
HEAD_SIZES = {
    "fixture": HeadSize(chunk=3, hidden_size=24,  adapter_widths=(40, 48),   mlp_head_widths=(64, 48, 32),    cross_attention_heads=4, vlm_tokens=4),
    "micro":   HeadSize(chunk=2, hidden_size=8,   adapter_widths=(8, 8),     mlp_head_widths=(8, 8, 8),       cross_attention_heads=2, vlm_tokens=2),
    "tiny":    HeadSize(chunk=3, hidden_size=16,  adapter_widths=(16, 16),   mlp_head_widths=(16, 16, 16),    cross_attention_heads=4, vlm_tokens=4),
    "demo":    HeadSize(chunk=4, hidden_size=64,  adapter_widths=(64, 64),   mlp_head_widths=(128, 64, 64),   cross_attention_heads=4, vlm_tokens=4),
    "small":   HeadSize(chunk=4, hidden_size=256, adapter_widths=(256, 384), mlp_head_widths=(256, 128, 128), cross_attention_heads=4, vlm_tokens=4),
}  # fmt: skip
SIZES = tuple(ESM_SIZES)  # every table has a row for each (tests/test_model_sizes.py)


def model_configs(
    size: str,
    *,
    vlm: Mapping[str, Any] | None = None,
    esm: Mapping[str, Any] | None = None,
    head: Mapping[str, Any] | None = None,
) -> tuple[Kosmos2Config, ESMConfig, HeadConfig]:
    """The (Kosmos2Config, ESMConfig, HeadConfig) of ``size``, the head reading the VLM's width
    and the ESM's token width.

    Args:
      vlm / esm / head: fields to change, passed to :meth:`VLMSize.config` /
        :meth:`ESMSize.config` / :meth:`HeadSize.config` (a size's own fields or the config's).

    Raises:
      ValueError: an unknown size, naming the sizes.
    """
    if size not in SIZES:
        raise ValueError(f"unknown model size {size!r}; sizes: {list(SIZES)}")
    vlm_config = VLM_SIZES[size].config(**(vlm or {}))
    esm_config = ESM_SIZES[size].config(**(esm or {}))
    widths = dict(feature_dim=vlm_config.embed_dim, spatial_dim=esm_config.token_dim)
    head_config = HEAD_SIZES[size].config(**{**widths, **(head or {})})
    return vlm_config, esm_config, head_config
