"""Experiment sizes: what ``--size`` changes in the base config before any arm's overrides.

- ``tiny``: the base config as it is (configs/demo.py: 56² images, a few hundred thousand
  parameters per model; the 2-core CPU size).
- ``small``: one GPU: 112² images, Kosmos-2 and ESM towers of 384 / 256 width (≈ 30 M parameters
  in all), more demonstrations and more steps. Not tuned yet: the first GPU runs will set them.

A size touches every field that must agree (the VLM's and the ESM's image size, the head's widths,
the data's image size, the collection's and the evaluation's resolution), so arms never do.
"""

from __future__ import annotations

from collections.abc import Callable

import ml_collections

from falcon_jax.recipe.configs_lib import model_section

SMALL_RESOLUTION = 112


def _tiny(config: ml_collections.ConfigDict) -> None:
    del config  # the base config is the tiny size


def _small(config: ml_collections.ConfigDict) -> None:
    from falcon_jax.models.esm import ESMConfig
    from falcon_jax.models.head import HeadConfig
    from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig
    from falcon_jax.recipe.configs_lib import model_config_from

    r = SMALL_RESOLUTION
    old = model_config_from(config)
    vlm = Kosmos2Config(
        vision=Kosmos2VisionConfig(
            width=384, layers=4, heads=6, mlp_dim=1536, image_size=r, patch_size=14
        ),
        text=Kosmos2TextConfig(
            vocab_size=old.vlm.text.vocab_size,
            width=384,
            layers=4,
            heads=6,
            ffn_dim=1536,
            dropout=0.0,
            attention_dropout=0.0,
            max_position_embeddings=256,
        ),
        latent_query_num=16,
    )
    esm = ESMConfig.tiny(
        img_size=r,
        embed_dim=256,
        num_heads=4,
        depth=6,
        dino_depth=4,
        dino_num_heads=4,
        camera_trunk_depth=2,
        camera_num_heads=4,
        dpt_features=32,
        dpt_out_channels=(32, 32, 64, 64),
        dpt_layers=(1, 2, 3, 5),
    )
    head = HeadConfig.tiny(
        feature_dim=vlm.embed_dim,
        spatial_dim=esm.token_dim,
        chunk=old.head.chunk,
        hidden_size=256,
        adapter_widths=(256, 384),
        mlp_head_widths=(256, 128, 128),
    )
    config.model = model_section(vlm, esm, head, esm_depth=old.esm_depth, esm_camera=old.esm_camera)
    if "prepare" in config:
        config.prepare.resolution = r
        config.prepare.episodes = 4 * int(config.prepare.episodes)
    if "eval" in config:
        config.eval.resolution = r
    for stage in config.stages.values():
        stage.steps = 4 * int(stage.steps)


SIZES: dict[str, Callable[[ml_collections.ConfigDict], None]] = {"tiny": _tiny, "small": _small}


def apply_size(config: ml_collections.ConfigDict, size: str) -> ml_collections.ConfigDict:
    """``config`` (modified in place and returned) at ``size``."""
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r}; sizes: {list(SIZES)}")
    SIZES[size](config)
    return config
