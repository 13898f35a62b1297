"""Multi-stage recipes: ``train.py`` runs ``config.run_stages`` in order, each in its own workdir.

    <workdir>/
        tokenizer.json            one tokenizer for every stage (and for evaluation)
        <stage>/checkpoints/      orbax checkpoints of that stage (params, optimizer, data position,
                                  assets: config, normalisation statistics, tokenizer, model config,
                                  inputs — what serving replays)
        <stage>/tensorboard/      event files

A stage resumes from its latest checkpoint when there is one (a finished stage returns at once),
otherwise initialises its parameters and overwrites the subtrees listed in ``init_from`` with the
weights of an earlier stage (``"stage:<name>"``) or any checkpoint directory.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from typing import Any

from falcon_jax.recipe.configs_lib import to_jsonable
from falcon_jax.tree import check_keys

log = logging.getLogger("falcon_jax.train")


# ----------------------------------------------------------------------------- tokenizer


def training_instructions(config: Any) -> list[str]:
    """Every instruction of the training stores of ``config.data`` (for word-level tokenizers)."""
    from falcon_jax.data import DataConfig, resolve_mix
    from falcon_jax.data.store import EpisodeStore, available_splits, store_path

    data = DataConfig.from_dict(to_jsonable(config.data))
    names = [e.name for e in data.datasets]
    if data.mix:
        names += [name for name, _ in resolve_mix(data.mix)]
    texts: list[str] = []
    for name in names:
        for split in available_splits(data.data_dir, name):
            texts += EpisodeStore(store_path(data.data_dir, name, split), dataset=name).language
    return texts


def checkpoint_tokenizer(checkpoint: str):
    """The ``tokenizer`` asset of the latest step of ``checkpoint`` (a stage's ``checkpoints/``
    or a converted checkpoint), rebuilt."""
    from falcon_jax.models.vlm.tokenizer import tokenizer_from_dict
    from falcon_jax.train.checkpoints import checkpoint_assets

    step, assets = checkpoint_assets(checkpoint)
    if "tokenizer" not in assets:
        raise ValueError(
            f"config.tokenizer.path {checkpoint!r} step {step}: the checkpoint has no "
            "'tokenizer' asset (convert it with `python -m falcon_jax.convert vla ... --tokenizer`)"
        )
    return tokenizer_from_dict(assets["tokenizer"])


def make_tokenizer(config: Any, workdir: str):
    """The run's tokenizer: loaded from ``<workdir>/tokenizer.json`` if present, else built from
    ``config.tokenizer`` (``kind="kosmos2"``: the Kosmos-2 sentencepiece model at ``path``;
    ``kind="checkpoint"``: the tokenizer asset of the checkpoint at ``path`` (fine-tuning);
    ``kind="word"``: a word-level vocabulary over the training instructions and ``corpus``)."""
    from falcon_jax.models.vlm.tokenizer import Kosmos2Tokenizer, WordTokenizer, tokenizer_from_dict

    path = os.path.join(workdir, "tokenizer.json")
    if os.path.exists(path):
        with open(path) as f:
            return tokenizer_from_dict(json.load(f))
    tc = to_jsonable(config.tokenizer)
    kind = tc.get("kind", "word")
    if kind == "kosmos2":
        if not tc.get("path"):
            raise ValueError(
                "config.tokenizer.path must point to Kosmos-2's sentencepiece.bpe.model"
            )
        tok = Kosmos2Tokenizer.from_file(tc["path"])
    elif kind == "checkpoint":  # the tokenizer a checkpoint was trained / converted with
        tok = checkpoint_tokenizer(tc.get("path", ""))
    elif kind == "word":
        corpus = list(tc.get("corpus", ())) + training_instructions(config)
        # The prompt's own words must be in the vocabulary: build it from the trained template.
        template = to_jsonable(config.data).get("prompt_template")
        tok = (
            WordTokenizer.from_instructions(corpus, template=template)
            if template
            else WordTokenizer.from_instructions(corpus)
        )
    else:
        raise ValueError(
            f"config.tokenizer.kind must be 'kosmos2', 'checkpoint' or 'word', got {kind!r}"
        )
    vocab = int(config.model.vlm.text.vocab_size)
    if tok.vocab_size > vocab:
        raise ValueError(
            f"tokenizer has {tok.vocab_size} ids but config.model.vlm.text.vocab_size is {vocab}; "
            "raise the model's vocabulary or shrink the corpus"
        )
    os.makedirs(workdir, exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(tok.to_dict(), f)
    os.replace(tmp, path)  # atomic: a crash never leaves a half-written tokenizer
    return tok


# ----------------------------------------------------------------------------- stages


def _resolve_source(spec: str, config: Any) -> str:
    """``"a|b|…"``: the first alternative that applies — ``$field`` when ``config.<field>`` is
    set, ``stage:<name>`` when ``<name>`` is one of ``config.run_stages``, any other text as is;
    the last alternative is required (an unset ``$field`` is an error, a ``stage:`` is taken)."""
    options = [o for o in spec.split("|") if o]
    for i, option in enumerate(options):
        if option.startswith("$"):
            value = config.get(option[1:], "")
            if value:
                return value
        elif option.startswith("stage:") and i < len(options) - 1:
            if option[len("stage:") :] in tuple(config.get("run_stages", ())):
                return option
        else:
            return option
    fields = " or ".join(f"--config.{o[1:]}" for o in options if o.startswith("$"))
    raise ValueError(
        f"init_from source {spec!r}: set {fields} "
        "(e.g. an ESM converted with `python -m falcon_jax.convert esm`)"
    )


def _param_sources(config: Any, name: str, workdir: str, init_params=None) -> list:
    """The stage's ``init_from`` entries as ParamSources. An entry names what it copies either by
    ``components`` (``falcon_jax.models.components``: the subtrees they have in this stage's model,
    whose ``init_params`` resolves them) or by ``paths`` (subtree prefixes; ``""`` = everything)."""
    import jax

    from falcon_jax.models import components
    from falcon_jax.train.checkpoints import ParamSource

    stage = config.stages[name]
    abstract = None
    sources = []
    for i, entry in enumerate(stage.get("init_from", ())):
        entry = to_jsonable(entry)
        where = f"stages.{name}.init_from[{i}]"
        check_keys(entry, ("source", "paths", "components", "subtrees"), where)
        src = _resolve_source(entry["source"], config)
        if src.startswith("stage:"):
            ckpt = os.path.join(workdir, src[len("stage:") :], "checkpoints")
        else:
            ckpt = src
        if not os.path.isdir(ckpt):
            raise FileNotFoundError(
                f"stage {name!r} init_from[{i}]: no checkpoint directory {ckpt!r} (source {entry['source']!r})"
            )
        if "components" in entry:
            if abstract is None:
                abstract = jax.eval_shape(init_params, jax.random.PRNGKey(0))
            prefixes = components.subtree_prefixes(entry["components"], abstract, where)
            subtrees = {p: p for p in prefixes}
        else:
            subtrees = entry.get("subtrees") or {p: p for p in entry.get("paths", ("",))}
        sources.append(ParamSource(subtrees=subtrees, checkpoint=ckpt, name=src))
    return sources


def derived_data_fields(stage: Any, model_config) -> dict:
    """The ``config.data`` fields a stage's model and settings determine
    (:data:`~falcon_jax.recipe.configs_lib.DERIVED_DATA_FIELDS`): the stage's global batch, the model's
    window, chunk, image size and views, and depth / cameras when the model (or ESM pre-training,
    which learns them) reads them."""
    mc = model_config
    esm_pretrain = stage["kind"] == "esm_pretrain"
    s = int(mc.image_size)
    return {
        "batch_size": int(stage["batch_size"]),
        "window": int(mc.window),
        "chunk": int(mc.head.chunk),
        "image_size": [s, s],
        "views": ["primary"] + (["wrist"] if mc.use_wrist and not esm_pretrain else []),
        "load_depth": esm_pretrain or (mc.esm is not None and bool(mc.esm_depth)),
        "load_camera": esm_pretrain or (mc.esm is not None and bool(mc.esm_camera)),
    }


def stage_data_config(config: Any, name: str, model_config) -> dict:
    """``config.data`` with the fields stage ``name`` and its model determine (per-process batch).

    Raises:
      ValueError: an unknown stage; ``config.data`` sets a derived field to a value other than the
        derived one (naming both fields); or the batch does not split over the processes.
    """
    import jax

    from falcon_jax.recipe.configs_lib import DERIVED_DATA_FIELDS

    if name not in config.stages:
        raise ValueError(f"unknown stage {name!r}; config.stages has {sorted(config.stages)}")
    data = dict(to_jsonable(config.data))
    derived = derived_data_fields(config.stages[name], model_config)
    for key, value in derived.items():
        if key in data and to_jsonable(data[key]) != value:
            source = DERIVED_DATA_FIELDS[key].replace("<stage>", name)
            raise ValueError(
                f"config.data.{key} = {to_jsonable(data[key])!r} disagrees with {source} "
                f"(gives {value!r}); data.{key} follows {source}: leave it out of config.data"
            )
    data.update(derived)
    if derived["batch_size"] % jax.process_count():
        raise ValueError(
            f"batch_size {derived['batch_size']} is not divisible by {jax.process_count()} processes"
        )
    data["batch_size"] = derived["batch_size"] // jax.process_count()
    return data


def _sharding(config: Any) -> dict:
    from falcon_jax.models.components import SCANNED_STACKS, prefix_regex

    sharding = dict(to_jsonable(config.get("sharding", {})))
    sharding.setdefault("scanned", [prefix_regex(p) for p in SCANNED_STACKS])
    return sharding


def trainer_config(config: Any, name: str, stage: Any, model_config=None) -> dict:
    """The generic trainer's config dict for one stage.

    With ``model_config`` (the stage's FalconConfig) the trainer gets the analytic model FLOPs of a
    step for MFU (``falcon_jax.models.cost``), which unlike XLA's count sees all scanned layers.
    """
    from falcon_jax.models.cost import stage_model_flops
    from falcon_jax.recipe.task import stage_config

    train = {
        "num_steps": int(stage["steps"]),
        "log_every": int(config.get("log_every", 50)),
        "progress_bar": bool(config.get("progress_bar", True)),
    }
    if model_config is not None:
        flops = stage_model_flops(
            model_config,
            stage,
            batch=int(stage["batch_size"]),
            text_len=int(config.data.text_length),
        )
        if flops:
            train["model_flops_per_step"] = float(flops)
    return {
        "seed": int(config.get("seed", 0)),
        "mesh": to_jsonable(config.get("mesh", {})),
        "sharding": _sharding(config),
        "stage": stage_config(name, to_jsonable(stage)),
        "train": train,
        "checkpoint": to_jsonable(config.get("checkpoint", {})),
        "resume_ignore": [
            "train/num_steps",
            "train/progress_bar",
            "train/log_every",
            "train/model_flops_per_step",
            "stage_spec/steps",
        ],
        # Provenance of the run (stored with the checkpoint, checked on resume).
        "model": to_jsonable(config.model),
        "data": to_jsonable(config.data),
        "loss": to_jsonable(config.get("loss", {})),
        "stage_spec": to_jsonable(stage),
    }


def run_stage(
    config: Any,
    name: str,
    workdir: str,
    tokenizer,
    *,
    dry_run: bool = False,
    allow_config_mismatch: bool = False,
):
    """Trains one stage of ``config`` under ``<workdir>/<name>``; returns the trainer's RunResult."""
    from falcon_jax.data import make_dataset
    from falcon_jax.data.inputs import INPUTS_ASSET, inputs_from_data_config
    from falcon_jax.recipe.task import build_task
    from falcon_jax.train import run_training

    if name not in config.stages:
        raise ValueError(f"unknown stage {name!r}; config.stages has {sorted(config.stages)}")
    stage = config.stages[name]
    task = build_task(config, name)
    tcfg = trainer_config(config, name, stage, task.model_config)
    data_cfg = stage_data_config(config, name, task.model_config)
    # The checkpoint's assets; what they record of the data exists only once the iterator is built,
    # which run_training does before it first saves (a dry run builds neither).
    assets: dict = {
        "tokenizer": tokenizer.to_dict(),
        "model_config": to_jsonable(task.model_config),
    }

    def make_train_iterator(seed, process_index, process_count):
        it, info = make_dataset(
            data_cfg, tokenizer, seed=seed, process_index=process_index, process_count=process_count
        )
        assets["statistics"] = info.statistics
        assets["data_info"] = {"names": info.names, "weights": info.weights, "report": info.report}
        if stage["kind"] != "esm_pretrain":  # what serving replays (FalconPolicy.from_checkpoint)
            assets[INPUTS_ASSET] = inputs_from_data_config(
                data_cfg, task.model_config, info.statistics
            ).to_dict()
        return it

    return run_training(
        tcfg,
        init_params=task.init_params,
        loss_fn=task.loss_fn,
        make_train_iterator=make_train_iterator,
        workdir=os.path.join(workdir, name),
        assets=assets,
        param_sources=None if dry_run else _param_sources(config, name, workdir, task.init_params),
        dry_run=dry_run,
        allow_config_mismatch=allow_config_mismatch,
    )


def run_recipe(
    config: Any,
    workdir: str,
    *,
    stages: Sequence[str] | None = None,
    dry_run: bool = False,
    allow_config_mismatch: bool = False,
) -> dict:
    """Runs ``stages`` (default ``config.run_stages``) in order. Returns ``{stage: RunResult}``."""
    stages = list(stages or config.run_stages)
    unknown = [s for s in stages if s not in config.stages]
    if unknown:
        raise ValueError(f"unknown stages {unknown}; config.stages has {sorted(config.stages)}")
    if config.get("prepare") and not dry_run:
        from falcon_jax.recipe import sim_data

        sim_data.prepare(config.prepare, config.data)
    os.makedirs(workdir, exist_ok=True)
    # A dry run builds no data iterator, so it needs no tokenizer (nor the files one reads).
    tokenizer = None if dry_run else make_tokenizer(config, workdir)
    results = {}
    for name in stages:
        log.info("=== stage %s (%s) ===", name, config.stages[name]["kind"])
        results[name] = run_stage(
            config,
            name,
            workdir,
            tokenizer,
            dry_run=dry_run,
            allow_config_mismatch=allow_config_mismatch,
        )
    return results
