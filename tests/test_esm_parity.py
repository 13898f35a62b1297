"""ESM parity with the official golden fixtures (all four cases, outputs and debug intermediates)."""

import json

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file

from falcon_jax.convert.esm import convert_esm_state_dict, load_esm
from falcon_jax.models.esm import ESMConfig, esm_param_counts

OUTPUTS = (
    "spatial_tokens",
    "tokens_last",
    "tokens_layer0",
    "pose_enc",
    "pose_enc_iters",
    "depth",
    "depth_conf",
)
DEBUG = (
    "block0_input",
    "dino_patch_tokens",
    "dino_pos_embed_interp",
    "rope_pos",
    "pose_encoding_gt",
    "camera_token_gt",
    "depth_normalized",
    "depth_tokens",
)


@pytest.fixture(scope="module")
def fixture_set(fixtures_dir):
    tensors = load_file(str(fixtures_dir / "esm.safetensors"))
    meta = json.loads((fixtures_dir / "esm.json").read_text())
    return tensors, meta


@pytest.fixture(scope="module")
def results(fixture_set):
    """Runs every fixture case once through the official-layout wrapper (float32, highest precision)."""
    tensors, meta = fixture_set
    params = {k[len("params.") :]: v for k, v in tensors.items() if k.startswith("params.")}
    inputs = {k[len("inputs.") :]: v for k, v in tensors.items() if k.startswith("inputs.")}
    with jax.default_matmul_precision("highest"):
        esm = load_esm(params, meta["hyperparameters"])
        out = {}
        for case in meta["cases"]:
            used = case["inputs_used"]
            kwargs = {
                k: (inputs[k] if k in used else None)
                for k in ("depth", "depth_mask", "extrinsics", "intrinsics")
            }
            # Frame selection forced to the fixture's (fwd_partial: depth [0], camera [0]).
            kwargs["depth_frames"] = case["depth_frames"] if "depth" in used else None
            kwargs["camera_frames"] = case["camera_frames"] if "extrinsics" in used else None
            out[case["name"]] = esm(inputs["images"], **kwargs, debug=True)
    return esm, out


def _reference_key(meta, tensors, kind, case, name):
    key = f"{kind}.{case}.{name}"
    if key in tensors:
        return key
    alias = meta["debug_aliases"].get(key)
    if alias is not None:
        return alias
    return None


@pytest.mark.parametrize("case", ["rgb", "depth", "depth_cam", "fwd_partial"])
@pytest.mark.parametrize("name", OUTPUTS)
def test_outputs_match_fixture(fixture_set, results, case, name):
    tensors, meta = fixture_set
    key = f"outputs.{case}.{name}"
    ref = tensors[key]
    mine = results[1][case][name]
    assert mine.shape == ref.shape, (key, mine.shape, ref.shape)
    atol = meta["tensors"][key]["deviation"]["recommended"]["atol"]
    err = float(np.abs(mine.astype(np.float64) - ref).max())
    assert err <= atol, f"{key}: max|diff| {err:.3g} > atol {atol}"


def test_every_stored_debug_tensor_is_checked(fixture_set, results):
    tensors, meta = fixture_set
    checked = 0
    for case in ("rgb", "depth", "depth_cam", "fwd_partial"):
        for name in DEBUG:
            key = _reference_key(meta, tensors, "debug", case, name)
            if key is None:
                continue
            ref = tensors[key]
            mine = results[1][case][name]
            assert mine.shape == ref.shape, (key, mine.shape, ref.shape)
            if name == "rope_pos":
                np.testing.assert_array_equal(mine, ref)
            else:
                atol = meta["tensors"][key]["deviation"]["recommended"]["atol"]
                err = float(np.abs(mine.astype(np.float64) - ref).max())
                assert err <= atol, f"{case}.{name} (vs {key}): max|diff| {err:.3g} > atol {atol}"
            checked += 1
    stored = [k for k in tensors if k.startswith("debug.")] + list(meta["debug_aliases"])
    assert checked == len(stored), (checked, sorted(stored))


def test_conversion_report_and_param_count(fixture_set, results):
    tensors, meta = fixture_set
    esm = results[0]
    n_keys = sum(k.startswith("params.") for k in tensors)
    assert esm.report.num_source_keys == n_keys
    assert esm.report.allowed_unused == [
        "aggregator.camera_placeholder",
        "aggregator.patch_embed.mask_token",
    ]
    assert esm.report.num_mapped_keys == n_keys - 2
    counts = esm_param_counts(esm.config)
    assert counts["official_total"] == meta["parameter_count"]
    assert esm.report.num_params == counts["total"]


def test_config_from_hyperparameters(fixture_set):
    _, meta = fixture_set
    cfg = ESMConfig.from_official_hyperparameters(meta["hyperparameters"])
    assert cfg == ESMConfig.tiny()
    assert ESMConfig.from_official_hyperparameters(None) == ESMConfig.full()
    assert cfg.token_dim == 128 and cfg.num_special_tokens == 5
    bad = json.loads(json.dumps(meta["hyperparameters"]))
    bad["ReplaceAggregator_Depth"]["aa_order"] = ["global", "frame"]
    with pytest.raises(ValueError, match=r"ReplaceAggregator_Depth.*aa_order"):
        ESMConfig.from_official_hyperparameters(bad)


def test_vla_checkpoint_prefix_is_found(fixture_set):
    tensors, _ = fixture_set
    params = {
        "model.act_head.vggt_net." + k[len("params.") :]: v
        for k, v in tensors.items()
        if k.startswith("params.")
    }
    params["model.backbone.text_model.dummy"] = np.zeros(
        3
    )  # other parts of a VLA checkpoint are ignored
    converted, report = convert_esm_state_dict(params, ESMConfig.tiny())
    assert report.num_mapped_keys == report.num_source_keys - 2
    ref = tensors["params.aggregator.frame_blocks.1.attn.qkv.weight"]
    np.testing.assert_array_equal(
        converted["aggregator"]["aa_layers"]["frame_blocks"]["attn"]["qkv"]["kernel"][1], ref.T
    )
