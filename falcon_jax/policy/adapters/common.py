"""What the SimplerEnv and CALVIN adapters share: errors, input checks, the lazy simulator
import, :class:`AdaptedPolicy` (adapter + injected policy = one benchmark agent) and the parts of
their command lines (flags, simulator imports, the checkpoint's agent, the results file)."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from falcon_jax.data.inputs import INPUTS_ASSET, ModelInputs


class AdapterError(ValueError):
    """A benchmark observation, a policy output or a checkpoint does not fit the adapter (the
    message names the key, the shape or the field, expected vs got)."""


class SimulatorNotInstalled(ImportError):
    """The benchmark's simulator package is not importable (the message names it)."""


def import_simulator(module: str, *, benchmark: str, install: str):
    """``importlib.import_module(module)``, or :class:`SimulatorNotInstalled` naming the missing
    package and how to get it (the adapters' CLIs import their simulator only through this)."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise SimulatorNotInstalled(
            f"{benchmark} is not installed: `import {module}` failed ({err}). {install}"
        ) from err


def check_frame(x: Any, key: str, *, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``x`` as an (H, W, 3) uint8 frame (of ``shape`` (H, W) when given), else AdapterError."""
    a = np.asarray(x)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise AdapterError(
            f"{key}: expected an (H, W, 3) uint8 RGB frame of one environment, got shape {a.shape}"
        )
    if a.dtype != np.uint8:
        raise AdapterError(f"{key}: expected dtype uint8, got {a.dtype}")
    if shape is not None and a.shape[:2] != tuple(shape):
        raise AdapterError(f"{key}: expected {tuple(shape)} pixels (H, W), got {a.shape[:2]}")
    return a


def check_text(
    observation: Mapping[str, Any], key: str, error: type[Exception] = AdapterError
) -> str:
    """``observation[key]`` as a non-empty string, else ``error`` naming the key (the adapters' and
    the policy server's one instruction check)."""
    text = observation[key]
    if not isinstance(text, str):
        raise error(f"observation[{key!r}] must be a string, got {type(text).__name__}")
    if not text.strip():
        raise error(f"observation[{key!r}] is empty ({text!r})")
    return text


def check_instruction(raw: Mapping[str, Any]) -> str:
    if "instruction" not in raw:
        raise AdapterError(f"observation has no 'instruction'; got keys {sorted(raw)}")
    return check_text(raw, "instruction")


def action_rows(output: Any, *, rows: int, where: str) -> np.ndarray:
    """A policy output for one environment — (1, k, 7) from ``FalconPolicy.__call__`` or (k, 7)
    from the server — as (k, 7) float64 with k == ``rows`` and a ±1 gripper column."""
    a = np.asarray(output, np.float64)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or a.shape != (rows, 7):
        raise AdapterError(
            f"{where}: expected the policy's actions for one environment, (1, {rows}, 7) or "
            f"({rows}, 7), got shape {np.shape(output)}"
        )
    if not np.all(np.isfinite(a)):
        raise AdapterError(f"{where}: the policy's actions have non-finite values")
    bad = ~np.isin(a[:, 6], (-1.0, 1.0))
    if bad.any():
        raise AdapterError(
            f"{where}: the gripper column must be the policy's command +1 (open) / -1 (close), "
            f"got {a[bad, 6].tolist()}"
        )
    return a


def load_inputs(checkpoint: str, step: int | None = None) -> ModelInputs:
    """The ``inputs`` asset of a checkpoint, without loading its parameters (an adapter derives
    the policy's execution settings from it before the policy is built)."""
    from falcon_jax.train.checkpoints import Checkpointer

    ckpt = Checkpointer(checkpoint, read_only=True)
    try:
        latest = ckpt.latest_step() if step is None else step
        if latest is None:
            raise FileNotFoundError(f"no finalised checkpoint in {checkpoint!r}")
        assets = ckpt.restore_assets(latest)
    finally:
        ckpt.close()
    return ModelInputs.from_dict(
        assets.get(INPUTS_ASSET), f"checkpoint {checkpoint!r} step {latest}"
    )


class Policy(Protocol):
    """What an adapter drives: ``FalconPolicy`` (or any object with its eager API)."""

    def __call__(self, observations: Mapping[str, Any], instructions: list[str]) -> np.ndarray: ...

    def reset_all(self) -> None: ...


