"""Optimiser stages: rule coverage, frozen groups, AdamW parity with PyTorch, schedules,
gradient accumulation, EMA, bf16 frozen storage."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from falcon_jax import train as T
from falcon_jax.train import testing as toy


def _abstract_toy():
    return jax.eval_shape(toy.toy_init_params, jax.random.PRNGKey(0))


# ------------------------------------------------------------------------------------------
# Rule coverage


def test_rules_missing_a_parameter_are_rejected_naming_it_and_the_rules():
    stage = T.StageConfig(
        name="partial",
        rules=((r"encoder/.*", "backbone"), (r"head/.*", "head")),
        groups={"backbone": None, "head": {"lr": 1e-3}},
    )
    with pytest.raises(T.StageRulesError) as err:
        T.label_params(_abstract_toy(), stage)
    msg = str(err.value)
    assert "stage 'partial'" in msg
    assert (
        "2 of 6 parameters matched by no rule:\n  blocks/dense/bias\n  blocks/dense/kernel" in msg
    )
    assert "rules:\n  #0 'encoder/.*' -> backbone\n  #1 'head/.*' -> head" in msg


def test_rules_covering_a_parameter_twice_are_rejected_naming_both_rules():
    stage = T.StageConfig(
        name="double",
        rules=((r"(encoder|blocks)/.*", "backbone"), (r"head/.*", "head"), (r".*/kernel", "decay")),
        groups={"backbone": None, "head": {"lr": 1e-3}, "decay": {"lr": 1e-3}},
    )
    with pytest.raises(T.StageRulesError) as err:
        T.label_params(_abstract_toy(), stage)
    msg = str(err.value)
    assert "3 of 6 parameters matched by more than one rule:" in msg
    assert (
        "  blocks/dense/kernel: #0 '(encoder|blocks)/.*' -> backbone, #2 '.*/kernel' -> decay"
        in msg
    )
    assert "  head/kernel: #1 'head/.*' -> head, #2 '.*/kernel' -> decay" in msg
    assert "matched by no rule" not in msg


def test_rule_matching_nothing_is_an_error_unless_allowed():
    rules = ((r".*", "all"), (r"esm/.*", "all"))
    with pytest.raises(T.StageRulesError, match=re.escape("rules matching no parameter")) as err:
        T.label_params(
            _abstract_toy(),
            T.StageConfig(name="s", rules=rules[1:] + rules[:1], groups={"all": {"lr": 1.0}}),
        )
    assert "#0 'esm/.*' -> all" in str(err.value)
    labels = T.label_params(
        _abstract_toy(),
        T.StageConfig(name="s", rules=rules, groups={"all": {"lr": 1.0}}, allow_unused_rules=True),
    )
    assert set(jax.tree.leaves(labels)) == {"all"}


def test_stage_config_validation_messages():
    with pytest.raises(
        ValueError, match="rule #0 'x' -> 'nope' names an unknown group; groups are \\['a'\\]"
    ):
        T.StageConfig(name="s", rules=(("x", "nope"),), groups={"a": None})
    with pytest.raises(ValueError, match="unknown keys \\['learning_rate'\\]"):
        T.StageConfig.from_dict(
            {"name": "s", "rules": [[".*", "a"]], "groups": {"a": {"learning_rate": 1.0}}}
        )
    with pytest.raises(ValueError, match="cosine schedule needs decay_steps > warmup_steps"):
        T.GroupConfig(lr=1.0, schedule="cosine", warmup_steps=10)
    with pytest.raises(T.StageRulesError, match="every parameter is frozen"):
        T.make_optimizer(
            T.StageConfig(name="s", rules=((".*", "f"),), groups={"f": "frozen"}), _abstract_toy()
        )
    # from_dict accepts the JSON form of to_dict
    stage = toy.toy_stage_head_only()
    assert T.StageConfig.from_dict(stage.to_dict()) == stage


# ------------------------------------------------------------------------------------------
# Frozen groups


def test_two_stages_train_and_frozen_parameters_stay_bit_identical_without_state():
    mesh = T.make_mesh({"data": 2, "fsdp": 2})
    prog_a = T.build_program(
        toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_all(), mesh, toy.toy_sharding()
    )
    state = prog_a.init(jax.random.PRNGKey(0))
    init_a = jax.device_get(state.params)
    data = toy.ToyIterator(8)
    for _ in range(3):
        state, m = prog_a.step(state, prog_a.global_batch(next(data)))
        assert bool(m["finite"])
    after_a = jax.device_get(state.params)
    # Stage A trains everything.
    for (path, a), b in zip(
        jax.tree_util.tree_flatten_with_path(init_a)[0], jax.tree.leaves(after_a)
    ):
        assert not np.array_equal(a, b), f"stage 'all' did not update {jax.tree_util.keystr(path)}"

    prog_b = T.build_program(
        toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_head_only(), mesh, toy.toy_sharding()
    )
    state_b = prog_b.init_from_params(state.params, jax.random.PRNGKey(1))
    # No optimizer state at all for the frozen backbone, from the start.
    T.assert_frozen_have_no_state(state_b.opt_state, state_b.params, prog_b.optimizer.mask)
    head_size = sum(x.size for x in jax.tree.leaves(after_a["head"]))
    state_sizes = sum(x.size for x in jax.tree.leaves(state_b.opt_state))
    assert state_sizes == 2 * head_size + 2  # Adam mu + nu of the head, two int32 counts
    losses = []
    for _ in range(4):
        state_b, m = prog_b.step(state_b, prog_b.global_batch(next(data)))
        losses.append(float(m["loss"]))
    after_b = jax.device_get(state_b.params)
    toy.assert_trees_bitwise_equal(after_b["encoder"], after_a["encoder"], "encoder")
    toy.assert_trees_bitwise_equal(after_b["blocks"], after_a["blocks"], "blocks")
    assert not np.array_equal(after_b["head"]["kernel"], after_a["head"]["kernel"])
    assert T.frozen_state_paths(state_b.opt_state, state_b.params, prog_b.optimizer.mask) == []
    assert int(state_b.step) == 4 and all(map(math.isfinite, losses))


def test_frozen_state_check_detects_state_of_a_frozen_parameter():
    params = {"a": {"kernel": jnp.ones((2, 3))}, "b": {"kernel": jnp.ones((3,))}}
    mask = {"a": {"kernel": True}, "b": {"kernel": False}}
    full_adam_state = optax.adam(1e-3).init(params)  # what a naive (unmasked) optimizer would hold
    assert T.frozen_state_paths(full_adam_state, params, mask) == ["0/mu/b/kernel", "0/nu/b/kernel"]
    with pytest.raises(AssertionError, match="frozen parameters"):
        T.assert_frozen_have_no_state(full_adam_state, params, mask)


def test_partition_merge_roundtrip_and_frozen_bf16_storage():
    params = toy.toy_init_params(jax.random.PRNGKey(0))
    stage = T.StageConfig(
        name="bf16",
        rules=toy.toy_stage_head_only().rules,
        groups=toy.toy_stage_head_only().groups,
        frozen_dtype="bfloat16",
    )
    opt = T.make_optimizer(stage, params)
    trainable, frozen = opt.partition(params)
    assert trainable["encoder"]["kernel"] is None and frozen["head"]["kernel"] is None
    toy.assert_trees_bitwise_equal(opt.merge(trainable, frozen), params)
    cast = opt.cast_frozen(params)
    assert (
        cast["encoder"]["kernel"].dtype == jnp.bfloat16
        and cast["blocks"]["dense"]["kernel"].dtype == jnp.bfloat16
    )
    assert cast["head"]["kernel"].dtype == jnp.float32

    mesh = T.make_mesh({"data": -1}, jax.devices()[:1])
    prog = T.build_program(toy.toy_init_params, toy.toy_loss_fn, stage, mesh)
    state = prog.init(jax.random.PRNGKey(0))
    assert state.params["encoder"]["kernel"].dtype == jnp.bfloat16
    start = jax.device_get(state.params)
    state, m = prog.step(state, prog.global_batch(next(toy.ToyIterator(4))))
    assert bool(m["finite"]) and state.params["head"]["kernel"].dtype == jnp.float32
    toy.assert_trees_bitwise_equal(jax.device_get(state.params)["encoder"], start["encoder"])


# ------------------------------------------------------------------------------------------
# AdamW / schedules parity


def test_adamw_with_warmup_decay_and_clipping_matches_torch():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    params = {
        "a": {"kernel": rng.normal(size=(3, 4)).astype(np.float32)},
        "b": {"bias": rng.normal(size=(5,)).astype(np.float32)},
    }
    lr, wd, eps, warmup, clip = 1e-2, 0.1, 1e-3, 2, 0.5
    stage = T.StageConfig(
        name="t",
        rules=((".*", "g"),),
        groups={"g": {"lr": lr, "warmup_steps": warmup, "weight_decay": wd, "eps": eps}},
        clip_grad_norm=clip,
    )
    opt = T.make_optimizer(stage, params)
    jparams = jax.tree.map(jnp.asarray, params)
    opt_state = opt.init(jparams)
    tparams = [
        torch.tensor(params["a"]["kernel"], requires_grad=True),
        torch.tensor(params["b"]["bias"], requires_grad=True),
    ]
    topt = torch.optim.AdamW(
        tparams, lr=lr, weight_decay=wd, eps=eps
    )  # betas (0.9, 0.999): the defaults
    # transformers.get_constant_schedule_with_warmup's lambda, stepped once per update.
    sched = torch.optim.lr_scheduler.LambdaLR(
        topt, lambda s: s / max(1, warmup) if s < warmup else 1.0
    )
    for _ in range(5):
        grads = {
            "a": {"kernel": 3 * rng.normal(size=(3, 4)).astype(np.float32)},
            "b": {"bias": 3 * rng.normal(size=(5,)).astype(np.float32)},
        }
        updates, opt_state = opt.tx.update(jax.tree.map(jnp.asarray, grads), opt_state, jparams)
        jparams = optax.apply_updates(jparams, updates)
        tparams[0].grad = torch.tensor(grads["a"]["kernel"])
        tparams[1].grad = torch.tensor(grads["b"]["bias"])
        torch.nn.utils.clip_grad_norm_(tparams, clip)
        topt.step()
        sched.step()
        np.testing.assert_allclose(
            np.asarray(jparams["a"]["kernel"]), tparams[0].detach().numpy(), rtol=2e-6, atol=1e-7
        )
        np.testing.assert_allclose(
            np.asarray(jparams["b"]["bias"]), tparams[1].detach().numpy(), rtol=2e-6, atol=1e-7
        )
    # The first update had lr 0 (warm-up from 0), like the reference.
    assert float(opt.schedules["g"](0)) == 0.0


def test_schedules_constant_warmup_and_cosine_values():
    const = T.GroupConfig(lr=2e-5, warmup_steps=4).learning_rate_schedule()
    np.testing.assert_allclose(
        [float(const(s)) for s in range(7)], [0, 0.5e-5, 1e-5, 1.5e-5, 2e-5, 2e-5, 2e-5], rtol=1e-6
    )
    cos = T.GroupConfig(
        lr=1.0, schedule="cosine", warmup_steps=2, decay_steps=6, min_lr_ratio=0.1
    ).learning_rate_schedule()
    expected = (
        [0.0, 0.5]
        + [0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * (s - 2) / 4)) for s in range(2, 7)]
        + [0.1]
    )
    np.testing.assert_allclose([float(cos(s)) for s in range(8)], expected, rtol=1e-6, atol=1e-7)


def test_weight_decay_exclude_regex():
    params = {"w": {"kernel": jnp.ones((2,)), "bias": jnp.ones((2,))}}
    stage = T.StageConfig(
        name="wd",
        rules=((".*", "g"),),
        groups={"g": {"lr": 0.1, "weight_decay": 0.5, "weight_decay_exclude": r".*/bias"}},
    )
    opt = T.make_optimizer(stage, params)
    zero_grads = jax.tree.map(jnp.zeros_like, params)
    updates, _ = opt.tx.update(zero_grads, opt.init(params), params)
    np.testing.assert_allclose(updates["w"]["kernel"], -0.1 * 0.5 * np.ones(2), rtol=1e-6)
    np.testing.assert_array_equal(updates["w"]["bias"], np.zeros(2))


# ------------------------------------------------------------------------------------------
# Gradient accumulation and EMA


def test_gradient_accumulation_equals_the_big_batch_step():
    mesh = T.make_mesh({"data": 2, "fsdp": 2})
    data = [next(it) for it in [toy.ToyIterator(16)] for _ in range(3)]
    finals = {}
    for k in (1, 4):
        stage = toy.toy_stage_all(lr=1e-2, weight_decay=0.01)
        stage = T.StageConfig(
            name=stage.name,
            rules=stage.rules,
            groups=stage.groups,
            grad_accum_steps=k,
            clip_grad_norm=1.0,
        )
        prog = T.build_program(
            toy.toy_init_params, toy.toy_loss_fn, stage, mesh, toy.toy_sharding()
        )
        state = prog.init(jax.random.PRNGKey(0))
        losses = []
        for batch in data:
            state, m = prog.step(state, prog.global_batch(batch))
            losses.append((float(m["loss"]), float(m["grad_norm"]), float(m["mae"])))
        finals[k] = (jax.device_get(state), losses)
    np.testing.assert_allclose(finals[4][1], finals[1][1], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(finals[4][0].params), jax.tree.leaves(finals[1][0].params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert int(finals[4][0].step) == 3


def _masked_loss(params, batch, rng, *, weighted):
    pred = toy.ToyModel().apply({"params": params}, batch["x"])
    mask = batch["mask"][:, None] * jnp.ones_like(pred)
    loss = jnp.sum(mask * jnp.square(pred - batch["y"])) / jnp.sum(mask)
    return loss, ({"loss_weight": jnp.sum(mask)} if weighted else {})


def test_gradient_accumulation_of_a_masked_mean_is_exact_with_loss_weights():
    mesh = T.make_mesh({}, jax.devices()[:1])
    batch = next(toy.ToyIterator(16))
    # Micro-batch i takes rows i, i+4, ...: give the four micro-batches 4, 1, 2 and 3 valid rows.
    batch["mask"] = np.zeros(16, np.float32)
    for i, n in enumerate((4, 1, 2, 3)):
        batch["mask"][[i + 4 * j for j in range(n)]] = 1.0
    results = {}
    for k, weighted in ((1, True), (4, True), (4, False)):
        stage = T.StageConfig(
            name="m", rules=((".*", "g"),), groups={"g": {"lr": 1e-2}}, grad_accum_steps=k
        )
        prog = T.build_program(
            toy.toy_init_params,
            lambda p, b, r: _masked_loss(p, b, r, weighted=weighted),
            stage,
            mesh,
        )
        state, m = prog.step(prog.init(jax.random.PRNGKey(0)), prog.global_batch(batch))
        assert "loss_weight" not in m
        results[k, weighted] = (
            float(m["loss"]),
            float(m["grad_norm"]),
            jax.device_get(state.params),
        )
    exact, accumulated, unweighted = results[1, True], results[4, True], results[4, False]
    np.testing.assert_allclose(accumulated[:2], exact[:2], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(accumulated[2]), jax.tree.leaves(exact[2])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # Without the weights, the mean of per-micro-batch means is a different (biased) loss.
    assert abs(unweighted[0] - exact[0]) > 1e-3 * abs(exact[0])


def test_grad_accum_rejects_indivisible_batch():
    stage = T.StageConfig(
        name="acc", rules=((".*", "g"),), groups={"g": {"lr": 1e-3}}, grad_accum_steps=3
    )
    step = T.make_train_step(toy.toy_loss_fn, T.make_optimizer(stage, _abstract_toy()))
    state = T.init_state(
        toy.toy_init_params(jax.random.PRNGKey(0)),
        T.make_optimizer(stage, _abstract_toy()),
        jax.random.PRNGKey(1),
    )
    with pytest.raises(ValueError, match="batch size 4 is not divisible by grad_accum_steps=3"):
        jax.eval_shape(step, state, next(toy.ToyIterator(4)))


def test_ema_follows_the_trainable_parameters():
    decay = 0.9
    stage = T.StageConfig(
        name="ema",
        rules=toy.toy_stage_head_only().rules,
        groups=toy.toy_stage_head_only().groups,
        ema_decay=decay,
    )
    mesh = T.make_mesh({"data": -1}, jax.devices()[:1])
    prog = T.build_program(toy.toy_init_params, toy.toy_loss_fn, stage, mesh)
    state = prog.init(jax.random.PRNGKey(0))
    assert state.ema["encoder"]["kernel"] is None  # frozen: no EMA copy
    ema = jax.device_get(state.ema["head"])
    data = toy.ToyIterator(4)
    for _ in range(3):
        state, _ = prog.step(state, prog.global_batch(next(data)))
        head = jax.device_get(state.params["head"])
        ema = jax.tree.map(lambda e, p: decay * e + (1 - decay) * p, ema, head)
    for a, b in zip(jax.tree.leaves(jax.device_get(state.ema["head"])), jax.tree.leaves(ema)):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    full = state.ema_params()
    np.testing.assert_array_equal(full["encoder"]["kernel"], state.params["encoder"]["kernel"])
    np.testing.assert_array_equal(full["head"]["kernel"], state.ema["head"]["kernel"])
