"""Modality transfer: ESM conditioning at training x at test (RGB only / + depth / + depth and
pose). Arms that train alike share every stage and differ only in what the policy feeds the ESM
at evaluation (``test_inputs``). ``depth_dropout`` trains with depth, but stages 1 and 2 give it to
each sample with probability 0.66 (the paper's stochastic conditioning, applied to the VLA stages
as well as the ESM pre-training), so the head also learns the tokens of a missing depth sensor."""

from ml_collections import ConfigDict

from falcon_jax.experiments import suite
from falcon_jax.experiments.spec import at, merge

TRAIN = {
    "rgb": merge(at("model.esm_depth", False), at("model.esm_camera", False)),
    "depth": merge(at("model.esm_depth", True), at("model.esm_camera", False)),
    "depth_pose": merge(at("model.esm_depth", True), at("model.esm_camera", True)),
    "depth_dropout": merge(
        at("model.esm_depth", True),
        at("model.esm_camera", False),
        *(at(f"stages.{s}.condition_scheme", "bernoulli") for s in ("stage1", "stage2")),
    ),
}
# What each training condition is tested with: never more than it trained with.
TESTS = {
    "rgb": ("rgb",),
    "depth": ("rgb", "depth"),
    "depth_pose": ("rgb", "depth", "depth_pose"),
    "depth_dropout": ("rgb", "depth"),
}


def get_config() -> ConfigDict:
    c = suite.experiment(
        "modality",
        "A FALCON trained with depth still works with RGB only at test, and gains when depth is "
        "present.",
        variations=list(suite.SPATIAL_AXES),
    )
    c.arms = [
        dict(name=f"train_{train}/test_{test}", overrides=TRAIN[train], test_inputs=test)
        for train, tests in TESTS.items()
        for test in tests
    ]
    # Transfer: does training with depth (and pose) cost anything when only RGB comes at test?
    # Gain: does a model trained with more gain when it gets more at test?
    # Does the dropout in the VLA stages keep the RGB-only performance of depth training?
    c.comparisons = (
        [
            [f"train_{train}/test_rgb", "train_rgb/test_rgb"]
            for train in ("depth", "depth_pose", "depth_dropout")
        ]
        + [
            [f"train_{train}/test_{test}", f"train_{train}/test_rgb"]
            for train, tests in TESTS.items()
            for test in tests
            if test != "rgb"
        ]
        + [["train_depth_dropout/test_rgb", "train_depth/test_rgb"]]
    )
    return c