class Adapter(Protocol):
    new_episode: bool

    def observation(self, raw: Mapping[str, Any]) -> tuple[dict, str]: ...

    def action(self, policy_output: Any) -> Any: ...

    def reset(self) -> None: ...

    def check_policy(self, policy: Any) -> None: ...

    def execution_config(self) -> Any: ...


class AdaptedPolicy:
    """One benchmark agent: ``step(raw observation) → benchmark action``.

    The adapter turns the observation into the policy's inputs and the policy's output into the
    benchmark's action; the policy (``FalconPolicy`` or a stand-in with ``__call__`` and
    ``reset_all``) is injected. The policy's memory (history, ensembling buffer) is cleared
    whenever the adapter starts an episode: after :meth:`reset` and on a changed instruction.
    """

    def __init__(self, adapter: Adapter, policy: Policy):
        adapter.check_policy(policy)
        self.adapter = adapter
        self.policy = policy

    def reset(self) -> None:
        self.adapter.reset()
        self.policy.reset_all()

    def step(self, raw: Mapping[str, Any]):
        obs, instruction = self.adapter.observation(raw)
        if self.adapter.new_episode:
            self.policy.reset_all()
        return self.adapter.action(self.policy(obs, [instruction]))


def check_execution(policy: Any, expected, benchmark: str) -> None:
    """AdapterError when ``policy.execution`` is not the one the official wrapper implies."""
    got = getattr(policy, "execution", None)
    if got is not None and got != expected:
        raise AdapterError(
            f"the policy executes {got}, but the official {benchmark} wrapper needs {expected}: "
            "build the policy with execution=adapter.execution_config()"
        )


# ----------------------------------------------------------------------------- command lines


@dataclasses.dataclass(frozen=True)
class AdapterCLI:
    """What names an adapter's command line ``python -m <module>``: the ``benchmark``, the
    ``simulators`` it imports (module names, in the order :meth:`import_simulators` returns them)
    and ``install``, how to get them (completes "install …, then run it again")."""

    module: str
    benchmark: str
    description: str
    simulators: tuple[str, ...]
    install: str

    def parser(self) -> argparse.ArgumentParser:
        """The CLI's parser with the flags every adapter takes: ``--checkpoint``, ``--step``,
        ``--out``."""
        parser = argparse.ArgumentParser(
            prog=f"python -m {self.module}", description=self.description
        )
        parser.add_argument(
            "--checkpoint", required=True, help="a checkpoint with the 'inputs' asset"
        )
        parser.add_argument(
            "--step", type=int, default=None, help="checkpoint step (default: latest)"
        )
        parser.add_argument("--out", default=None, help="write the results as JSON here")
        return parser

    def import_simulators(self) -> list | None:
        """Every module of ``simulators`` (:func:`import_simulator`), or None after telling
        stderr which one is missing and how to install it (the CLI then exits with status 2,
        before any weights are loaded)."""
        install = (
            f"This command runs inside a {self.benchmark} installation: install {self.install}, "
            "then run it again."
        )
        try:
            return [
                import_simulator(m, benchmark=self.benchmark, install=install)
                for m in self.simulators
            ]
        except SimulatorNotInstalled as err:
            print(f"{self.module}: {err}", file=sys.stderr)
            return None

    def checkpoint_inputs(self, args: argparse.Namespace) -> ModelInputs:
        """:func:`load_inputs` of ``--checkpoint`` at ``--step`` (the adapter is built from it)."""
        return load_inputs(args.checkpoint, args.step)

    def agent(self, adapter: Adapter, args: argparse.Namespace, **policy_options) -> AdaptedPolicy:
        """``adapter`` driving the ``FalconPolicy`` of ``--checkpoint`` at ``--step``, built with
        the adapter's execution settings (``policy_options``: e.g. ``dataset=``)."""
        from falcon_jax.policy import FalconPolicy

        policy = FalconPolicy.from_checkpoint(
            args.checkpoint, step=args.step, execution=adapter.execution_config(), **policy_options
        )
        return AdaptedPolicy(adapter, policy)

    def write_results(self, args: argparse.Namespace, results: Mapping[str, Any]) -> None:
        """``results`` as indented JSON at ``--out`` (nothing without it; NumPy scalars as
        floats)."""
        if args.out:
            with open(args.out, "w") as f:
                json.dump(results, f, indent=1, default=float)
