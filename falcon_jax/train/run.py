"""``run_training``: one call from a config to a trained, checkpointed state (what train.py calls).

The config is a plain nested dict (or an ``ml_collections.ConfigDict``); this function reads only
its own sections and leaves the rest (``model``, ``data``, ...) to the caller:

=================  ==========================================================================
``seed``           int, default 0: parameter init, per-step rng, data order
``mesh``           :class:`~falcon_jax.train.sharding.MeshConfig` fields
``sharding``       :class:`~falcon_jax.train.sharding.ShardingConfig` fields
``stage``          :class:`~falcon_jax.train.optim.StageConfig` fields
``train``          :class:`~falcon_jax.train.loop.LoopConfig` fields
``checkpoint``     :class:`~falcon_jax.train.checkpoints.CheckpointConfig` fields
``init``           list of :class:`~falcon_jax.train.checkpoints.ParamSource` dicts (fresh runs only)
``distributed``    :func:`~falcon_jax.train.sharding.maybe_initialize_distributed` fields
``resume_ignore``  regexes of config keys allowed to differ on resume (e.g. ``train/num_steps``)
=================  ==========================================================================

Resume semantics: if ``<workdir>/checkpoints`` holds a finalised step, the run resumes from the
latest one (train state, data-iterator position), after checking that the stored config equals
this one; parameter sources in ``init`` are then ignored (the checkpoint already holds the
parameters). A fresh run initialises parameters, overwrites the listed subtrees from ``init``, and
starts at step 0.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import jax

from falcon_jax.train import sharding as sharding_lib
from falcon_jax.train.checkpoints import (
    CheckpointConfig,
    Checkpointer,
    LoadReport,
    ParamSource,
    check_resume_config,
    jsonable,
    load_params,
)
from falcon_jax.train.loop import LoopConfig, train_loop
from falcon_jax.train.metrics import MetricWriter
from falcon_jax.train.optim import StageConfig
from falcon_jax.train.program import InitParamsFn, TrainProgram, build_program
from falcon_jax.train.step import LossFn, TrainState
from falcon_jax.tree import plain

log = logging.getLogger("falcon_jax.train")


@dataclasses.dataclass
class RunResult:
    """Attributes:
    program: the compiled stage.
    state: the final train state (``None`` for a dry run).
    resumed_from: the checkpoint step the run resumed from, or ``None``.
    load_report: what a fresh run loaded from ``init`` sources, or ``None``.
    dry_run_report: the shardings table of a dry run, or ``None``.
    """

    program: TrainProgram
    state: TrainState | None
    resumed_from: int | None = None
    load_report: LoadReport | None = None
    dry_run_report: str | None = None


def plain_config(config: Any) -> dict:
    """A ConfigDict / dataclass / mapping as JSON-normalised nested dicts (the stored form)."""
    return jsonable(plain(config))


def run_training(
    config: Any,
    *,
    init_params: InitParamsFn,
    loss_fn: LossFn,
    make_train_iterator: Callable[..., Iterator],
    workdir: str,
    assets: Mapping[str, Any] | None = None,
    param_sources: Sequence[ParamSource] | None = None,
    dry_run: bool = False,
    allow_config_mismatch: bool = False,
    devices: Sequence[Any] | None = None,
) -> RunResult:
    """Builds the mesh and the stage program, resumes or initialises, trains, checkpoints.

    Args:
      config: see the module docstring.
      init_params: ``rng -> params`` of the model.
      loss_fn: ``(params, batch, rng) -> (loss, metrics)``.
      make_train_iterator: ``(seed=, process_index=, process_count=) -> iterator`` of this
        process's numpy batches, with ``get_state()`` / ``set_state()``.
      workdir: ``checkpoints/`` and ``tensorboard/`` go here.
      assets: JSON documents stored with every checkpoint next to the config (normalisation
        statistics, tokenizer description, ...).
      param_sources: overrides ``config["init"]``.
      dry_run: build everything abstractly, print the shardings table, allocate nothing.
      allow_config_mismatch: resume even if the stored config differs (the diff is logged).
      devices: mesh devices (default: all).
    """
    cfg = plain_config(config)
    sharding_lib.maybe_initialize_distributed(cfg.get("distributed"))
    mesh = sharding_lib.make_mesh(cfg.get("mesh"), devices)
    stage = StageConfig.from_dict(cfg["stage"])
    program = build_program(
        init_params,
        loss_fn,
        stage,
        mesh,
        sharding_lib.ShardingConfig.from_dict(cfg.get("sharding", {})),
    )
    sizes = program.optimizer.group_sizes(program.abstract_state.params)
    log.info(
        "stage %r on mesh %s: %s",
        stage.name,
        dict(mesh.shape),
        ", ".join(
            f"{g}={n:,} ({'frozen' if stage.groups[g] is None else 'trained'})"
            for g, n in sizes.items()
        ),
    )
    if dry_run:
        return RunResult(
            program=program, state=None, dry_run_report=program.describe(print_fn=None)
        )

    loop_config = LoopConfig.from_dict(cfg["train"])
    checkpointer = Checkpointer(
        os.path.join(workdir, "checkpoints"), CheckpointConfig.from_dict(cfg.get("checkpoint", {}))
    )
    seed = int(cfg.get("seed", 0))
    data_iter = make_train_iterator(
        seed=seed, process_index=jax.process_index(), process_count=jax.process_count()
    )
    rng = jax.random.PRNGKey(seed)
    result = RunResult(program=program, state=None)

    latest = checkpointer.latest_step()
    if latest is not None:
        stored = checkpointer.restore_assets(latest).get("config")
        diff = check_resume_config(
            stored,
            cfg,
            allow_mismatch=allow_config_mismatch,
            ignore=tuple(cfg.get("resume_ignore", ())),
            where=str(checkpointer.step_directory(latest)),
        )
        if diff:
            log.warning("resuming despite config differences:\n%s", "\n".join(diff))
        restored = checkpointer.restore(program.abstract_state, latest)
        state = restored.state
        if restored.data_state is not None:
            data_iter.set_state(restored.data_state)
        else:
            log.warning(
                "checkpoint %d holds no data-iterator state; the data stream restarts", latest
            )
        result.resumed_from = latest
        log.info("resumed from %s", checkpointer.step_directory(latest))
    else:
        sources = param_sources
        if sources is None:
            sources = [ParamSource.from_dict(d) for d in cfg.get("init", ())]
        if sources:
            # Loaded into the abstract tree first; the parameters the sources leave are the fresh
            # init(rng) ones, as without sources, and only their draws are compiled and run.
            params, report = load_params(program.abstract_state.params, sources)
            state = program.init_from_params(params, rng)
            result.load_report = report
            log.info(report.summary())
        else:
            state = program.init(rng)

    writer = MetricWriter(os.path.join(workdir, "tensorboard"))
    try:
        state = train_loop(
            program,
            state,
            data_iter,
            loop_config,
            checkpointer=checkpointer,
            assets={"config": cfg, **dict(assets or {})},
            writer=writer,
        )
    finally:
        writer.close()
        checkpointer.close()
    result.state = state
    return result
