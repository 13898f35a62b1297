"""Building blocks for the ml_collections files under ``configs/``.

Config files stay short and declarative: they pick model sizes (``model_section``), a data
section, and a list of training stages (``stage``). Everything becomes plain nested dicts in a
``ConfigDict`` so any field can be overridden from the command line
(``--config.model.head.chunk=10``); :func:`model_config_from` turns the ``model`` section back into
the frozen :class:`FalconConfig` with strict key checking.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import ml_collections

from falcon_jax.models import components
from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.falcon import FalconConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm import Kosmos2Config
from falcon_jax.tree import plain


def model_section(vlm: Kosmos2Config, esm: ESMConfig | None, head: HeadConfig, **options) -> dict:
    """The ``config.model`` section as a plain dict (``esm=None`` → Kosmos-VLA-2D)."""
    cfg = FalconConfig(vlm=vlm, esm=esm, head=head, **options)  # validates the combination
    out = plain(cfg)
    return out


def model_config_from(config: Any, *, two_d: bool = False) -> FalconConfig:
    """``config.model`` (ConfigDict or dict) → :class:`FalconConfig`.

    Args:
      two_d: build the Kosmos-VLA-2D variant of the same model (no ESM, no adapter), as the
        ``vla_2d`` stage trains it.
    """
    section = config.model if hasattr(config, "model") else config
    d = plain(section)
    if two_d:
        d["esm"] = None
        d["head"] = dict(d["head"], use_spatial=False)
    return FalconConfig.from_dict(d)


# ``config.data`` fields that follow from the model and the stage (``recipe.stages.stage_data_config``
# fills them): a config file never writes them, so each has one place. Values: where each comes
# from, for the error that names both fields when a config sets one that disagrees.
DERIVED_DATA_FIELDS = {
    "batch_size": "config.stages.<stage>.batch_size",
    "window": "config.model.head.window",
    "chunk": "config.model.head.chunk",
    "image_size": "config.model.vlm.vision.image_size",
    "views": "config.model.use_wrist",
    "load_depth": "config.model.esm_depth",
    "load_camera": "config.model.esm_camera",
}


def data_section(preset: Any, **fields) -> dict:
    """The ``config.data`` section: ``preset(**fields)`` (a ``DataConfig`` constructor such as
    ``DataConfig.full``) as a plain dict, without the fields the model and stage determine.

    Raises:
      ConfigError: ``fields`` sets one of :data:`DERIVED_DATA_FIELDS` (naming where it comes from).
    """
    derived = sorted(set(fields) & set(DERIVED_DATA_FIELDS))
    if derived:
        raise ConfigError(
            "data_section: "
            + "; ".join(f"data.{k} follows {DERIVED_DATA_FIELDS[k]}" for k in derived)
            + " -- set it there, not in the data section"
        )
    section = preset(**fields).to_dict()
    return {k: v for k, v in section.items() if k not in DERIVED_DATA_FIELDS}


def run_section(
    c: ml_collections.ConfigDict,
    *,
    checkpoint: dict,
    log_every: int,
    progress_bar: bool,
    dropout: bool = False,
    mesh: dict | None = None,
) -> None:
    """Sets the run settings of a training config ``c``: the loss (the paper's Huber arm loss and
    gripper weight 0.01; ``dropout`` in the VLM), ``mesh`` axes (default: one data axis over every
    device), sharding rules, ``checkpoint`` (``CheckpointConfig`` fields) and logging."""
    c.loss = dict(arm="huber", gripper_weight=0.01, dropout=dropout)
    c.mesh = dict(mesh or {})
    c.sharding = dict()
    c.checkpoint = dict(checkpoint)
    c.log_every = log_every
    c.progress_bar = progress_bar


# A ConfigDict (or any config tree) as JSON-serialisable plain data (saved in checkpoints).
to_jsonable = plain


def stage(
    kind: str,
    *,
    steps: int,
    batch_size: int,
    lr: float,
    warmup_steps: int = 0,
    schedule: str = "constant",
    weight_decay: float = 0.0,
    grad_clip: float = 0.0,
    accumulate: int = 1,
    ema_decay: float = 0.0,
    init_from: tuple = (),
    trains: Sequence[str] | None = None,
    **extra,
) -> dict:
    """One training stage.

    Args:
      kind: one of ``components.STAGE_KINDS``: the model and loss (falcon_jax.recipe.task).
      trains: the components (``falcon_jax.models.components``) the stage trains; everything else
        is frozen. Default: the kind's preset (``components.STAGE_PRESETS``).
      init_from: where parameters come from before training starts: a tuple of
        ``{"source": "stage:<name>" | "<checkpoint dir>", "components": [...]}`` (or
        ``"paths": [<subtree prefix>, ...]``, ``""`` = the whole tree); parameters not covered
        keep their fresh initialisation (e.g. the zero-initialised adapter).
    """
    default = components.preset(kind).trains
    trains = components.check_names(default if trains is None else trains, f"stage {kind!r}")
    d = dict(
        kind=kind,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        schedule=schedule,
        weight_decay=weight_decay,
        grad_clip=grad_clip,
        accumulate=accumulate,
        ema_decay=ema_decay,
        init_from=[dict(x) for x in init_from],
        trains=list(trains),
    )
    d.update(extra)
    return d


# ----------------------------------------------------------------------------- command line


def init_from_2d(source: str = "stage:vla_2d") -> dict:
    """Stage 1's start: the Kosmos-VLA-2D model's VLM and action token (``components.VLA_2D``)."""
    return dict(source=source, components=components.VLA_2D)


def init_from_esm(source: str = "stage:esm_pretrain") -> dict:
    """Stage 1's pre-trained ESM."""
    return dict(source=source, paths=["esm"])


