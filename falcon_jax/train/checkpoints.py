"""Checkpoints: orbax ``CheckpointManager`` items, resume, config checks, params-only loading.

Layout of ``<directory>/<step>/`` (one orbax step directory; async save, atomic finalisation):

- ``params/``       the full parameter tree (orbax PyTree; inference-ready, loadable alone);
- ``train_state/``  ``{step, opt_state, ema?, rng}``;
- ``data_state/``   ``process_<i>-of-<n>.json``: each process's data-iterator ``get_state()``;
- ``assets/assets.json``  named JSON documents (config, normalisation statistics, tokenizer, ...).

Params live apart from the optimizer state so that a new stage (new trainable set, new optimizer
structure) or an inference job reads ``params/`` alone (:func:`load_params`).

Atomicity: orbax writes a step into ``<step>.orbax-checkpoint-tmp-*`` and renames it only after
every item is complete, so a crash mid-save leaves a temporary directory that is ignored (and
cleaned up by the next manager) and never replaces the last good step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

from falcon_jax.train import paths as paths_lib
from falcon_jax.train.step import TrainState
from falcon_jax.tree import FromDict, check_keys

PARAMS, TRAIN_STATE, DATA_STATE, ASSETS = "params", "train_state", "data_state", "assets"


class _DropBenignOrbaxWarnings(logging.Filter):
    """Orbax warns on two reads this module does on purpose: a step's ``params/`` item read on its
    own has no ``_CHECKPOINT_METADATA`` (that file belongs to the step directory one level up),
    and a manager opened read-only says so. Neither is a problem worth a user's attention."""

    BENIGN = ("Metadata file does not exist", "Given directory is read only")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(b in message for b in self.BENIGN)


@contextlib.contextmanager
def _quiet_orbax():
    absl_logger = logging.getLogger("absl")  # orbax logs through absl's Python logger
    quiet = _DropBenignOrbaxWarnings()
    absl_logger.addFilter(quiet)
    try:
        yield
    finally:
        absl_logger.removeFilter(quiet)


@contextlib.contextmanager
def _item_checkpointer():
    """A ``PyTreeCheckpointer`` for one item directory of a step (params-only loading)."""
    with _quiet_orbax(), ocp.PyTreeCheckpointer() as ckptr:
        yield ckptr


class CheckpointMismatchError(ValueError):
    """A checkpoint's tree does not match the tree it is restored into."""


class ConfigMismatchError(ValueError):
    """The run's config differs from the config stored in the checkpoint it resumes."""


class ParamLoadError(ValueError):
    """A params-only load would leave target parameters unfilled, or fill them wrongly."""


# ----------------------------------------------------------------------------------------------
# Per-process data-iterator state (orbax's JSON handler writes on the primary host only, but every
# process has its own iterator position).


class DataStateHandler(ocp.CheckpointHandler):
    """Writes/reads ``process_<i>-of-<n>.json`` holding this process's iterator state."""

    @staticmethod
    def _file(directory: epath.Path) -> epath.Path:
        return (
            epath.Path(directory) / f"process_{jax.process_index()}-of-{jax.process_count()}.json"
        )

    def save(self, directory: epath.Path, args: DataStateSave):
        state = args.state
        if isinstance(state, (bytes, bytearray)):
            doc = {"format": "bytes", "state": bytes(state).decode("utf-8")}
        else:
            doc = {"format": "json", "state": state}
        self._file(directory).write_text(json.dumps(doc))

    def restore(self, directory: epath.Path, args: DataStateRestore | None = None):
        del args
        path = self._file(directory)
        if not path.exists():
            present = sorted(p.name for p in epath.Path(directory).iterdir())
            raise FileNotFoundError(
                f"data state {path} not found (present: {present}); was the checkpoint written by a "
                f"different number of processes?"
            )
        doc = json.loads(path.read_text())
        return doc["state"].encode("utf-8") if doc["format"] == "bytes" else doc["state"]

    def metadata(self, directory: epath.Path):
        return None


@ocp.args.register_with_handler(DataStateHandler, for_save=True)
@dataclasses.dataclass
class DataStateSave(ocp.args.CheckpointArgs):
    state: Any


