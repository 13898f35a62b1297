"""HF Kosmos-2 -> falcon_jax converter: complete full-size key list, strictness, prefixes, files."""

import jax
import numpy as np
import pytest
import torch
import transformers
from test_kosmos2 import random_hf_model

from falcon_jax.convert.common import ConversionError, flatten_tree
from falcon_jax.convert.kosmos2 import (
    FALCON_PREFIX,
    LM_HEAD_KEY,
    convert_hf_state_dict,
    hf_key_shapes,
    load_kosmos2,
)
from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.kosmos2 import kosmos2_param_shapes

FULL_PARAMS = 1_664_485_376


@pytest.fixture(scope="module")
def full_meta_state_dict():
    """HF's full-size state dict on the meta device: real key names and shapes, no storage."""
    with torch.device("meta"):
        model = transformers.Kosmos2ForConditionalGeneration(transformers.Kosmos2Config())
    return dict(model.state_dict())


def test_full_size_hf_key_list_maps_completely(full_meta_state_dict):
    config = Kosmos2Config.full()
    assert hf_key_shapes(config) == {k: tuple(v.shape) for k, v in full_meta_state_dict.items()}
    params, report = convert_hf_state_dict(full_meta_state_dict, config)
    assert (report.num_source_keys, report.num_mapped_keys, report.allowed_unused) == (886, 886, [])
    assert report.num_params == FULL_PARAMS
    want = flatten_tree(kosmos2_param_shapes(config)["params"])
    got = flatten_tree(params)
    assert {k: v.shape for k, v in got.items()} == {k: v.shape for k, v in want.items()}
    assert got["text_model/layers/self_attn/q_proj/kernel"].shape == (24, 2048, 2048)
    assert got["vision_model/patch_embedding/kernel"].shape == (14, 14, 3, 1024)

    # Same key list as jax.ShapeDtypeStructs under the FALCON prefix, next to non-VLM keys.
    falcon = {
        FALCON_PREFIX + k: jax.ShapeDtypeStruct(v.shape, np.float32)
        for k, v in full_meta_state_dict.items()
    }
    falcon["model.action_token"] = jax.ShapeDtypeStruct((2048,), np.float32)
    _, report = convert_hf_state_dict(falcon, config, prefix=FALCON_PREFIX)
    assert report.num_params == FULL_PARAMS and report.num_source_keys == 886


def test_full_size_rejects_missing_extra_and_misshaped_keys(full_meta_state_dict):
    config = Kosmos2Config.full()
    missing = dict(full_meta_state_dict)
    del missing["text_model.model.layers.17.ffn.ffn_layernorm.bias"]
    with pytest.raises(
        ConversionError, match=r"missing key 'text_model.model.layers.17.ffn.ffn_layernorm.bias'"
    ):
        convert_hf_state_dict(missing, config)
    extra = dict(
        full_meta_state_dict,
        **{"text_model.model.layers.24.ffn.fc1.weight": torch.empty(8192, 2048, device="meta")},
    )
    with pytest.raises(
        ConversionError, match=r"unmapped keys: text_model.model.layers.24.ffn.fc1.weight"
    ):
        convert_hf_state_dict(extra, config)
    wrong = dict(
        full_meta_state_dict,
        **{"image_to_text_projection.latent_query": torch.empty(32, 2048, device="meta")},
    )
    with pytest.raises(
        ConversionError,
        match=r"'image_to_text_projection.latent_query' has shape \(32, 2048\), expected \(64, 2048\)",
    ):
        convert_hf_state_dict(wrong, config)
    mixed = dict(
        full_meta_state_dict,
        **{"vision_model.model.post_layernorm.bias": np.zeros(1024, np.float32)},
    )
    with pytest.raises(ConversionError, match="mixes shape-only and real tensors"):
        convert_hf_state_dict(mixed, config)


@pytest.fixture(scope="module")
def tiny_hf():
    config = Kosmos2Config.tiny()
    model = random_hf_model(config, seed=5)
    return (
        config,
        {k: v.detach().clone() for k, v in model.state_dict().items()},
        model.config.to_dict(),
    )


def _assert_same_params(a, b):
    fa, fb = flatten_tree(a), flatten_tree(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=k)


