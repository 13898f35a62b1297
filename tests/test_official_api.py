"""The public parity API ``falcon_jax.convert.official`` against every stored head output of the
official fixtures (ESM inside the heads included), plus the LSTM incremental inference path."""

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from falcon_jax.convert import official


@pytest.fixture(scope="module")
def fx(fixtures_dir):
    esm_t = load_file(str(fixtures_dir / "esm.safetensors"))
    head_t = load_file(str(fixtures_dir / "head.safetensors"))
    esm_meta = json.load(open(fixtures_dir / "esm.json"))
    head_meta = json.load(open(fixtures_dir / "head.json"))
    esm_params = {k[len("params.") :]: v for k, v in esm_t.items() if k.startswith("params.")}
    esm = official.load_esm(esm_params, esm_meta["hyperparameters"])
    return esm, head_t, head_meta


def _head_params(head_t, which):
    prefix = f"params.{which}."
    return {k[len(prefix) :]: v for k, v in head_t.items() if k.startswith(prefix)}


def _check(got, ref_t, meta, prefix, names):
    for name in names:
        key = f"{prefix}.{name}"
        ref = ref_t[key]
        atol = meta["tensors"][key]["deviation"]["recommended"]["atol"]
        g = np.asarray(got[name]).reshape(ref.shape)
        assert np.max(np.abs(g - ref)) <= atol, (
            f"{key}: max |diff| {np.max(np.abs(g - ref)):.3g} > {atol}"
        )


# The LSTM head's stored training-path outputs (head.json "outputs.lstm.train.*").
LSTM_TRAIN_OUTPUTS = "arm gripper spatial_feat spatial_feat_adapted fused rnn_out h_n c_n".split()


def _check_action_loss(out, t, meta, prefix):
    """The official loss of the head outputs ``out`` against the stored ``{prefix}.loss_*``."""
    losses = official.action_loss(
        out["arm"],
        out["gripper"],
        t["inputs.labels_arm"],
        t["inputs.labels_gripper"],
        t["inputs.labels_mask"],
    )
    _check(losses, t, meta, prefix, ["loss_arm", "loss_gripper", "acc_gripper", "loss_total"])


FC_CASES = {"rgb": (0.0, 0.0), "depth": (0.0, 1.0), "depth_cam": (1.0, 1.0)}


@pytest.mark.parametrize("case", list(FC_CASES))
def test_fc_head_end_to_end(fx, case, highest_precision):
    esm, t, meta = fx
    cam, dep = FC_CASES[case]
    hp = dict(meta["hyperparameters"]["FCDecoder_ESM"], camera_gt_pt=cam, depth_gt_pt=dep)
    fc = official.load_fc_head(_head_params(t, "fc"), hp, esm)
    out = fc(
        t["inputs.tok_seq"],
        t["inputs.images"],
        depth=t["inputs.depth"],
        depth_mask=t["inputs.depth_mask"],
        extrinsics=t["inputs.extrinsics"],
        intrinsics=t["inputs.intrinsics"],
    )
    _check(
        out,
        t,
        meta,
        f"outputs.fc.{case}",
        ["arm", "gripper", "spatial_feat", "spatial_feat_adapted", "fused", "mlp_out"],
    )
    _check_action_loss(out, t, meta, f"outputs.fc.{case}")


def test_lstm_head_training_and_incremental_paths(fx, highest_precision):
    esm, t, meta = fx
    hp = meta["hyperparameters"]["LSTMDecoder_ESM"]
    lstm = official.load_lstm_head(_head_params(t, "lstm"), hp, esm)
    out = lstm(t["inputs.tok_seq"], t["inputs.images"])
    _check(out, t, meta, "outputs.lstm.train", LSTM_TRAIN_OUTPUTS)
    _check_action_loss(out, t, meta, "outputs.lstm.train")

    lstm.reset()
    toks, imgs = t["inputs.lstm_steps.tok_seq"], t["inputs.lstm_steps.images"]
    arms, grips = [], []
    for i in range(toks.shape[1]):
        step = lstm.step(toks[:, i : i + 1], imgs[:, i : i + 1])
        _check(
            step,
            t,
            meta,
            f"outputs.lstm.incremental.step{i}",
            ["rnn_input", "rnn_out", "h_n", "c_n", "spatial_feat", "spatial_feat_adapted"],
        )
        arms.append(step["arm"])
        grips.append(step["gripper"])
    _check(
        {"arm": np.concatenate(arms, 1), "gripper": np.concatenate(grips, 1)},
        t,
        meta,
        "outputs.lstm.incremental",
        ["arm", "gripper"],
    )


def test_wrong_head_kind_and_bad_inputs_are_rejected(fx):
    esm, t, meta = fx
    with pytest.raises(ValueError, match="load_fc_head got LSTM parameters"):
        official.load_fc_head(
            _head_params(t, "lstm"), meta["hyperparameters"]["LSTMDecoder_ESM"], esm
        )
    fc = official.load_fc_head(_head_params(t, "fc"), meta["hyperparameters"]["FCDecoder_ESM"], esm)
    with pytest.raises(ValueError, match=r"images: expected official \(B, T, 3, H, W\)"):
        fc(t["inputs.tok_seq"], np.transpose(t["inputs.images"], (0, 1, 3, 4, 2)))
    with pytest.raises(ValueError, match="depth_gt_pt > 0 needs depth and depth_mask"):
        fc(t["inputs.tok_seq"], t["inputs.images"], depth_gt_pt=1.0)
    broken = _head_params(t, "fc")
    broken["mlp.0.extra"] = np.zeros(2, np.float32)
    with pytest.raises(ValueError, match=r"unmapped keys: mlp\.0\.extra"):
        official.load_fc_head(broken, meta["hyperparameters"]["FCDecoder_ESM"], esm)
