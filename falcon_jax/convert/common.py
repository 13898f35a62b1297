"""Shared machinery of the weight converters.

A converter reads tensors under their official (PyTorch / Hugging Face) names through a
:class:`StateDict`, which records every key it hands out. When the converter is done,
:meth:`StateDict.finish` fails on any key nobody consumed (unless explicitly allow-listed), and
:func:`check_tree_shapes` fails on any parameter of the falcon_jax tree that is missing, extra or
wrongly shaped. Nothing is ever loaded "non-strictly".
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

# the tree helpers live in the leaf falcon_jax.tree; re-exported for the converters
from falcon_jax.tree import count_params, flatten_tree, unflatten_tree  # noqa: F401


class ConversionError(ValueError):
    """A state dict does not match the architecture it is converted into."""


@dataclasses.dataclass
class ConversionReport:
    """What a converter did with a state dict (printed by the CLI, asserted by tests)."""

    source: str
    num_source_keys: int
    num_mapped_keys: int
    allowed_unused: list[str]
    num_params: int = 0

    def summary(self) -> str:
        return (
            f"{self.source}: {self.num_mapped_keys}/{self.num_source_keys} keys mapped, "
            f"{len(self.allowed_unused)} allow-listed unused ({', '.join(self.allowed_unused) or 'none'}), "
            f"{self.num_params:,} parameters"
        )


class StateDict:
    """Tensors keyed by official names, with consumption tracking.

    Args:
      tensors: mapping from key to array-like (numpy arrays, or anything ``np.asarray`` accepts).
      source: a human-readable name of where the tensors came from (a file path), used in errors.
      prefix: keys are looked up as ``prefix + key``.
    """

    def __init__(self, tensors: Mapping[str, Any], source: str = "state dict", prefix: str = ""):
        self._tensors = dict(tensors)
        self._used: set[str] = set()
        self.source = source
        self.prefix = prefix

    def scoped(self, prefix: str) -> StateDict:
        """A view that prepends ``prefix`` to every key and shares the consumption record."""
        view = StateDict.__new__(StateDict)
        view._tensors = self._tensors
        view._used = self._used
        view.source = self.source
        view.prefix = self.prefix + prefix
        return view

    def __contains__(self, key: str) -> bool:
        return (self.prefix + key) in self._tensors

    def keys(self) -> list[str]:
        """Keys under this view's prefix, with the prefix removed."""
        n = len(self.prefix)
        return [k[n:] for k in self._tensors if k.startswith(self.prefix)]

    def take(self, key: str, shape: Sequence[int] | None = None) -> np.ndarray:
        """Returns the tensor ``prefix + key`` as float32 numpy, checking its shape if given."""
        full = self.prefix + key
        if full not in self._tensors:
            near = [
                k
                for k in self._tensors
                if k.endswith(key.split(".")[-1]) and k.startswith(self.prefix)
            ]
            hint = f" (keys with the same suffix under {self.prefix!r}: {near[:4]})" if near else ""
            raise ConversionError(f"{self.source}: missing key {full!r}{hint}")
        value = to_numpy(self._tensors[full])
        if shape is not None and tuple(value.shape) != tuple(shape):
            raise ConversionError(
                f"{self.source}: key {full!r} has shape {tuple(value.shape)}, expected {tuple(shape)}"
            )
        self._used.add(full)
        return value

    def mark_unused(self, pattern: str) -> list[str]:
        """Marks keys matching the regex ``pattern`` (relative to the prefix) as deliberately unused."""
        hits = []
        for k in self.keys():
            if re.fullmatch(pattern, k):
                self._used.add(self.prefix + k)
                hits.append(self.prefix + k)
        return hits

    def finish(self, allow_unused: Iterable[str] = (), num_params: int = 0) -> ConversionReport:
        """Fails on unconsumed keys under this view's prefix; returns a report.

        Args:
          allow_unused: regexes (relative to the prefix) of keys that may stay unconsumed.
        """
        allowed: list[str] = []
        for pattern in allow_unused:
            allowed += self.mark_unused(pattern)
        mine = [k for k in self._tensors if k.startswith(self.prefix)]
        left = sorted(k for k in mine if k not in self._used)
        if left:
            shown = ", ".join(left[:12]) + (f", ... ({len(left)} in all)" if len(left) > 12 else "")
            raise ConversionError(f"{self.source}: unmapped keys: {shown}")
        return ConversionReport(
            source=self.source,
            num_source_keys=len(mine),
            num_mapped_keys=len(mine) - len(allowed),
            allowed_unused=sorted(allowed),
            num_params=num_params,
        )


def to_numpy(value: Any) -> np.ndarray:
    """Converts a numpy array, a torch tensor (any dtype, incl. bf16) or a jax array to numpy."""
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # torch.Tensor without importing torch
        value = value.detach().cpu()
        if str(value.dtype) in ("torch.bfloat16", "torch.float16"):
            value = value.float()
        return value.numpy()
    if isinstance(value, jax_array_types()):
        value = np.asarray(value)
    value = np.asarray(value)
    if value.dtype.kind == "V" or str(value.dtype) == "bfloat16":
        value = value.astype(np.float32)
    return value


def jax_array_types() -> tuple:
    try:
        import jax

        return (jax.Array,)
    except Exception:  # pragma: no cover - jax is a hard dependency
        return ()