def test_tiny_conversion_layouts_and_strictness(tiny_hf):
    config, sd, _ = tiny_hf
    params, report = convert_hf_state_dict(sd, config)
    assert report.num_mapped_keys == report.num_source_keys == len(sd)
    np.testing.assert_array_equal(
        params["text_model"]["layers"]["ffn"]["fc1"]["kernel"][1],
        sd["text_model.model.layers.1.ffn.fc1.weight"].numpy().T,
    )
    np.testing.assert_array_equal(
        params["vision_model"]["patch_embedding"]["kernel"],
        sd["vision_model.model.embeddings.patch_embedding.weight"].numpy().transpose(2, 3, 1, 0),
    )
    np.testing.assert_array_equal(
        params["vision_model"]["pre_layernorm"]["scale"],
        sd["vision_model.model.pre_layrnorm.weight"].numpy(),
    )

    untied = dict(sd)
    untied[LM_HEAD_KEY] = sd[LM_HEAD_KEY] + 1e-3
    with pytest.raises(
        ConversionError,
        match=r"'text_model.lm_head.weight' is not tied to 'text_model.model.embed_tokens.weight'",
    ):
        convert_hf_state_dict(untied, config)
    no_head = {k: v for k, v in sd.items() if k != LM_HEAD_KEY}
    _assert_same_params(convert_hf_state_dict(no_head, config)[0], params)
    # Non-persistent buffers of old exports are tolerated and reported, anything else is not.
    with_buffer = dict(sd, **{"text_model.model.embed_positions.weights": torch.zeros(10, 32)})
    assert convert_hf_state_dict(with_buffer, config)[1].allowed_unused == [
        "text_model.model.embed_positions.weights"
    ]
    wrong_config = Kosmos2Config.tiny(latent_query_num=5)
    with pytest.raises(
        ConversionError,
        match=r"'image_to_text_projection.latent_query' has shape \(4, 32\), expected \(5, 32\)",
    ):
        convert_hf_state_dict(sd, wrong_config)


def test_falcon_prefix_and_checkpoint_files(tiny_hf, tmp_path):
    from safetensors.numpy import save_file

    config, sd, hf_config = tiny_hf
    params, _ = convert_hf_state_dict(sd, config)
    falcon_sd = {FALCON_PREFIX + k: v for k, v in sd.items()}
    falcon_sd["model.action_token"] = torch.zeros(32)
    falcon_sd["model.act_head.mlp.0.weight"] = torch.zeros(16, 32)
    _assert_same_params(convert_hf_state_dict(falcon_sd, config, prefix=FALCON_PREFIX)[0], params)
    _assert_same_params(load_kosmos2(falcon_sd, hf_config).params, params)

    # HF safetensors files store the tied head once (as the embeddings); sharded directories work too.
    arrays = {k: v.numpy() for k, v in sd.items() if k != LM_HEAD_KEY}
    save_file(arrays, str(tmp_path / "model.safetensors"))
    _assert_same_params(convert_hf_state_dict(tmp_path / "model.safetensors", config)[0], params)
    shard_dir = tmp_path / "sharded"
    shard_dir.mkdir()
    keys = sorted(arrays)
    save_file(
        {k: arrays[k] for k in keys[::2]}, str(shard_dir / "model-00001-of-00002.safetensors")
    )
    save_file(
        {k: arrays[k] for k in keys[1::2]}, str(shard_dir / "model-00002-of-00002.safetensors")
    )
    _assert_same_params(convert_hf_state_dict(shard_dir, config)[0], params)
    torch.save(sd, tmp_path / "pytorch_model.bin")
    _assert_same_params(convert_hf_state_dict(tmp_path / "pytorch_model.bin", config)[0], params)
    with pytest.raises(
        ConversionError,
        match=r"model.safetensors: missing key 'vision_model.model.post_layernorm.bias'",
    ):
        del arrays["vision_model.model.post_layernorm.bias"]
        save_file(arrays, str(tmp_path / "model.safetensors"))
        convert_hf_state_dict(tmp_path / "model.safetensors", config)


def test_official_wrapper_validates_inputs(tiny_hf):
    config, sd, hf_config = tiny_hf
    wrapper = load_kosmos2(sd, hf_config)
    pixels = np.zeros((1, 3, 28, 28), np.float32)
    ids = np.zeros((1, 8), np.int64)
    mask = np.ones((1, 8), np.int64)
    image_mask = np.zeros((1, 8), np.int64)
    image_mask[0, 2:6] = 1
    assert wrapper(pixels, ids, mask, image_mask).shape == (1, 8, 32)
    with pytest.raises(
        ValueError,
        match=r"pixel_values: expected \(B, 3, 28, 28\) channels-first, got \(1, 28, 28, 3\)",
    ):
        wrapper(pixels.transpose(0, 2, 3, 1), ids, mask, image_mask)
    with pytest.raises(ValueError, match=r"must mark 4 image positions, got \[3\]"):
        image_mask[0, 2] = 0
        wrapper(pixels, ids, mask, image_mask)