@ocp.args.register_with_handler(DataStateHandler, for_restore=True)
@dataclasses.dataclass
class DataStateRestore(ocp.args.CheckpointArgs):
    pass


# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CheckpointConfig(FromDict):
    """Attributes:
    save_every: save when ``step % save_every == 0`` (and at the end of training).
    max_to_keep: keep the newest k steps (``None`` = all).
    keep_period: additionally keep every step divisible by this (``None`` = off).
    async_save: write in a background thread (the step blocks only for the device->host copy).
    """

    save_every: int = 1000
    max_to_keep: int | None = 3
    keep_period: int | None = None
    async_save: bool = True

    def __post_init__(self):
        if self.save_every < 1:
            raise ValueError(f"CheckpointConfig.save_every: expected >= 1, got {self.save_every}")
        if self.max_to_keep is not None and self.max_to_keep < 1:
            raise ValueError(
                f"CheckpointConfig.max_to_keep: expected None or >= 1, got {self.max_to_keep}"
            )


@dataclasses.dataclass
class Restored:
    """What :meth:`Checkpointer.restore` returns."""

    step: int
    state: TrainState
    data_state: Any  # None when the checkpoint holds none (or it was not asked for)
    assets: dict


def _train_state_item(state: TrainState) -> dict:
    item = {"step": state.step, "opt_state": state.opt_state, "rng": state.rng}
    if state.ema is not None:
        item["ema"] = state.ema
    return item


def jsonable(obj: Any) -> Any:
    """A JSON round trip (tuples become lists, numpy scalars plain numbers): the stored form."""

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if hasattr(o, "to_dict"):
            return o.to_dict()
        raise TypeError(f"asset value of type {type(o).__name__} is not JSON-serialisable: {o!r}")

    return json.loads(json.dumps(obj, default=default))


