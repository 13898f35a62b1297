"""falcon_jax.experiments.spatial_use: the counterfactual policies (the spatial path removed, the
ESM reading another frame) and the sums, on hand-computed outputs and on a micro checkpoint, whose
arm MSE is checked against the held-out evaluation's own sums."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import init_params, micro_config, write_micro_checkpoint
from test_policy import STATS
from test_train_falcon import load_config, make_store

from falcon_jax.batch_keys import ESM_IMAGE_KEY
from falcon_jax.experiments import spatial_use
from falcon_jax.models.example import example_batch
from falcon_jax.models.falcon import FALCON, falcon_forward
from falcon_jax.policy.holdout import ARM_DIMS, evaluate_holdout, load_checkpoint
from falcon_jax.recipe.stages import stage_data_config

INSTRUCTIONS = ["pick up the red block", "open the drawer"]


def _perturbed(params, seed=1, scale=0.5):
    """``params`` with a non-zero adapter output layer (a trained adapter's stand-in)."""
    out = jax.tree_util.tree_map(lambda x: x, params)
    layer = out["head"]["spatial_injector"]["proj1_0"]
    rng = np.random.default_rng(seed)
    layer["kernel"] = jnp.asarray(scale * rng.normal(size=layer["kernel"].shape), jnp.float32)
    layer["bias"] = jnp.asarray(scale * rng.normal(size=layer["bias"].shape), jnp.float32)
    return out


def test_without_spatial_path_zeroes_the_adapter_output_and_fuses_the_action_feature_alone():
    mc = micro_config()  # add fusion
    batch = {k: jnp.asarray(v) for k, v in example_batch(mc, 2, text_len=16).items()}
    params = _perturbed(init_params(FALCON(mc), batch))
    ablated = spatial_use.without_spatial_path(params)
    layer = ablated["head"]["spatial_injector"]["proj1_0"]
    assert all(not np.asarray(v).any() for v in layer.values())
    assert np.asarray(params["head"]["spatial_injector"]["proj1_0"]["kernel"]).any()  # a copy
    assert (
        ablated["head"]["spatial_injector"]["adapter_0"]
        is params["head"]["spatial_injector"]["adapter_0"]
    )
    forward = jax.jit(lambda p: falcon_forward(FALCON(mc), p, batch))
    full, out = forward(params), forward(ablated)
    assert np.asarray(full["spatial_feat_adapted"]).any()
    np.testing.assert_array_equal(np.asarray(out["fused"]), np.asarray(out["action_feature"]))
    np.testing.assert_array_equal(
        np.asarray(out["action_feature"]), np.asarray(full["action_feature"])
    )
    two_d = init_params(FALCON(micro_config(esm=False)), batch)
    with pytest.raises(ValueError, match=r"no head/spatial_injector in the parameters"):
        spatial_use.without_spatial_path(two_d)


def test_shuffled_inputs_roll_the_esm_inputs_by_half_a_batch_and_keep_the_vlm_inputs():
    n = 4
    col = np.arange(n)
    batch = {
        "image_primary": np.full((n, 1, 2), 9, np.uint8),  # what the VLM reads: kept
        ESM_IMAGE_KEY: col[:, None, None] * np.ones((n, 1, 2), np.uint8),  # the ESM's own view
        "depth_primary": col.astype(np.float32)[:, None],
        "extrinsics_primary": col.astype(np.float32)[:, None] + 10,
        "intrinsics_primary": col.astype(np.float32)[:, None] + 20,
        "text_ids": col,
    }
    out = spatial_use.shuffle_spatial_inputs(batch)
    assert out[ESM_IMAGE_KEY][:, 0, 0].tolist() == [2, 3, 0, 1]
    assert out["depth_primary"][:, 0].tolist() == [2, 3, 0, 1]
    assert out["extrinsics_primary"][:, 0].tolist() == [12, 13, 10, 11]
    assert out["intrinsics_primary"][:, 0].tolist() == [22, 23, 20, 21]
    assert out["image_primary"] is batch["image_primary"] and out["text_ids"] is batch["text_ids"]
    # without a separate ESM view the ESM's image is the primary one, rolled
    del batch[ESM_IMAGE_KEY]
    batch["image_primary"] = col[:, None, None] * np.ones((n, 1, 2), np.uint8)
    out = spatial_use.shuffle_spatial_inputs(batch)
    assert out[ESM_IMAGE_KEY][:, 0, 0].tolist() == [2, 3, 0, 1]
    assert out["image_primary"][:, 0, 0].tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="needs a batch of >= 2 samples, got 1"):
        spatial_use.shuffle_spatial_inputs({"image_primary": batch["image_primary"][:1]})