def init_from_stage1() -> dict:
    """Stage 2's start: every parameter of stage 1."""
    return dict(source="stage:stage1", paths=[""])


def falcon_stages(
    *, esm_pretrain: dict, vla_2d: dict, stage1: dict, stage2: dict, esm_init: bool = True
) -> dict:
    """``config.stages`` of the four FALCON stages from each one's :func:`stage` keyword arguments
    (steps, batch_size, lr, ...) and the recipe's stage graph: stage 1 starts from the 2D model
    (:func:`init_from_2d`) and, with ``esm_init``, this run's pre-trained ESM; stage 2 from all of
    stage 1."""
    esm = [init_from_esm()] if esm_init else []
    return dict(
        esm_pretrain=stage("esm_pretrain", **esm_pretrain),
        vla_2d=stage("vla_2d", **vla_2d),
        stage1=stage("stage1", init_from=[init_from_2d(), *esm], **stage1),
        stage2=stage("stage2", init_from=[init_from_stage1()], **stage2),
    )


def paper_stages(*, steps: int, batch_size: int, warmup_steps: int) -> dict:
    """The paper's full-size stage recipe (App. B), as ``config.stages``.

    ``vla_2d``: Kosmos-VLA-2D from Kosmos-2 (``$kosmos2_checkpoint``), lr 2e-5 with a warm-up;
    ``stage1``: the adapter on the 2D model (``$vla_init``, else this run's ``vla_2d``) and the
    pre-trained ESM (``$esm_checkpoint``), lr 1e-4; ``stage2``: VLM + adapter from stage 1,
    lr 2e-5. Frozen parameters are kept in bf16. ``steps`` and ``batch_size`` (global) per stage.
    """
    frozen = dict(frozen_dtype="bfloat16")
    return dict(
        vla_2d=stage(
            "vla_2d",
            steps=steps,
            batch_size=batch_size,
            lr=2e-5,
            warmup_steps=warmup_steps,
            init_from=[dict(source="$kosmos2_checkpoint", paths=["vlm"])],
        ),
        stage1=stage(
            "stage1",
            steps=steps,
            batch_size=batch_size,
            lr=1e-4,
            init_from=[
                init_from_2d("$vla_init|stage:vla_2d"),
                init_from_esm("$esm_checkpoint"),
            ],
            **frozen,
        ),
        stage2=stage(
            "stage2",
            steps=steps,
            batch_size=batch_size,
            lr=2e-5,
            init_from=[init_from_stage1()],
            **frozen,
        ),
    )


class ConfigError(ValueError):
    """A bad config file or ``--config.<path>=<value>`` override; the message is one line."""


