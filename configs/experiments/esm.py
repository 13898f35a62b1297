"""The ESM's effect on FALCON's success by pre-training length (0 = a randomly initialised, frozen
ESM; the base config's length; 4 x longer), and the ESM's own quality on held-out simulated scenes
(the paper's ESM depth table): depth AbsRel and delta < 1.25, the camera head's field-of-view error,
with RGB only / + depth / + depth and pose as the ESM's input (``esm_quality``; measured for every
arm that pre-trains an ESM; falcon_jax/experiments/esm_quality.py says why the suite has no
camera rotation / translation error to measure).
"""

from ml_collections import ConfigDict

from falcon_jax.experiments import suite
from falcon_jax.experiments.spec import at, base_config, merge
from falcon_jax.recipe.configs_lib import init_from_2d

# Pre-training steps of each arm, as multiples of the size's esm_pretrain steps.
LENGTHS = {"esm_x0.25": 0.25, "esm_x1": 1.0, "esm_x4": 4.0}


def get_config(size: str = "tiny") -> ConfigDict:
    c = suite.experiment(
        "esm",
        "A longer-trained ESM gives a more successful FALCON; no pre-training gives less.",
        esm_quality=True,
        variations=list(suite.SPATIAL_AXES),
    )
    c.base = "demo"
    no_pretraining = merge(
        at("run_stages", ("vla_2d", "stage1", "stage2")),
        at("stages.stage1.init_from", [init_from_2d()]),
    )
    steps = int(base_config(c.base, size).stages.esm_pretrain.steps)
    c.arms = [dict(name="esm_none", overrides=no_pretraining)] + [
        dict(name=name, overrides=at("stages.esm_pretrain.steps", int(steps * factor)))
        for name, factor in LENGTHS.items()
    ]
    # every length against none, and the longest against the base length
    c.comparisons = [[name, "esm_none"] for name in LENGTHS] + [["esm_x4", "esm_x1"]]
    return c
