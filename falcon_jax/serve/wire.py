"""The wire format of openpi's websocket policy protocol: msgpack with a numpy extension.

An ``np.ndarray`` travels as the map ``{b"__ndarray__": True, b"data": <raw bytes, C order>,
b"dtype": <dtype.str, e.g. "|u1", "<f4">, b"shape": [d0, d1, ...]}`` and a numpy scalar
(``np.generic``) as ``{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}``; the
marker keys are msgpack *bin* strings, every other key is whatever the sender used (str here).
This is byte-compatible with ``openpi_client.msgpack_numpy`` (written independently of it).

Decoding is strict because it faces the network: only bool / integer / unsigned / float dtypes
(no object, void or complex arrays), a shape of non-negative integers, and a buffer whose length
is exactly ``prod(shape) * itemsize``; anything else raises :class:`WireError` naming the problem.
Decoded arrays are read-only views of the message buffer.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

NDARRAY = b"__ndarray__"
NPGENERIC = b"__npgeneric__"
# bool, signed int, unsigned int, float: what observations and actions are made of.
ALLOWED_KINDS = "biuf"


class WireError(ValueError):
    """A message that is not valid msgpack-numpy (the text names what is wrong)."""


def _encode(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays / scalars → the extension maps."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in ALLOWED_KINDS:
        raise WireError(f"cannot send an array of dtype {obj.dtype} (kind {obj.dtype.kind!r})")
    if isinstance(obj, np.ndarray):
        return {
            NDARRAY: True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {NPGENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "__array__"):  # jax arrays and other array-likes go as numpy arrays
        return _encode(np.asarray(obj))
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _dtype(spec: Any, what: str) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", "replace")
    if not isinstance(spec, str):
        raise WireError(f"{what}: dtype must be a string like '<f4', got {type(spec).__name__}")
    try:
        dtype = np.dtype(spec)
    except TypeError as e:
        raise WireError(f"{what}: unknown dtype {spec!r}") from e
    if dtype.kind not in ALLOWED_KINDS:
        raise WireError(
            f"{what}: dtype {spec!r} (kind {dtype.kind!r}) is not allowed; "
            "expected a bool, integer or float dtype"
        )
    return dtype


def _decode(obj: dict) -> Any:
    """msgpack ``object_hook``: the extension maps → numpy arrays / scalars; other maps as they are."""
    if NDARRAY in obj:
        dtype = _dtype(obj.get(b"dtype"), "array")
        shape = obj.get(b"shape")
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise WireError(f"array: shape must be a list of non-negative integers, got {shape!r}")
        data = obj.get(b"data")
        if not isinstance(data, bytes):
            raise WireError(f"array: data must be bytes, got {type(data).__name__}")
        want = math.prod(shape) * dtype.itemsize
        if len(data) != want:
            raise WireError(
                f"array: {len(data)} data bytes for shape {tuple(shape)} of {dtype.str} "
                f"(expected {want})"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if NPGENERIC in obj:
        dtype = _dtype(obj.get(b"dtype"), "scalar")
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as e:
            raise WireError(f"scalar: {obj.get(b'data')!r} is not a {dtype.str} value") from e
    return obj


def packb(obj: Any) -> bytes:
    """``obj`` (dicts, lists, str, numbers, numpy arrays / scalars) → one msgpack message."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """One msgpack message → Python objects with numpy arrays; :class:`WireError` if malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary msgpack message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except WireError:
        raise
    except Exception as e:  # msgpack's own errors: truncated data, extra bytes, bad UTF-8, ...
        raise WireError(f"not a valid msgpack message ({type(e).__name__}: {e})") from e