def _array_leaves(tree: Any) -> dict[str, tuple]:
    """``path -> shape`` for every leaf that has a shape (arrays, ShapeDtypeStruct, orbax metadata)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: hasattr(x, "shape"))
    return {paths_lib.path_string(k): tuple(v.shape) for k, v in flat if hasattr(v, "shape")}


def tree_differences(
    stored: Mapping[str, tuple], wanted: Mapping[str, tuple], limit: int = 20
) -> list[str]:
    """Human-readable differences between two ``path -> shape`` maps."""
    lines = []
    missing = sorted(set(wanted) - set(stored))
    unexpected = sorted(set(stored) - set(wanted))
    shapes = sorted(p for p in set(stored) & set(wanted) if tuple(stored[p]) != tuple(wanted[p]))
    for title, items, fmt in (
        ("missing from the checkpoint", missing, lambda p: f"{p} {wanted[p]}"),
        ("in the checkpoint but not expected", unexpected, lambda p: f"{p} {stored[p]}"),
        (
            "shape differs (checkpoint vs expected)",
            shapes,
            lambda p: f"{p}: {stored[p]} vs {wanted[p]}",
        ),
    ):
        if items:
            lines.append(f"{len(items)} {title}:")
            lines += [f"  {fmt(p)}" for p in items[:limit]]
            if len(items) > limit:
                lines.append(f"  ... and {len(items) - limit} more")
    return lines


def _metadata_tree(md: Any) -> Any:
    # orbax returns a StepMetadata(item_metadata=TreeMetadata(tree=...)) in 0.12; older versions
    # the tree itself.
    md = getattr(md, "item_metadata", md)
    return getattr(md, "tree", md)


class Checkpointer:
    """Saves and restores train states (+ data-iterator state + assets) under ``directory``.

    Args:
      directory: the checkpoint root (e.g. ``<workdir>/checkpoints``); created unless read-only.
      config: a :class:`CheckpointConfig`.
      read_only: open an existing directory for reading (e.g. another run's, to load params).
    """

    def __init__(
        self,
        directory: str | epath.Path,
        config: CheckpointConfig | None = None,
        *,
        read_only: bool = False,
    ):
        self.config = config or CheckpointConfig()
        path = str(directory)
        # orbax wants absolute paths; remote ones (gs://...) already are.
        self.directory = epath.Path(path if "://" in path else os.path.abspath(path))
        options = ocp.CheckpointManagerOptions(
            # the trainer decides when (should_save); orbax only keeps/deletes. A reader keeps,
            # saves and deletes nothing (orbax would reset these itself, with a warning each).
            save_interval_steps=0 if read_only else 1,
            max_to_keep=None if read_only else self.config.max_to_keep,
            keep_period=None if read_only else self.config.keep_period,
            enable_async_checkpointing=self.config.async_save,
            create=not read_only,
            read_only=read_only,
            cleanup_tmp_directories=not read_only,
        )
        with _quiet_orbax():
            self._manager = ocp.CheckpointManager(
                self.directory,
                options=options,
                item_handlers={
                    PARAMS: ocp.StandardCheckpointHandler(),
                    TRAIN_STATE: ocp.StandardCheckpointHandler(),
                    DATA_STATE: DataStateHandler(),
                    ASSETS: ocp.JsonCheckpointHandler(filename="assets.json"),
                },
            )

    # -- queries ---------------------------------------------------------------------------
    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def step_directory(self, step: int) -> epath.Path:
        return self.directory / str(step)

    def should_save(self, step: int) -> bool:
        return step % self.config.save_every == 0

    # -- save ------------------------------------------------------------------------------
    def save(
        self,
        step: int,
        state: TrainState,
        *,
        data_state: Any = None,
        assets: Mapping[str, Any] | None = None,
    ) -> None:
        """Starts an (async) save of ``state`` as ``step``; returns once device arrays are copied.

        Args:
          data_state: the data iterator's ``get_state()`` *for the next batch to train on*.
          assets: name -> JSON-serialisable document (config, normalisation stats, tokenizer).
        """
        items = {
            PARAMS: ocp.args.StandardSave(state.params),
            TRAIN_STATE: ocp.args.StandardSave(_train_state_item(state)),
        }
        if data_state is not None:
            items[DATA_STATE] = DataStateSave(data_state)
        if assets:
            items[ASSETS] = ocp.args.JsonSave(jsonable(dict(assets)))
        self._manager.save(int(step), args=ocp.args.Composite(**items), force=True)

    def wait_until_finished(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- restore ---------------------------------------------------------------------------
    def _resolve_step(self, step: int | None) -> int:
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no finalised checkpoint in {self.directory}")
        if step is None:
            return steps[-1]
        if step not in steps:
            raise FileNotFoundError(
                f"checkpoint step {step} not in {self.directory}; steps present: {steps}"
            )
        return step

    def _check_tree(self, step: int, item: str, abstract: Any) -> None:
        md = _metadata_tree(self._manager.item_metadata(step)[item])
        diffs = tree_differences(_array_leaves(md), _array_leaves(abstract))
        if diffs:
            raise CheckpointMismatchError(
                f"checkpoint {self.step_directory(step)}/{item} does not match the current train state "
                f"(another stage or model? start a new stage from its params with load_params):\n"
                + "\n".join(diffs)
            )

    def restore(
        self, abstract_state: TrainState, step: int | None = None, *, with_data_state: bool = True
    ) -> Restored:
        """Restores ``step`` (default: latest) directly into the shardings of ``abstract_state``.

        ``abstract_state`` is :attr:`TrainProgram.abstract_state`: ``ShapeDtypeStruct`` leaves with
        target shardings, so a checkpoint written on any mesh / number of devices restores onto the
        current one.

        Raises:
          FileNotFoundError: no such step.
          CheckpointMismatchError: the stored trees differ from ``abstract_state`` (listed).
        """
        step = self._resolve_step(step)
        ts_abstract = _train_state_item(abstract_state)
        self._check_tree(step, PARAMS, abstract_state.params)
        self._check_tree(step, TRAIN_STATE, ts_abstract)
        items = {
            PARAMS: ocp.args.StandardRestore(abstract_state.params),
            TRAIN_STATE: ocp.args.StandardRestore(ts_abstract),
        }
        has = lambda name: (self.step_directory(step) / name).exists()
        if with_data_state and has(DATA_STATE):
            items[DATA_STATE] = DataStateRestore()
        if has(ASSETS):
            items[ASSETS] = ocp.args.JsonRestore()
        out = self._manager.restore(step, args=ocp.args.Composite(**items))
        ts = out[TRAIN_STATE]
        state = TrainState(
            step=ts["step"],
            params=out[PARAMS],
            opt_state=ts["opt_state"],
            ema=ts.get("ema"),
            rng=ts["rng"],
        )
        return Restored(
            step=step,
            state=state,
            data_state=out[DATA_STATE] if DATA_STATE in items else None,
            assets=dict(out[ASSETS]) if ASSETS in items else {},
        )

    def restore_assets(self, step: int | None = None) -> dict:
        step = self._resolve_step(step)
        if not (self.step_directory(step) / ASSETS).exists():
            return {}
        return dict(
            self._manager.restore(
                step, args=ocp.args.Composite(**{ASSETS: ocp.args.JsonRestore()})
            )[ASSETS]
        )


def checkpoint_assets(directory: str, step: int | None = None) -> tuple[int, dict]:
    """``(step, assets)`` of ``step`` (default: the latest finalised one) of the checkpoint root
    ``directory`` (a stage's ``checkpoints/`` or a converted checkpoint).

    Raises:
      FileNotFoundError: the directory does not exist or holds no finalised step (named).
    """
    if "://" not in str(directory) and not os.path.isdir(directory):
        raise FileNotFoundError(f"checkpoint directory {str(directory)!r} does not exist")
    ckpt = Checkpointer(directory, read_only=True)
    try:
        step = ckpt._resolve_step(step)
        return step, ckpt.restore_assets(step)
    finally:
        ckpt.close()


# ----------------------------------------------------------------------------------------------
# Config comparison on resume.


def _flatten_config(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out = {}
        for k, v in d.items():
            out.update(_flatten_config(v, f"{prefix}{k}/"))
        if not d and prefix:
            out[prefix.rstrip("/")] = {}
        return out
    return {prefix.rstrip("/"): d}


def config_diff(stored: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """One line per differing key (``'/'``-joined), comparing JSON-normalised values."""
    a, b = _flatten_config(jsonable(stored)), _flatten_config(jsonable(current))
    lines = []
    for key in sorted(set(a) | set(b)):
        if key not in b:
            lines.append(f"  {key}: checkpoint {a[key]!r}, absent from --config")
        elif key not in a:
            lines.append(f"  {key}: absent from checkpoint, --config {b[key]!r}")
        elif a[key] != b[key]:
            lines.append(f"  {key}: checkpoint {a[key]!r} != --config {b[key]!r}")
    return lines


def check_resume_config(
    stored: Mapping[str, Any] | None,
    current: Mapping[str, Any],
    *,
    allow_mismatch: bool = False,
    ignore: Sequence[str] = (),
    where: str = "the checkpoint",
) -> list[str]:
    """Compares the stored and current configs; raises :class:`ConfigMismatchError` on a difference.

    Args:
      ignore: regexes (fullmatch on '/'-joined keys) of keys allowed to differ, e.g. ``train/num_steps``
        when extending a run.
      allow_mismatch: report (return) the differences instead of raising.

    Returns:
      The difference lines (empty when the configs agree).
    """
    if stored is None:
        return []
    lines = [
        line
        for line in config_diff(stored, current)
        if not any(re.fullmatch(rx, line.split(":")[0].strip()) for rx in ignore)
    ]
    if lines and not allow_mismatch:
        raise ConfigMismatchError(
            f"--config differs from the config stored in {where}:\n"
            + "\n".join(lines)
            + "\nresume with the original config, start a new workdir, or pass allow_config_mismatch=True "
            "(--allow_config_mismatch) to resume anyway"
        )
    return lines


# ----------------------------------------------------------------------------------------------
# Params-only loading (stage k -> stage k+1, converted official weights).


@dataclasses.dataclass(frozen=True)
class ParamSource:
    """Where some subtrees of a new parameter tree come from.

    Exactly one of ``checkpoint`` / ``params``.

    Attributes:
      subtrees: target path prefix -> source path prefix ('/'-joined; ``""`` = the whole tree),
        e.g. ``{"vlm": "vlm", "head/adapter": "head/adapter"}``. Each mapped target subtree must be
        filled completely, with equal shapes, by the source subtree, and nothing of the source
        subtree may be left over.
      checkpoint: a checkpoint root (latest or ``step``), a step directory or its ``params/``.
      step: the step to read from a checkpoint root (default: latest).
      params: an in-memory tree (e.g. converted official weights; numpy or jax arrays).
      name: for messages (default: the checkpoint path or "params").
    """

    subtrees: Mapping[str, str]
    checkpoint: str | None = None
    step: int | None = None
    params: Any = None
    name: str | None = None

    def __post_init__(self):
        if (self.checkpoint is None) == (self.params is None):
            raise ValueError("ParamSource: give exactly one of checkpoint= or params=")
        subtrees = self.subtrees
        if not isinstance(subtrees, Mapping):
            subtrees = dict(subtrees)
        object.__setattr__(
            self, "subtrees", {str(k).strip("/"): str(v).strip("/") for k, v in subtrees.items()}
        )

    @property
    def label(self) -> str:
        return self.name or (str(self.checkpoint) if self.checkpoint is not None else "params")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ParamSource:
        check_keys(d, ("subtrees", "checkpoint", "step", "name"), "ParamSource.from_dict")
        return cls(**dict(d))


@dataclasses.dataclass
class LoadReport:
    """Which target parameter came from where (``loaded``) and which kept its fresh init."""

    loaded: dict[str, str]
    fresh: list[str]

    def summary(self) -> str:
        by_source: dict[str, int] = {}
        for origin in self.loaded.values():
            src = origin.rsplit(":", 1)[0]
            by_source[src] = by_source.get(src, 0) + 1
        parts = [f"{n} from {src}" for src, n in by_source.items()]
        return f"params: {', '.join(parts) or 'none loaded'}; {len(self.fresh)} freshly initialised"


def _params_directory(source: ParamSource) -> epath.Path:
    path = epath.Path(source.checkpoint)
    if path.name == PARAMS:
        return path
    if (path / PARAMS).exists():
        return path / PARAMS
    ckpt = Checkpointer(path, read_only=True)
    step = ckpt._resolve_step(source.step)
    return ckpt.step_directory(step) / PARAMS


def _under(path: str, prefix: str) -> str | None:
    if prefix == "":
        return path
    if path == prefix:
        return ""
    if path.startswith(prefix + "/"):
        return path[len(prefix) + 1 :]
    return None


def _join(prefix: str, rel: str) -> str:
    return "/".join(p for p in (prefix, rel) if p)


def load_params(target_params: Any, sources: Sequence[ParamSource]) -> tuple[Any, LoadReport]:
    """Fills subtrees of ``target_params`` (a freshly initialised, sharded tree) from sources.

    Loaded leaves are placed with the target leaf's sharding and cast to its dtype; only the leaves
    that are needed are read from a checkpoint. Unmapped target leaves keep their fresh values (the
    report lists them).

    Raises:
      ParamLoadError: with every problem listed: a prefix matching nothing, a target leaf mapped
        twice, target leaves missing from the source subtree, source leaves with no target,
        shape mismatches.
    """
    target_flat, target_def = jax.tree_util.tree_flatten_with_path(target_params)
    target_paths = [paths_lib.path_string(k) for k, _ in target_flat]
    target_index = {p: i for i, p in enumerate(target_paths)}
    new_leaves = [leaf for _, leaf in target_flat]
    origin: dict[str, str] = {}
    errors: list[str] = []
    plans = []  # (source, params_dir or None, {source path: target path})

    for source in sources:
        if source.checkpoint is not None:
            params_dir = _params_directory(source)
            with _item_checkpointer() as ckptr:
                md = _metadata_tree(ckptr.metadata(params_dir))
            src_shapes = _array_leaves(md)
        else:
            params_dir = None
            src_shapes = {
                p: tuple(np.shape(x)) for p, x in paths_lib.leaves_with_paths(source.params)
            }
        mapping = {}
        for tgt_prefix, src_prefix in source.subtrees.items():
            tgt = {rel: p for p in target_paths if (rel := _under(p, tgt_prefix)) is not None}
            src = {rel: p for p in src_shapes if (rel := _under(p, src_prefix)) is not None}
            where = (
                f"{source.label}: {src_prefix or '<root>'!r} -> target {tgt_prefix or '<root>'!r}"
            )
            if not tgt:
                errors.append(f"{where}: target prefix matches no parameter")
                continue
            if not src:
                errors.append(
                    f"{where}: source prefix matches no parameter (source has e.g. {sorted(src_shapes)[:5]})"
                )
                continue
            for rel in sorted(set(tgt) - set(src)):
                errors.append(f"{where}: target {tgt[rel]} has no source {_join(src_prefix, rel)}")
            for rel in sorted(set(src) - set(tgt)):
                errors.append(f"{where}: source {src[rel]} has no target {_join(tgt_prefix, rel)}")
            for rel in sorted(set(src) & set(tgt)):
                t_path = tgt[rel]
                t_shape = tuple(new_leaves[target_index[t_path]].shape)
                if tuple(src_shapes[src[rel]]) != t_shape:
                    errors.append(
                        f"{where}: shape of {src[rel]} {tuple(src_shapes[src[rel]])} != target {t_path} {t_shape}"
                    )
                    continue
                if t_path in origin:
                    errors.append(
                        f"{where}: target {t_path} is already loaded from {origin[t_path]}"
                    )
                    continue
                origin[t_path] = f"{source.label}:{src[rel]}"
                mapping[src[rel]] = t_path
        plans.append((source, params_dir, mapping))

    if errors:
        raise ParamLoadError("params-only load failed:\n" + "\n".join(f"  {e}" for e in errors))

    for source, params_dir, mapping in plans:
        if params_dir is not None:
            values = _read_checkpoint_leaves(params_dir, mapping, new_leaves, target_index)
        else:
            src_leaves = dict(paths_lib.leaves_with_paths(source.params))
            values = {}
            for s_path, t_path in mapping.items():
                t = new_leaves[target_index[t_path]]
                values[s_path] = jax.device_put(
                    np.asarray(src_leaves[s_path]).astype(t.dtype), t.sharding
                )
        for s_path, t_path in mapping.items():
            t = new_leaves[target_index[t_path]]
            new_leaves[target_index[t_path]] = values[s_path].astype(t.dtype)

    report = LoadReport(loaded=origin, fresh=[p for p in target_paths if p not in origin])
    return jax.tree_util.tree_unflatten(target_def, new_leaves), report


def _read_checkpoint_leaves(params_dir, mapping, target_leaves, target_index) -> dict:
    """Restores only the mapped leaves of an orbax params directory, onto the targets' shardings."""
    with _item_checkpointer() as ckptr:
        md = _metadata_tree(ckptr.metadata(params_dir))
        flat, treedef = jax.tree_util.tree_flatten_with_path(
            md, is_leaf=lambda x: hasattr(x, "shape")
        )
        items, restore_args = [], []
        for key_path, leaf in flat:
            path = paths_lib.path_string(key_path)
            if path in mapping:
                t = target_leaves[target_index[mapping[path]]]
                items.append(
                    jax.ShapeDtypeStruct(tuple(leaf.shape), leaf.dtype, sharding=t.sharding)
                )
                restore_args.append(ocp.ArrayRestoreArgs(sharding=t.sharding))
            else:
                items.append(ocp.PLACEHOLDER)
                restore_args.append(ocp.PLACEHOLDER)
        item = jax.tree_util.tree_unflatten(treedef, items)
        args = jax.tree_util.tree_unflatten(treedef, restore_args)
        restored = ckptr.restore(params_dir, args=ocp.args.PyTreeRestore(item, restore_args=args))
    return {p: v for p, v in paths_lib.leaves_with_paths(restored) if p in mapping}
