"""FALCON vs Kosmos-VLA-2D on every task family, in distribution and on each variation axis.

Both arms train on the same demonstrations with the same steps and the same VLM: the 2D arm is the
``vla_2d`` stage that FALCON's stage 1 starts from (one shared stage per seed).
"""

from ml_collections import ConfigDict

from falcon_jax.experiments import suite
from falcon_jax.experiments.spec import at


def get_config() -> ConfigDict:
    c = suite.experiment(
        "main",
        "FALCON is equal to or better than the 2D baseline in distribution and clearly better on "
        "the spatial axes (object scale, support height).",
        esm_quality=True,  # the FALCON arm's pre-trained ESM
        variations=list(suite.AXES),
    )
    c.arms = [
        dict(name="falcon", overrides={}),
        dict(name="vla_2d", overrides=at("run_stages", ("vla_2d",))),
    ]
    c.comparisons = [["falcon", "vla_2d"]]
    return c
