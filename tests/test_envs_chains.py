"""The chain sampler's family restriction (``eval.chain_tasks``): chains drawn from named families
stay feasible step by step, a set that cannot fill 5 steps is marked and refused, bad names are
errors. ``chains.sample_chain`` runs alone on an abstract start state (no physics compile)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.envs import chains as C
from falcon_jax.envs import registry as G
from falcon_jax.envs import scene as S
from falcon_jax.experiments import spec, suite
from falcon_jax.policy.evaluate import EvalConfig, chain_reset, check_chains_feasible

REGISTRY = G.default_registry()
TOGGLES = {"light_on", "light_off", "open_drawer", "close_drawer"}


def _sample(families, n=256, seed=0):
    """(n, CHAIN_LEN, 4) chains from every chain object free, drawer closed, light off."""

    def one(key):
        k_xy, k_plate, k_chain = jax.random.split(key, 3)
        free = jnp.zeros((C.N_OBJ,), bool).at[jnp.asarray(C.CHAIN_OBJECTS.objects)].set(True)
        return C.sample_chain(
            REGISTRY,
            k_chain,
            free,
            jnp.ones((S.N_PLATES,), bool),
            jax.random.uniform(k_xy, (C.N_OBJ, 2), minval=-0.2, maxval=0.2),
            jax.random.uniform(k_plate, (S.N_PLATES, 2), minval=-0.2, maxval=0.2),
            jnp.bool_(False),
            jnp.bool_(False),
            families=families,
        )

    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return np.asarray(jax.jit(jax.vmap(one))(keys))


def test_chains_from_named_families_use_only_them_and_stay_feasible():
    families = suite.TINY_CHAIN_TASKS
    chains = _sample(families)
    names = np.array(REGISTRY.names)[chains[..., 0]]
    assert set(names.ravel()) == set(families)  # every family drawn, no other
    assert (names[:, 1:] != names[:, :-1]).all()  # never the same family twice in a row
    for chain in names:  # each toggle runs only from the state it needs (start: closed, off)
        drawer_open = light = False
        for task in chain:
            if task in ("open_drawer", "close_drawer"):
                assert drawer_open == (task == "close_drawer"), chain
                drawer_open = task == "open_drawer"
            elif task in ("light_on", "light_off"):
                assert light == (task == "light_off"), chain
                light = task == "light_on"
    check_chains_feasible(chains, families)  # none marked


def test_every_chainable_family_is_the_default():
    default = np.array(REGISTRY.names)[_sample(None)[..., 0]]
    chainable = {t.name for t in REGISTRY.tasks if t.chain is not None}
    # argument-rich families dominate: nearly every default chain leaves the toggles early
    assert (
        set(default.ravel()) == chainable
        and (~np.isin(default[:, :3], list(TOGGLES))).any(1).mean() > 0.9
    )


def test_a_family_set_that_cannot_fill_a_chain_is_marked_and_refused():
    chains = _sample(("light_on",), n=8)
    # the light is off, so light_on runs first; it can never follow itself, so step 2 finds nothing
    assert (chains[:, 0, 0] == REGISTRY.task_id("light_on")).all()
    np.testing.assert_array_equal(chains[:, 1:], np.broadcast_to(C.NO_FEASIBLE_ROW, (8, 4, 4)))
    with pytest.raises(
        ValueError,
        match=r"eval.chain_tasks \['light_on'\]: 8 of 8 chains found no feasible sub-task "
        r"\(first at step 2 of 5\)",
    ):
        check_chains_feasible(chains, ("light_on",))


def test_bad_chain_families_name_the_problem():
    with pytest.raises(ValueError, match=r"chain families \['pushh'\] are not task families"):
        REGISTRY.chain_family_mask(["pushh"])
    with pytest.raises(ValueError, match=r"task families \['lift'\] take no part in chains"):
        REGISTRY.chain_family_mask(["lift", "light_on"])
    with pytest.raises(ValueError, match="expected at least one family"):
        REGISTRY.chain_family_mask([])

    class Env:  # chain_reset checks the names before anything is traced
        registry = REGISTRY

    with pytest.raises(ValueError, match=r"\['lift'\] take no part in chains"):
        chain_reset(Env(), ("lift",))


def test_the_chain_experiment_draws_from_the_families_it_trains():
    for size, trained in (
        ("tiny", suite.TINY_CHAIN_TASKS),
        ("small", suite.all_tasks(chainable=True)),
    ):
        e = spec.load_experiment("long_horizon", size)
        ec = EvalConfig.from_dict(e.eval)
        assert ec.chain_tasks == tuple(trained) == tuple(ec.tasks)
