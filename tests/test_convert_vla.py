"""Official VLA checkpoints → falcon_jax: the CLI writes an orbax checkpoint that loads back to the
same outputs; strictness (missing / unmapped / mis-shaped keys); the full-size key list maps."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import OFFICIAL_CONFIG
from safetensors.numpy import load_file

from falcon_jax.convert.__main__ import main as convert_main
from falcon_jax.convert.common import ConversionError, flatten_tree
from falcon_jax.convert.esm import official_esm_shapes
from falcon_jax.convert.heads import official_head_shapes
from falcon_jax.convert.kosmos2 import hf_key_shapes
from falcon_jax.convert.vla import (
    convert_vla_state_dict,
    falcon_config_from_official,
    official_statistics,
)
from falcon_jax.data.inputs import ModelInputs
from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.example import example_batch
from falcon_jax.models.falcon import FALCON, FalconConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig
from falcon_jax.train.checkpoints import Checkpointer, ParamSource, load_params

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

VLM = Kosmos2Config(
    vision=Kosmos2VisionConfig(
        width=32, layers=1, heads=4, mlp_dim=64, image_size=56, patch_size=14
    ),
    text=Kosmos2TextConfig(vocab_size=100, width=32, layers=1, heads=4, ffn_dim=64),
    latent_query_num=4,
)


def official_vla_state_dict(fixtures_dir, vlm: Kosmos2Config) -> dict:
    """A tiny official-layout VLA state dict (torch tensors, seed 0): HF Kosmos-2 of ``vlm`` +
    action token + the fixture ESM (``model.act_head.vggt_net.*``) + the fixture FC head."""
    torch.manual_seed(0)
    hf = transformers.Kosmos2ForConditionalGeneration(
        transformers.Kosmos2Config(**vlm.to_hf())
    ).eval()
    sd = {f"model.backbone.{k}": v for k, v in hf.state_dict().items()}
    sd["model.action_token"] = torch.randn(32)
    for k, v in load_file(str(fixtures_dir / "esm.safetensors")).items():
        if k.startswith("params."):
            sd["model.act_head.vggt_net." + k[len("params.") :]] = torch.from_numpy(v)
    for k, v in load_file(str(fixtures_dir / "head.safetensors")).items():
        if k.startswith("params.fc."):
            sd["model.act_head." + k[len("params.fc.") :]] = torch.from_numpy(v)
    return sd


def write_official_run_files(root, fixtures_dir, vlm: Kosmos2Config) -> dict:
    """What the converter reads beside an official checkpoint, into ``root``: config.json
    (OFFICIAL_CONFIG), hf_config.json (``vlm``) and esm_hp.json (the fixture ESM's); → the ESM
    hyperparameters."""
    (root / "config.json").write_text(json.dumps(OFFICIAL_CONFIG))
    (root / "hf_config.json").write_text(
        json.dumps(transformers.Kosmos2Config(**vlm.to_hf()).to_dict())
    )
    esm_hp = json.load(open(fixtures_dir / "esm.json"))["hyperparameters"]
    (root / "esm_hp.json").write_text(json.dumps(esm_hp))
    return esm_hp


@pytest.fixture(scope="module")
def official(fixtures_dir, tmp_path_factory):
    """The tiny official VLA as a DeepSpeed-style dump (``module.`` prefix, Lightning client state
    beside the weights) with its config files and statistics."""
    sd = official_vla_state_dict(fixtures_dir, VLM)
    root = tmp_path_factory.mktemp("vla")
    torch.save(
        {"state_dict": {"module." + k: v for k, v in sd.items()}, "epoch": 3, "global_step": 10},
        root / "last.pt",
    )
    esm_hp = write_official_run_files(root, fixtures_dir, VLM)
    stats = {
        "action": {
            "q01": [-0.1] * 6 + [0.0],
            "q99": [0.1] * 6 + [1.0],
            "mean": [0.0] * 7,
            "std": [1.0] * 7,
            "min": [-1.0] * 7,
            "max": [1.0] * 7,
        },
        "num_transitions": 10,
    }
    (root / "stats.json").write_text(json.dumps(stats))
    numpy_sd = {k: v.detach().numpy() for k, v in sd.items()}
    return root, numpy_sd, ESMConfig.from_official_hyperparameters(esm_hp)


def test_cli_round_trip_gives_identical_outputs(official, tmp_path, highest_precision):
    root, sd, esm_cfg = official
    out = tmp_path / "converted"
    assert (
        convert_main(
            [
                "vla",
                "--checkpoint",
                str(root / "last.pt"),
                "--config",
                str(root / "config.json"),
                "--hf_config",
                str(root / "hf_config.json"),
                "--esm_hyperparameters",
                str(root / "esm_hp.json"),
                "--statistics",
                str(root / "stats.json"),
                "--dataset",
                "bridge_orig",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    ckpt = Checkpointer(str(out), read_only=True)
    assets = ckpt.restore_assets(0)
    ckpt.close()
    mc = FalconConfig.from_dict(assets["model_config"])
    assert (
        mc.esm_pixel_range == "unit"
        and mc.esm_depth
        and mc.head.chunk == 3
        and mc.head.hidden_size == 24
    )
    assert assets["benchmark"] == "simpler"
    # the inputs asset: the official conventions the policy serves with
    inputs = ModelInputs.from_dict(assets["inputs"])
    inputs.check_model(mc)
    assert inputs.prompt_template == "<grounding>An image of a robot {instruction}"
    assert inputs.views == ("primary",) and inputs.image_sizes == {"primary": (56, 56)}
    assert (inputs.window, inputs.chunk, inputs.pad_history) == (1, 3, False)
    # the official SimplerEnv ESM input: the padded square, RGB only (model depth unused)
    assert inputs.esm_preprocess == "pad_square" and inputs.esm_pixel_range == "unit"
    assert not inputs.use_depth and not inputs.use_camera
    assert inputs.statistics == assets["statistics"]
    assert inputs.normalization == {"bridge_orig": "bounds"}
    direct, _ = convert_vla_state_dict(sd, mc)
    model = FALCON(mc)
    batch = {k: jnp.asarray(v) for k, v in example_batch(mc, 2, text_len=12, seed=3).items()}
    target = jax.tree_util.tree_map(jnp.zeros_like, direct)
    loaded, _ = load_params(target, [ParamSource(subtrees={"": ""}, checkpoint=str(out))])
    for k, v in flatten_tree(direct).items():
        np.testing.assert_array_equal(np.asarray(flatten_tree(loaded)[k]), v, err_msg=k)
    run = jax.jit(model.apply)
    a = run({"params": jax.tree_util.tree_map(jnp.asarray, direct)}, batch)
    b = run({"params": loaded}, batch)
    np.testing.assert_array_equal(np.asarray(a["arm"]), np.asarray(b["arm"]))
    # the folded two-step SimplerEnv un-normalisation (±0.65 then q01/q99) is one affine map
    st = assets["statistics"]["bridge_orig"]["action"]
    np.testing.assert_allclose(st["min"][:6], [-0.1 + 0.175 * 0.2] * 6, rtol=1e-6)
    np.testing.assert_allclose(st["max"][:6], [-0.1 + 0.825 * 0.2] * 6, rtol=1e-6)


def test_conversion_is_strict(official):
    root, sd, esm_cfg = official
    mc = falcon_config_from_official(OFFICIAL_CONFIG, sd, benchmark="simpler", vlm=VLM, esm=esm_cfg)
    broken = dict(sd)
    del broken["model.act_head.actions.mlp.2.bias"]
    with pytest.raises(ConversionError, match=r"missing key 'actions\.mlp\.2\.bias'"):
        convert_vla_state_dict(broken, mc)
    with pytest.raises(ConversionError, match=r"unmapped keys: model\.something_else"):
        convert_vla_state_dict(dict(sd, **{"model.something_else": np.zeros(3, np.float32)}), mc)
    with pytest.raises(
        ConversionError, match=r"model\.action_token' has shape \(31,\), expected \(32,\)"
    ):
        convert_vla_state_dict(dict(sd, **{"model.action_token": np.zeros(31, np.float32)}), mc)
    bad_alias = dict(sd, **{"model.lm_head.mlp.0.bias": np.ones(16, np.float32)})
    with pytest.raises(ConversionError, match="is not an alias of"):
        convert_vla_state_dict(bad_alias, mc)
    ok_alias = dict(sd, **{"model.lm_head.mlp.0.bias": sd["model.act_head.mlp.0.bias"]})
    convert_vla_state_dict(ok_alias, mc)
    with pytest.raises(ValueError, match="needs spatial_injector"):
        no_adapter = {k: v for k, v in sd.items() if "spatial_injector" not in k}
        falcon_config_from_official(
            OFFICIAL_CONFIG, no_adapter, benchmark="simpler", vlm=VLM, esm=esm_cfg
        )


@pytest.mark.parametrize("head_type", ["FCDecoder_ESM", "LSTMDecoder_ESM"])
def test_full_size_vla_key_list_maps_completely(head_type):
    """§8.2 key list at full size (shape-only backbone / ESM, no allocation)."""
    lstm = head_type.startswith("LSTM")
    head = HeadConfig.calvin() if lstm else HeadConfig.full()
    mc = FalconConfig(vlm=Kosmos2Config.full(), esm=ESMConfig.full(), head=head)
    tensors = {
        "model.backbone." + k: jax.ShapeDtypeStruct(s, jnp.float32)
        for k, s in hf_key_shapes(mc.vlm).items()
    }
    # zero-strided views: the right shape for every check, 4 bytes each (the ESM converter's shape-only mode)
    tensors.update(
        {
            "model.act_head.vggt_net." + k: np.broadcast_to(np.zeros((), np.float32), s)
            for k, s in official_esm_shapes(mc.esm).items()
        }
    )
    tensors.update(
        {
            "model.act_head." + k: np.zeros(s, np.float32)
            for k, s in official_head_shapes(head).items()
        }
    )
    tensors["model.action_token"] = np.zeros(2048, np.float32)
    cfg = {
        "act_head": {
            "type": head_type,
            "hidden_size": 1024,
            "fwd_pred_next_n": head.chunk,
            "window_size": head.window,
        },
        "use_hand_rgb": lstm,
    }
    mc2 = falcon_config_from_official(cfg, tensors, benchmark="calvin" if lstm else "simpler")
    assert mc2.head == head and mc2.esm_pixel_range == ("byte" if lstm else "unit")
    params, reports = convert_vla_state_dict(tensors, mc2, shapes_only=True)
    from falcon_jax.recipe.summary import abstract_params

    ref = abstract_params(mc2)
    got = {k: tuple(np.shape(v)) for k, v in flatten_tree(params).items()}
    want = {k: tuple(v.shape) for k, v in flatten_tree(ref).items()}
    assert got == want


def test_official_statistics_without_norm_action():
    st = official_statistics({"action": {"q01": [0.0] * 7, "q99": [2.0] * 7}}, norm_action=False)[
        "action"
    ]
    assert st["min"] == [0.0] * 7 and st["max"] == [2.0] * 7 and st["mask"][-1] is False
    with pytest.raises(ValueError, match="expected 7-d q01/q99"):
        official_statistics({"action": {"q01": [0.0] * 6, "q99": [1.0] * 6}})


@pytest.mark.parametrize(
    "esm, pixel_range, depth, want",
    [
        (True, "unit", True, ("pad_square", False)),  # SimplerEnv: padded square, RGB only
        (True, "byte", True, ("stretch", True)),  # CALVIN (B1 range): square frames, depth fed
        (True, "byte", False, ("stretch", False)),
        (False, "unit", False, ("stretch", False)),  # Kosmos-VLA-2D: no ESM
    ],
)
def test_official_inputs_follow_the_official_wrappers(esm, pixel_range, depth, want):
    import dataclasses

    from model_helpers import micro_config

    from falcon_jax.convert.vla import calvin_statistics, official_inputs

    mc = dataclasses.replace(micro_config(esm=esm, depth=depth), esm_pixel_range=pixel_range)
    inputs = ModelInputs.from_dict(official_inputs(mc, {"d": calvin_statistics()}))
    assert (inputs.esm_preprocess, inputs.use_depth) == want
    assert not inputs.use_camera  # neither official wrapper passes the camera
    inputs.check_model(mc)