def test_use_sums_on_hand_computed_outputs():
    mask = np.array([[True, True], [True, False]])  # 3 compared steps
    target = np.zeros((2, 2, 7))
    target[..., 6] = [[1.0, 0.0], [1.0, 1.0]]
    arm = np.zeros((2, 2, 6))
    arm[0, 0, 0] = 0.6  # the demonstration is 0 everywhere
    full = dict(
        arm=arm,
        gripper=np.array([[[1.0], [-1.0]], [[-1.0], [5.0]]]),  # votes 1, 0, 0 (+ a masked 1)
        action_feature=np.array([[3.0, 4.0], [0.0, 1.0]]),
        spatial_feat_adapted=np.array([[0.0, 1.0], [0.0, 2.0]]),  # ratios 0.2 and 2
    )
    without = dict(arm=np.zeros((2, 2, 6)), gripper=np.array([[[1.0], [1.0]], [[1.0], [1.0]]]))
    shuffled = dict(arm=arm + 0.3, gripper=full["gripper"])
    sums = spatial_use.UseSums()
    sums.add(full, {"without": without, "shuffled": shuffled}, target, mask)
    m = sums.metrics()
    assert m["action_steps"] == 3
    assert m["feature_ratio"] == pytest.approx((0.2 + 2.0) / 2)
    assert m["mse"] == pytest.approx(0.36 / 18)
    assert m["mse_without"] == 0.0
    assert m["mse_shuffled"] == pytest.approx(((0.9**2) + 17 * 0.09) / 18)
    assert m["arm_change_without"] == pytest.approx(np.sqrt(0.36 / 18))
    assert m["arm_change_shuffled"] == pytest.approx(0.3)
    assert m["arm_spread"] == pytest.approx(np.sqrt((0.4**2 + 2 * 0.2**2) / 18))
    # votes 1, 0, 0 (the masked step's 1 is not counted) against the demonstrated 1, 0, 1
    assert m["gripper_accuracy"] == pytest.approx(2 / 3)
    assert m["gripper_accuracy_without"] == pytest.approx(
        2 / 3
    )  # always 1: right on the two demonstrated 1s
    assert m["gripper_flips_without"] == pytest.approx(2 / 3)
    assert m["gripper_accuracy_shuffled"] == pytest.approx(2 / 3)
    assert m["gripper_flips_shuffled"] == 0.0


@pytest.mark.slow
def test_measured_on_a_micro_checkpoint_and_agrees_with_the_held_out_evaluation(tmp_path):
    make_store(tmp_path / "store")
    mc = micro_config()
    cfg = load_config("tiny")
    cfg.data.data_dir = str(tmp_path / "store")
    data = stage_data_config(cfg, "stage2", mc)
    data.update(val_fraction=0.5, batch_size=4, eval_num_batches=2)
    kw = dict(instructions=INSTRUCTIONS, stats=STATS, dataset="sim_tiny")
    zero = write_micro_checkpoint(tmp_path / "zero", mc, **kw)
    r0 = spatial_use.measure_spatial_use(zero, data)
    # the zero-initialised adapter: t~ = 0, every counterfactual is the policy itself
    assert r0["feature_ratio"] == 0.0
    assert r0["arm_change_without"] == 0.0 and r0["arm_change_shuffled"] == 0.0
    assert r0["mse"] == r0["mse_without"] == r0["mse_shuffled"]
    assert r0["gripper_flips_without"] == 0.0 and r0["action_steps"] > 0

    params = _perturbed(load_checkpoint(zero)[3])
    moved = write_micro_checkpoint(tmp_path / "moved", mc, params=params, **kw)
    r1 = spatial_use.measure_spatial_use(moved, data)
    assert r1["feature_ratio"] > 0.0
    assert r1["arm_change_without"] > 0.0 and r1["arm_change_shuffled"] > 0.0
    # without its path the perturbed policy is the zero-adapter one: the same predictions
    assert r1["mse_without"] == pytest.approx(r0["mse"], rel=1e-6)
    assert r1["gripper_accuracy_without"] == r0["gripper_accuracy"]
    assert r1["action_steps"] == r0["action_steps"]
    # the arm MSE as the held-out evaluation sums it, on the same 8 strided samples
    held = evaluate_holdout(moved, data, str(tmp_path / "holdout"), batch_size=4, max_samples=8)
    dims = held["datasets"]["sim_tiny"]["dimensions"]
    assert r1["mse"] == pytest.approx(
        np.mean([dims[d]["mse_normalized"] for d in ARM_DIMS]), rel=1e-5
    )
    assert r1["gripper_accuracy"] == pytest.approx(dims["gripper"]["accuracy"])
