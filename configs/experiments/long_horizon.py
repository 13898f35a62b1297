"""CALVIN-style chains of 5 instructions in the suite: success of 1..5 in a row and the average
length, FALCON vs Kosmos-VLA-2D (trained on single-instruction demonstrations of the chainable
families)."""

from ml_collections import ConfigDict

from falcon_jax.experiments import suite
from falcon_jax.experiments.spec import at


def get_config() -> ConfigDict:
    c = suite.experiment(
        "long_horizon",
        "FALCON completes longer instruction chains than the 2D baseline.",
        chainable=True,
        episodes=4,
        chains=32,
    )
    c.measure = "chains"
    c.arms = [
        dict(name="falcon", overrides={}),
        dict(name="vla_2d", overrides=at("run_stages", ("vla_2d",))),
    ]
    c.comparisons = [["falcon", "vla_2d"]]  # the average chain length
    return c
