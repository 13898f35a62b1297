"""Experiment sizes: what ``--size`` changes in the base config before any arm's overrides.

- ``tiny``: the base config as it is (configs/demo.py: 56² images, a few hundred thousand
  parameters per model; the 2-core CPU size).
- ``small``: one GPU: the ``small`` model size of falcon_jax.models.sizes (112² images, Kosmos-2
  and ESM towers of 384 / 256 width, ≈ 30 M parameters in all; the base config's vocabulary and
  chunk), more demonstrations and more steps. Not tuned yet: the first GPU runs will set them.

A size touches every field that must agree (the VLM's and the ESM's image size, the head's widths,
the data's image size, the collection's and the evaluation's resolution), so arms never do.
"""

from __future__ import annotations

from collections.abc import Callable

import ml_collections

from falcon_jax.models.sizes import model_configs
from falcon_jax.recipe.configs_lib import model_config_from, model_section


def _tiny(config: ml_collections.ConfigDict) -> None:
    del config  # the base config is the tiny size


def _small(config: ml_collections.ConfigDict) -> None:
    old = model_config_from(config)
    vlm, esm, head = model_configs(
        "small", vlm=dict(vocab_size=old.vlm.text.vocab_size), head=dict(chunk=old.head.chunk)
    )
    config.model = model_section(vlm, esm, head, esm_depth=old.esm_depth, esm_camera=old.esm_camera)
    if "prepare" in config:
        config.prepare.resolution = vlm.image_size
        config.prepare.episodes = 4 * int(config.prepare.episodes)
    if "eval" in config:
        config.eval.resolution = vlm.image_size
    for stage in config.stages.values():
        stage.steps = 4 * int(stage.steps)


SIZES: dict[str, Callable[[ml_collections.ConfigDict], None]] = {"tiny": _tiny, "small": _small}


def apply_size(config: ml_collections.ConfigDict, size: str) -> ml_collections.ConfigDict:
    """``config`` (modified in place and returned) at ``size``."""
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r}; sizes: {list(SIZES)}")
    SIZES[size](config)
    return config
