"""The experiment runner: prepare data once, train every arm for each seed reusing shared stages,
evaluate every arm on the same episodes, write the results; resumable at stage / evaluation
granularity (layout and keys: :mod:`falcon_jax.experiments.store`).

The expensive steps go through a :class:`Backend` (data collection, tokenizer, one stage, one
evaluation); :class:`RecipeBackend` is the real one, tests inject scripted ones.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

from falcon_jax.experiments import store
from falcon_jax.experiments.spec import TEST_INPUTS, Arm, Experiment, esm_stage
from falcon_jax.recipe.configs_lib import to_jsonable

log = logging.getLogger("falcon_jax.experiments")


class Backend:
    """What the runner delegates. Every method may be slow; none is called twice for one key in
    one run (the runner caches), and finished ones are not called again on a rerun."""

    def prepare(self, config: Any) -> None:
        """Makes the training data of ``config`` exist (``config.prepare``)."""
        raise NotImplementedError

    def tokenizer(self, config: Any, directory: str):
        """The tokenizer of ``config``, kept in ``directory``."""
        raise NotImplementedError

    def train(self, config: Any, stage: str, workdir: str, tokenizer) -> dict:
        """Trains ``config.stages[stage]`` into ``<workdir>/<stage>/checkpoints`` (resuming from
        what is there); returns facts for the completion marker (JSON-able)."""
        raise NotImplementedError

    def evaluate(self, checkpoint: str, eval_config, test_inputs: str, name: str) -> dict:
        """Closed-loop evaluation of the policy in ``checkpoint`` (``evaluate``'s result dict)."""
        raise NotImplementedError

    def esm_quality(self, checkpoint: str, config: Any, stage: str, section: Mapping) -> dict:
        """The ESM's quality on held-out scenes
        (:func:`falcon_jax.experiments.esm_quality.evaluate_esm_quality`'s dict)."""
        raise NotImplementedError


class RecipeBackend(Backend):
    """The real thing: ``sim_data.prepare``, ``recipe.stages.make_tokenizer`` / ``run_stage`` and the
    batched closed loop of ``falcon_jax.policy.evaluate``."""

    def __init__(self, progress: bool = True):
        self.progress = progress

    def prepare(self, config):
        from falcon_jax.recipe import sim_data

        sim_data.prepare(config.prepare, config.data)

    def tokenizer(self, config, directory):
        from falcon_jax.recipe.stages import make_tokenizer

        return make_tokenizer(config, directory)

    def train(self, config, stage, workdir, tokenizer):
        from falcon_jax.recipe.stages import run_stage

        result = run_stage(config, stage, workdir, tokenizer)
        return dict(step=int(result.state.step), resumed_from=result.resumed_from)

    def evaluate(self, checkpoint, eval_config, test_inputs, name):
        from falcon_jax.policy.evaluate import PolicyActor, evaluate
        from falcon_jax.policy.policy import FalconPolicy

        policy = FalconPolicy.from_checkpoint(checkpoint, execution=eval_config.execution)
        policy = with_test_inputs(policy, test_inputs)
        return evaluate(
            PolicyActor(policy),
            policy.params,
            eval_config,
            None,
            tokenize=policy.tokenize,
            progress=self.progress,
            name=name,
        )

    def esm_quality(self, checkpoint, config, stage, section):
        from falcon_jax.experiments.esm_quality import evaluate_esm_quality

        return evaluate_esm_quality(checkpoint, config, stage, section)


def with_test_inputs(policy, test_inputs: str):
    """``policy`` feeding the ESM what ``test_inputs`` names (:data:`TEST_INPUTS`): a new
    FalconPolicy over the same model, parameters and preprocessing with ``use_depth`` /
    ``use_camera`` replaced (a model trained with a condition also runs without it)."""
    from falcon_jax.policy.policy import FalconPolicy

    wanted = TEST_INPUTS[test_inputs]
    if wanted is None:
        return policy
    inputs = dataclasses.replace(policy.inputs, use_depth=wanted[0], use_camera=wanted[1])
    return FalconPolicy(
        policy.model_config,  # already in its serving layout: serving_config is idempotent
        policy.params,
        policy.tokenizer,
        inputs,
        policy.execution,
        dataset=policy.dataset,
        cache_esm_tokens=policy.cache_esm_tokens,
        cache_features=policy.cache_features,
    )


@dataclasses.dataclass
class RunCounts:
    """What one run did (tests count it; the log reports it)."""

    prepared: int = 0
    trained: list = dataclasses.field(default_factory=list)  # stage dirs trained by this run
    # one entry per (arm, seed, stage) found finished (also when this run trained it earlier)
    reused: list = dataclasses.field(default_factory=list)
    evaluated: list = dataclasses.field(default_factory=list)  # (arm, seed) evaluated
    esm_evaluated: list = dataclasses.field(default_factory=list)  # (arm, seed) ESM measured
    eval_reused: list = dataclasses.field(default_factory=list)  # (arm, seed) found finished


def seeded(config: Any, seed: int, workdir: str) -> Any:
    """A copy of an arm's config for one seed, its data kept under ``<workdir>/data``."""
    c = copy.deepcopy(config)
    c.seed = int(seed)
    c.data.data_dir = os.path.join(workdir, "data", "store")
    if c.get("prepare"):
        c.prepare.rlds_dir = os.path.join(workdir, "data", "sim")
    return c


def _upstream_stage(source: str, config: Any) -> str | None:
    """The stage an ``init_from`` source reads, or ``None`` when it reads a path. The recipe's
    rule for ``a|b|…`` alternatives (``recipe._resolve_source``): the first that applies —
    ``$field`` when ``config.<field>`` is set (a path), ``stage:<name>`` when ``<name>`` is in
    ``run_stages`` or it is the last alternative, any other text (a path)."""
    run_stages = tuple(config.run_stages)
    options = [o for o in source.split("|") if o]
    for i, option in enumerate(options):
        if option.startswith("$"):
            if config.get(option[1:], ""):
                return None
        elif option.startswith("stage:"):
            name = option[len("stage:") :]
            if name in run_stages or i == len(options) - 1:
                return name
        else:
            return None
    return None


@dataclasses.dataclass(frozen=True)
class StagePlan:
    """One stage of one (arm, seed): its key, directory and the config it trains with (``init_from``
    rewritten to the upstream stages' keyed checkpoint directories)."""

    name: str
    key: str
    directory: str
    config: Any
    doc: Mapping

    @property
    def checkpoints(self) -> str:
        return os.path.join(self.directory, self.name, "checkpoints")

    @property
    def marker(self) -> str:
        return os.path.join(self.directory, store.COMPLETE)


def plan_stages(config: Any, workdir: str, tokenizer_key: str) -> list[StagePlan]:
    """The keyed stages of ``config.run_stages`` in order."""
    plans: dict[str, StagePlan] = {}
    run_stages = list(config.run_stages)
    out = []
    for name in run_stages:
        c = copy.deepcopy(config)
        entries = [dict(to_jsonable(e)) for e in c.stages[name].get("init_from", [])]
        upstream = {}
        for i, entry in enumerate(entries):
            up = _upstream_stage(str(entry["source"]), config)
            if up is None:
                continue
            if up not in plans:
                raise ValueError(
                    f"stages.{name}.init_from[{i}] reads stage {up!r}, which does not run before "
                    f"it (run_stages {run_stages})"
                )
            upstream[i] = plans[up].key
            entry["source"] = plans[up].checkpoints
        doc = store.stage_doc(config, name, upstream, tokenizer_key)
        key = store.digest(doc)
        c.stages[name].init_from = entries
        plan = StagePlan(name, key, os.path.join(workdir, "stages", f"{name}-{key}"), c, doc)
        plans[name] = plan
        out.append(plan)
    return out


def eval_key(policy_key: str, eval_section: Mapping, test_inputs: str) -> str:
    return store.digest(dict(policy=policy_key, eval=eval_section, test_inputs=test_inputs))


def run_experiment(
    experiment: Experiment,
    seeds: Sequence[int],
    workdir: str,
    *,
    backend: Backend | None = None,
    counts: RunCounts | None = None,
) -> dict:
    """Runs (or continues) ``experiment`` for ``seeds``; writes ``<workdir>/<name>/results.*``.

    Returns:
      the results document (also ``results.json``): per arm and seed the evaluation result, the
      summary with both intervals, and provenance.
    """
    from falcon_jax.experiments.report import write_experiment_results
    from falcon_jax.policy.evaluate import EvalConfig

    backend = backend or RecipeBackend()
    counts = counts if counts is not None else RunCounts()
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and non-empty, got {seeds}")
    t0 = time.time()
    prepared: set = set()
    tokenizers: dict = {}
    per_arm: dict[str, dict[int, dict]] = {a.name: {} for a in experiment.arms}
    stage_keys: dict[str, dict[int, dict]] = {a.name: {} for a in experiment.arms}
    esm_results: dict[str, dict[int, dict]] = {a.name: {} for a in experiment.arms}
    eval_config = EvalConfig.from_dict(experiment.eval)
    for seed in seeds:
        for arm in experiment.arms:
            config = seeded(arm.config, seed, workdir)
            data_key = store.digest(to_jsonable(config.get("prepare")))
            if config.get("prepare") and data_key not in prepared:
                log.info("[experiments] preparing data (%s)", data_key)
                backend.prepare(config)
                counts.prepared += 1
                prepared.add(data_key)
            tok_key = store.digest(store.tokenizer_doc(config))
            if tok_key not in tokenizers:
                tokenizers[tok_key] = backend.tokenizer(
                    config, os.path.join(workdir, "tokenizers", tok_key)
                )
            plans = plan_stages(config, workdir, tok_key)
            for plan in plans:
                _run_stage(plan, tokenizers[tok_key], backend, counts, arm, seed)
            stage_keys[arm.name][seed] = {p.name: p.key for p in plans}
            esm_plan = next((p for p in plans if p.name == esm_stage(config)), None)
            if experiment.esm_quality and esm_plan is not None:
                esm_results[arm.name][seed] = _measure_esm(
                    experiment, arm, seed, esm_plan, workdir, backend, counts
                )
            per_arm[arm.name][seed] = _evaluate_arm(
                experiment, arm, seed, plans[-1], eval_config, workdir, backend, counts
            )
    doc = write_experiment_results(
        experiment,
        seeds,
        per_arm,
        stage_keys,
        workdir,
        seconds=time.time() - t0,
        esm_results=esm_results,
    )
    log.info(
        "[experiments] %s: trained %d stages (reused %d), evaluated %d (reused %d)",
        experiment.name,
        len(counts.trained),
        len(counts.reused),
        len(counts.evaluated),
        len(counts.eval_reused),
    )
    return doc


def _run_stage(plan: StagePlan, tokenizer, backend: Backend, counts: RunCounts, arm: Arm, seed):
    if store.read_json(plan.marker) is not None:
        log.info("[experiments] %s seed %d: %s finished (%s)", arm.name, seed, plan.name, plan.key)
        counts.reused.append(plan.directory)
        return
    log.info("[experiments] %s seed %d: training %s (%s)", arm.name, seed, plan.name, plan.key)
    t0 = time.time()
    info = backend.train(plan.config, plan.name, plan.directory, tokenizer)
    # Last: the marker says the stage is finished (a kill before it resumes the stage).
    store.write_json_atomic(
        dict(stage=plan.name, key=plan.key, doc=plan.doc, seconds=time.time() - t0, info=info),
        plan.marker,
    )
    counts.trained.append(plan.directory)


def _evaluate_arm(
    experiment: Experiment,
    arm: Arm,
    seed: int,
    policy: StagePlan,
    eval_config,
    workdir: str,
    backend: Backend,
    counts: RunCounts,
) -> dict:
    key = eval_key(policy.key, experiment.eval, arm.test_inputs)
    path = os.path.join(workdir, "evals", f"{key}.json")
    stored = store.read_json(path)
    if stored is not None and stored.get("key") == key:
        counts.eval_reused.append((arm.name, seed))
        return stored["result"]
    log.info("[experiments] %s seed %d: evaluating (%s)", arm.name, seed, arm.test_inputs)
    result = backend.evaluate(policy.checkpoints, eval_config, arm.test_inputs, arm.name)
    store.write_json_atomic(
        dict(key=key, policy=policy.key, test_inputs=arm.test_inputs, result=result), path
    )
    counts.evaluated.append((arm.name, seed))
    return result


def _measure_esm(
    experiment: Experiment,
    arm: Arm,
    seed: int,
    plan: StagePlan,
    workdir: str,
    backend: Backend,
    counts: RunCounts,
) -> dict:
    """The ESM quality of one pre-trained ESM, stored under ``evals/esm-<key>.json`` (one per ESM
    stage and measurement settings: arms sharing the ESM share it)."""
    key = store.digest(dict(esm_stage=plan.key, esm_quality=experiment.esm_quality))
    path = os.path.join(workdir, "evals", f"esm-{key}.json")
    stored = store.read_json(path)
    if stored is not None and stored.get("key") == key:
        return stored["result"]
    log.info("[experiments] %s seed %d: measuring the ESM (%s)", arm.name, seed, plan.key)
    result = backend.esm_quality(plan.checkpoints, plan.config, plan.name, experiment.esm_quality)
    store.write_json_atomic(dict(key=key, esm_stage=plan.key, result=result), path)
    counts.esm_evaluated.append((arm.name, seed))
    return result
