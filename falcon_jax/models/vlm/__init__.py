"""Kosmos-2 VLM: CLIP vision tower, image-to-text connector, text decoder, FALCON sequence, tokenizers.

See docs/vlm.md. The converter from HF weights lives in ``falcon_jax.convert.kosmos2``.
"""

from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig
from falcon_jax.models.vlm.fuse import fuse_qkv_params
from falcon_jax.models.vlm.kosmos2 import (
    Kosmos2,
    init_kosmos2_params,
    kosmos2_param_count,
    kosmos2_param_shapes,
    place_image_embeds,
    position_ids_from_input_ids,
)
from falcon_jax.models.vlm.preprocess import clip_normalize
from falcon_jax.models.vlm.sequence import build_falcon_sequence, gather_positions
from falcon_jax.models.vlm.tokenizer import (
    Kosmos2Tokenizer,
    Tokenizer,
    WordTokenizer,
    falcon_prompt,
    tokenize_instructions,
    tokenizer_from_dict,
)

__all__ = [
    "Kosmos2",
    "Kosmos2Config",
    "Kosmos2TextConfig",
    "Kosmos2VisionConfig",
    "Kosmos2Tokenizer",
    "Tokenizer",
    "WordTokenizer",
    "build_falcon_sequence",
    "clip_normalize",
    "falcon_prompt",
    "fuse_qkv_params",
    "gather_positions",
    "init_kosmos2_params",
    "kosmos2_param_count",
    "kosmos2_param_shapes",
    "place_image_embeds",
    "position_ids_from_input_ids",
    "tokenize_instructions",
    "tokenizer_from_dict",
]