def load_config_file(path: str) -> ml_collections.ConfigDict:
    """``get_config()`` of the Python file ``path`` as a ConfigDict (one-line error if missing);
    ``file.py:arg`` calls ``get_config(arg)`` (the ml_collections convention:
    ``configs/simpler.py:bridge``, ``configs/finetune.py:/ckpt/falcon_bridge``)."""
    import importlib.util

    file, arg = path, None
    if not os.path.isfile(path) and ".py:" in path:
        head, _, arg = path.partition(".py:")
        file = head + ".py"
    if not os.path.isfile(file):
        raise ConfigError(f"config file not found: {file} (cwd {os.getcwd()})")
    spec = importlib.util.spec_from_file_location(f"_falcon_config_{abs(hash(file))}", file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {file} defines no get_config()")
    config = module.get_config() if arg is None else module.get_config(arg)
    if not isinstance(config, ml_collections.ConfigDict):
        config = ml_collections.ConfigDict(config)
    return config


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _parse_scalar(raw: str, like: Any, where: str) -> Any:
    """``raw`` as the type of ``like`` (bool / int / float / str; anything for ``None``)."""
    import ast

    if isinstance(like, bool):
        if raw.lower() in _TRUE:
            return True
        if raw.lower() in _FALSE:
            return False
        raise ConfigError(f"{where}: expected a bool (true/false), got {raw!r}")
    if isinstance(like, (int, float)):
        try:
            value = float(raw) if isinstance(like, float) else int(raw)
        except ValueError:
            kind = type(like).__name__
            raise ConfigError(f"{where}: expected {kind}, got {raw!r}") from None
        return value
    if isinstance(like, str):
        return raw
    try:  # no current value to follow (None, or an empty list's elements): a Python literal
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return raw


def parse_sequence(raw: str, like: Sequence, where: str) -> list | tuple:
    """A list / tuple override: ``a,b,c`` (elements typed like ``like``'s first element; an empty
    string is the empty sequence) or a Python literal ``[1, 2]`` / ``("a", "b")``. Returns the
    container type of ``like``."""
    import ast

    text = raw.strip()
    if text.startswith(("[", "(")):
        try:
            items = ast.literal_eval(text)
        except (ValueError, SyntaxError) as e:
            raise ConfigError(f"{where}: cannot parse {raw!r} as a list ({e})") from None
        if not isinstance(items, (list, tuple)):
            items = [items]
    else:
        element = like[0] if len(like) else None
        items = [_parse_scalar(x.strip(), element, where) for x in text.split(",")] if text else []
    return tuple(items) if isinstance(like, tuple) else list(items)


def _is_subsequence(short: str, long: str) -> bool:
    chars = iter(long)
    return all(c in chars for c in short)


def _close_keys(key: str, options: Sequence[str], prefix: str) -> str:
    """``closest: …`` (difflib, plus abbreviations such as ``lr`` for ``learning_rate``), then all
    valid keys of the section when it is small."""
    import difflib

    abbrev = [o for o in options if len(o) >= 2 and _is_subsequence(o, key) and o[0] == key[0]]
    close = difflib.get_close_matches(key, list(options), n=3, cutoff=0.5)
    close = list(dict.fromkeys(abbrev + close))[:3]
    text = f"closest: {', '.join(f'{prefix}.{k}' for k in close)}" if close else "no close match"
    return f"{text} (section {prefix} has {len(options)} keys: {', '.join(sorted(options))})"


def apply_override(config: ml_collections.ConfigDict, path: str, raw: str) -> None:
    """Sets ``config.<path>`` from the command-line string ``raw``, typed like the current value.

    Raises:
      ConfigError: an unknown key (naming the full path and the closest valid keys), a section
        (not a field) as the target, or a value that does not parse as the field's type.
    """
    keys = path.split(".")
    node, prefix = config, "config"
    for i, key in enumerate(keys):
        full = ".".join(["config", *keys[: i + 1]])
        if not isinstance(node, (ml_collections.ConfigDict, dict)):
            raise ConfigError(f"unknown config key {full}: {prefix} is a {type(node).__name__}")
        if key not in node:
            if prefix == "config.data" and key in DERIVED_DATA_FIELDS:
                raise ConfigError(
                    f"config key {full} is derived: it follows {DERIVED_DATA_FIELDS[key]}; "
                    "override that field instead"
                )
            raise ConfigError(f"unknown config key {full}; {_close_keys(key, list(node), prefix)}")
        if i < len(keys) - 1:
            node, prefix = node[key], full
    key, current = keys[-1], node[keys[-1]]
    where = f"config.{path}"
    if isinstance(current, (ml_collections.ConfigDict, dict)):
        raise ConfigError(
            f"{where} is a section, not a field; override one of: "
            + ", ".join(f"{where}.{k}" for k in current)
        )
    if isinstance(current, (list, tuple)):
        value = parse_sequence(raw, current, where)
    else:
        value = _parse_scalar(raw, current, where)
    try:
        node[key] = value
    except TypeError as e:  # ml_collections' own type check (e.g. a field that holds a reference)
        raise ConfigError(f"{where}: {e}") from None


def config_from_argv(argv: Sequence[str], default: str) -> tuple[ml_collections.ConfigDict, list]:
    """Reads ``--config=<file>`` (default ``default``) and every ``--config.<path>=<value>`` from
    ``argv``; returns the config with the overrides applied (in command-line order) and the other
    arguments (for absl).

    Values follow the current field's type; list / tuple fields take ``a,b,c`` or a Python literal
    (``--config.eval.baselines=noop,random``, ``--config.eval.baselines='[]'``).
    """
    path, overrides, rest = default, [], [argv[0]] if argv else []
    args = list(argv[1:])
    while args:
        arg = args.pop(0)
        name, eq, value = arg.partition("=")
        if name in ("--config", "-config") or name.startswith(("--config.", "-config.")):
            if not eq:
                if not args:
                    raise ConfigError(f"{name} needs a value")
                value = args.pop(0)
            if name.lstrip("-") == "config":
                path = value
            else:
                overrides.append((name.lstrip("-")[len("config.") :], value))
        else:
            rest.append(arg)
    config = load_config_file(path)
    for key, value in overrides:
        apply_override(config, key, value)
    return config, rest


HELP_ARGS = ("-h", "--help", "--helpshort", "--helpfull", "-?")

CONFIG_HELP = """Config:
  --config=<file>[:<arg>]  ml_collections config file; :<arg> is get_config's argument
                           (default: {default})
  --config.<path>=<value>  override one field, typed like its current value; an unknown path
                           fails naming the closest valid keys. Lists / tuples take a,b,c or a
                           Python literal: --config.eval.baselines=noop,random
                           --config.eval.baselines='[]' --config.run_stages='("stage2",)'"""


VERBOSE_HELP = "every library's log lines (default: only the project's own)"


def _flag_on(argv: Sequence[str], name: str) -> bool:
    """The value of the absl bool flag ``--name`` in ``argv`` (last one wins), before absl parses."""
    on = False
    for a in argv[1:]:
        if a in (f"--{name}", f"-{name}"):
            on = True
        elif a in (f"--no{name}", f"-no{name}"):
            on = False
        elif a.startswith((f"--{name}=", f"-{name}=")):
            on = a.partition("=")[2].lower() in _TRUE
    return on


def cli_main(main, *, doc: str, default_config: str, argv: Sequence[str] | None = None) -> None:
    """The entry points' shared driver: ``--help`` (exit 0), the logging setup (``--verbose``),
    the config file and its ``--config.*`` overrides (one-line errors, exit 1), then
    ``absl.app.run(lambda argv: main(config, argv))`` with the remaining flags."""
    import sys

    from absl import app, flags

    from falcon_jax import logging_setup

    argv = list(sys.argv if argv is None else argv)
    prog = os.path.basename(argv[0]) if argv else "falcon_jax"
    if "verbose" not in flags.FLAGS:  # every entry point's; listed with the script's own flags
        main_module = sys.argv[0] if main.__module__ == "__main__" else main.__module__
        flags.DEFINE_bool("verbose", False, VERBOSE_HELP, module_name=main_module)
    if any(a in HELP_ARGS for a in argv[1:]):
        print(doc.strip() + "\n")
        print(CONFIG_HELP.format(default=default_config) + "\n")
        print(flags.FLAGS.main_module_help())
        sys.exit(0)
    logging_setup.configure(verbose=_flag_on(argv, "verbose"))
    try:
        config, rest = config_from_argv(argv, default_config)
    except ConfigError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        sys.exit(1)

    def run(remaining):
        # app.run installed absl's own handler on the root logger before calling this: again.
        logging_setup.configure(verbose=_flag_on(argv, "verbose"))
        return main(config, remaining)

    app.run(run, argv=rest)
