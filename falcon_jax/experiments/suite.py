"""The simulated data and evaluation grids the experiment configs share (one place for each).

Every experiment of one size that trains on the same tasks names the same ``prepare`` section, so
the demonstrations are collected once (``falcon_jax.recipe.sim_data`` caches them by their settings).
"""

from __future__ import annotations

from ml_collections import ConfigDict

from falcon_jax.experiments.spec import at, merge

# The CPU size trains on the demo's three tasks (configs/demo.py); the GPU size on every family.
TINY_TASKS = ("lift", "light_on", "open_drawer")
# Chainable families for the CALVIN-style chains at the CPU size (chains need chainable tasks).
TINY_CHAIN_TASKS = ("light_on", "light_off", "open_drawer", "close_drawer", "push_left")
# Every variation axis of the suite but the ones that only remove things (no_distractors).
AXES = (
    "default",
    "scale_small",
    "scale_large",
    "height_3cm",
    "height_6cm",
    "unseen_color",
    "unseen_shape",
    "unseen_object",
    "background_1",
    "background_2",
    "background_3",
    "clutter",
    "paraphrase",
    "camera",
)
# The spatial axes the paper claims FALCON helps most on.
SPATIAL_AXES = ("default", "scale_small", "scale_large", "height_3cm", "height_6cm")


def all_tasks(*, chainable: bool = False) -> tuple[str, ...]:
    """Every task family of the suite's registry (only the chainable ones with ``chainable``)."""
    from falcon_jax.envs import tasks

    return tuple(t.name for t in tasks.TASKS if t.chainable or not chainable)


def data(name: str, tasks, episodes: int) -> dict:
    """The ``prepare`` overrides: expert demonstrations of ``tasks`` in the default variation
    (every other variation is unseen in training)."""
    return merge(
        at("prepare.name", name),
        at("prepare.tasks", list(tasks)),
        at("prepare.episodes", int(episodes)),
        at("prepare.variations", ["default"]),
        at("data.datasets", [name]),
    )


def sizes(*, chains: bool = False) -> dict:
    """``{size: overrides}``: the data and evaluation tasks of the standard grid per size."""
    if chains:
        tiny, small = TINY_CHAIN_TASKS, all_tasks(chainable=True)
        names = ("exp_chains_tiny", "exp_chains_small")
    else:
        tiny, small = TINY_TASKS, all_tasks()
        names = ("exp_tiny", "exp_small")

    def evaluation(tasks) -> dict:
        e = at("eval.tasks", list(tasks))
        # chains draw from the families the arms train on, as CALVIN's sequences do
        return merge(e, at("eval.chain_tasks", list(tasks))) if chains else e

    return dict(
        tiny=merge(data(names[0], tiny, 40), evaluation(tiny)),
        small=merge(data(names[1], small, 100), evaluation(small)),
    )


# The ESM's own quality on held-out scenes (experiments.esm_quality), for the experiments that
# pre-train an ESM and report it (esm; main, whose FALCON arm pre-trains the shared ESM).
ESM_QUALITY = dict(episodes=4, seed=1000, batch_size=16, batches=4)

# The evaluation every standard experiment runs (EvalConfig fields; tasks come from the size).
EVAL = dict(
    variations=["default"],
    episodes=16,
    batch_size=16,
    chains=0,
    baselines=[],
    videos=0,
    seed=1234,
    force=False,
)


def experiment(
    name: str, claim: str, *, chainable: bool = False, esm_quality: bool = False, **eval_fields
) -> ConfigDict:
    """The part every experiment config (configs/experiments/*.py) shares: its ``name``, the
    paper's ``claim`` it tests, the standard sizes (``chainable``: of the chainable families), the
    shared evaluation ``EVAL`` with ``eval_fields`` (e.g. ``variations``) and, with
    ``esm_quality``, the ESM's quality measurement. The caller adds the ``arms``."""
    c = ConfigDict()
    c.name = name
    c.claim = claim
    c.sizes = sizes(chains=chainable)
    c.eval = dict(EVAL, **eval_fields)
    if esm_quality:
        c.esm_quality = dict(ESM_QUALITY)
    return c
