"""The named model sizes (falcon_jax.models.sizes): what follows from a row, how fields override."""

import pytest

from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.sizes import ESM_SIZES, HEAD_SIZES, SIZES, VLM_SIZES, model_configs
from falcon_jax.models.vlm import Kosmos2Config


def test_every_table_has_every_size():
    assert SIZES == ("fixture", "micro", "tiny", "demo", "small")
    for table in (VLM_SIZES, ESM_SIZES, HEAD_SIZES):
        assert sorted(table) == sorted(SIZES)


def test_demo_size_by_hand():
    vlm, esm, head = model_configs("demo")
    vision = vlm.vision
    assert (vision.width, vision.layers, vision.heads, vision.mlp_dim) == (64, 2, 4, 128)
    # the text decoder is the vision tower's twin; text dropout = attention dropout
    assert (vlm.text.width, vlm.text.layers, vlm.text.heads, vlm.text.ffn_dim) == (64, 2, 4, 128)
    assert (vlm.text.dropout, vlm.text.attention_dropout, vlm.text.activation_dropout) == (0, 0, 0)
    assert (vlm.image_size, vlm.vision.patch_size, vlm.text.vocab_size) == (56, 14, 256)
    assert (vlm.latent_query_num, vlm.text.max_position_embeddings) == (8, 256)
    assert (esm.img_size, esm.embed_dim, esm.token_dim, esm.depth) == (56, 48, 96, 2)
    assert (esm.num_heads, esm.dino_num_heads, esm.camera_num_heads) == (4, 4, 4)
    assert (esm.dpt_out_channels, esm.dpt_layers) == ((16, 16, 32, 32), (0, 0, 1, 1))
    # the head reads the VLM's width and the ESM's token width (2 x 48)
    assert (head.feature_dim, head.spatial_dim, head.chunk, head.hidden_size) == (64, 96, 4, 64)
    assert (head.adapter_widths, head.mlp_head_widths) == ((64, 64), (128, 64, 64))


def test_family_tiny_constructors_are_the_fixture_row():
    vlm, esm, head = model_configs("fixture")
    assert Kosmos2Config.tiny() == vlm
    assert ESMConfig.tiny() == esm
    assert HeadConfig.tiny() == head
    # the fixture head reads the fixture VLM (32) and ESM tokens (2 x 64)
    assert (head.feature_dim, head.spatial_dim) == (32, 128)
    # the text decoder keeps HF's dropout at this size
    assert (vlm.text.dropout, vlm.text.attention_dropout) == (0.1, 0.1)
    assert model_configs("tiny")[0] == vlm


def test_size_fields_resize_and_what_follows_follows():
    vlm, esm, head = model_configs("micro", vlm=dict(width=24, heads=3), esm=dict(num_heads=4))
    assert (vlm.vision.width, vlm.text.width, vlm.vision.heads, vlm.text.heads) == (24, 24, 3, 3)
    assert (esm.dino_num_heads, esm.camera_num_heads) == (4, 4)
    assert (head.feature_dim, head.spatial_dim) == (24, 32)
    # a config field is set as given, over what follows from the size
    esm = ESM_SIZES["micro"].config(num_heads=4, camera_num_heads=2, dtype="bfloat16")
    assert (esm.dino_num_heads, esm.camera_num_heads, esm.dtype) == (4, 2, "bfloat16")
    vlm = VLM_SIZES["micro"].config(remat=True, latent_query_num=3)
    assert (vlm.remat, vlm.latent_query_num) == (True, 3)
    head = model_configs("micro", head=dict(feature_dim=8, predictor="lstm", window=2))[2]
    assert (head.feature_dim, head.spatial_dim, head.predictor) == (8, 32, "lstm")


def test_unknown_size_names_the_sizes():
    with pytest.raises(ValueError, match=r"unknown model size 'huge'; sizes: \['fixture', 'micro'"):
        model_configs("huge")
    with pytest.raises(TypeError, match="width_"):
        VLM_SIZES["micro"].config(width_=3)