# ----------------------------------------------------------------------------- layout helpers


def linear(sd: StateDict, name: str, bias: bool = True, shape: Sequence[int] | None = None) -> dict:
    """PyTorch ``nn.Linear`` (weight [out, in]) → Flax ``Dense`` ({'kernel': [in, out], 'bias'})."""
    w = sd.take(f"{name}.weight", shape)
    out = {"kernel": w.T.copy()}
    if bias:
        out["bias"] = sd.take(f"{name}.bias", (w.shape[0],))
    return out


def layer_norm(sd: StateDict, name: str, dim: int | None = None) -> dict:
    """PyTorch ``nn.LayerNorm`` (weight, bias) → Flax ``LayerNorm`` ({'scale', 'bias'})."""
    shape = None if dim is None else (dim,)
    return {"scale": sd.take(f"{name}.weight", shape), "bias": sd.take(f"{name}.bias", shape)}


def conv2d_kernel(w: np.ndarray) -> np.ndarray:
    """PyTorch Conv2d weight [out, in, kh, kw] → Flax Conv kernel [kh, kw, in, out]."""
    return np.ascontiguousarray(np.transpose(w, (2, 3, 1, 0)))


def conv2d(sd: StateDict, name: str, bias: bool = True) -> dict:
    w = sd.take(f"{name}.weight")
    out = {"kernel": conv2d_kernel(w)}
    if bias:
        out["bias"] = sd.take(f"{name}.bias", (w.shape[0],))
    return out


def stack_trees(trees: Sequence[Any]) -> Any:
    """Stacks a list of identical pytrees of numpy arrays along a new leading axis (for nn.scan)."""
    if not trees:
        raise ConversionError("cannot stack an empty list of layers")
    first = trees[0]
    if isinstance(first, Mapping):
        keys = list(first.keys())
        for i, t in enumerate(trees):
            if list(t.keys()) != keys:
                raise ConversionError(f"layer {i} has keys {sorted(t)}, layer 0 has {sorted(keys)}")
        return {k: stack_trees([t[k] for t in trees]) for k in keys}
    return np.stack([np.asarray(t) for t in trees], axis=0)


# ----------------------------------------------------------------------------- trees


def check_tree_shapes(params: Any, reference: Any, what: str = "converted parameters") -> None:
    """Fails unless ``params`` has exactly the paths and shapes of ``reference``.

    ``reference`` may hold arrays or ``jax.ShapeDtypeStruct`` (from ``jax.eval_shape``), so full-size
    trees can be checked without allocating them.
    """
    got = {
        k: tuple(np.shape(v)) if not hasattr(v, "shape") else tuple(v.shape)
        for k, v in flatten_tree(params).items()
    }
    want = {k: tuple(v.shape) for k, v in flatten_tree(reference).items()}
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])
    problems = []
    if missing:
        problems.append(
            "missing: " + ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        )
    if extra:
        problems.append(
            "unexpected: " + ", ".join(extra[:10]) + (" ..." if len(extra) > 10 else "")
        )
    if wrong:
        problems.append(
            "wrong shape: " + ", ".join(f"{k} {got[k]} (expected {want[k]})" for k in wrong[:10])
        )
    if problems:
        raise ConversionError(f"{what} do not match the model: " + "; ".join(problems))


# ----------------------------------------------------------------------------- files


_WRAPPER_KEYS = ("state_dict", "model_state_dict", "module", "model")
_STRIP_PREFIXES = ("_forward_module.", "module.")


def load_tensors(path: str, allow_pickle: bool = True) -> dict[str, np.ndarray]:
    """Reads a checkpoint file into {key: numpy array}.

    ``.safetensors`` files are read with numpy only. ``.pt`` / ``.ckpt`` / ``.bin`` pickles need
    torch (extra ``falcon_jax[convert]``); their tensors may sit under ``state_dict`` or
    ``model_state_dict``, and DeepSpeed / DDP prefixes (``_forward_module.``, ``module.``) are removed.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    if path.endswith(".safetensors"):
        from safetensors.numpy import load_file

        try:
            return dict(load_file(path))
        except Exception as e:  # bf16 tensors cannot be read by the numpy backend
            try:
                import torch  # noqa: F401
                from safetensors import safe_open
            except ImportError:
                raise ConversionError(
                    f"{path}: cannot read with numpy ({e}); install torch for bf16 files"
                ) from e
            out = {}
            with safe_open(path, framework="pt") as f:
                for k in f.keys():
                    out[k] = to_numpy(f.get_tensor(k))
            return out
    if not allow_pickle:
        raise ConversionError(f"{path}: only .safetensors files can be read without torch")
    try:
        import torch
    except ImportError as e:
        raise ConversionError(
            f"{path}: reading pickled PyTorch checkpoints needs torch (pip install 'falcon_jax[convert]')"
        ) from e
    obj = torch.load(path, map_location="cpu", weights_only=False)
    for key in _WRAPPER_KEYS:
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping):
        raise ConversionError(
            f"{path}: expected a state dict (or a dict holding 'state_dict'), got {type(obj).__name__}"
        )
    out = {}
    for k, v in obj.items():
        if not hasattr(v, "shape"):
            continue
        for p in _STRIP_PREFIXES:
            while k.startswith(p):
                k = k[len(p) :]
        out[k] = to_numpy(v)
    return out
