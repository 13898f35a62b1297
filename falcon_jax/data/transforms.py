"""Numpy standardisation of one RLDS episode according to its :class:`DatasetSpec`.

Pure numpy, no TensorFlow: the same code standardises a TFDS episode at conversion time and a
test's hand-made episode. Input is one episode as a nested dict of *batched* step arrays
(leading axis = step), exactly what ``steps.batch(n)`` of an RLDS dataset yields.
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Mapping
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.data.registry import DatasetSpec, Field


@dataclasses.dataclass
class StandardEpisode:
    """One episode in the standard schema (see :mod:`falcon_jax.data.registry`).

    ``images[view]`` is either a list of N encoded frames (``bytes``; JPEG/PNG as stored by the
    source) or a uint8 array (N, H, W, 3); ``image_formats[view]`` says which.
    """

    images: dict[str, Any]
    image_formats: dict[str, str]
    action: np.ndarray  # (N, 7) float32
    proprio: np.ndarray  # (N, P) float32
    language: str
    depth: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # (N, H, W) f32
    depth_mask: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # (N, H, W) bool
    intrinsics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # (N, 3, 3)
    extrinsics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # (N, 3, 4)

    def __len__(self) -> int:
        return int(self.action.shape[0])


# --------------------------------------------------------------------------- gripper rules
def rel2abs_gripper(actions: np.ndarray) -> np.ndarray:
    """Relative gripper commands (+1 close, −1 open, 0 no-op) → absolute state (1 = open).

    Matches Octo's ``rel2abs_gripper_actions``: the state before the first command is the
    opposite of that command (open if there is none), no-ops keep the previous state.
    """
    a = np.asarray(actions, np.float32).reshape(-1)
    thresh = np.where(a < -0.1, 1, np.where(a > 0.1, -1, 0))
    nonzero = np.flatnonzero(thresh)
    state = 1 if nonzero.size == 0 else -int(thresh[nonzero[0]])
    out = np.empty(a.shape, np.float32)
    for i, t in enumerate(thresh):
        if t != 0:
            state = int(t)
        out[i] = state
    return out / 2 + 0.5


def binarize_gripper(actions: np.ndarray) -> np.ndarray:
    """Continuous gripper position → {0, 1}; in-between values take the next settled state.

    Matches Octo's ``binarize_gripper_actions`` (reverse scan; a trailing in-between chunk keeps
    the raw last value, as upstream).
    """
    a = np.asarray(actions, np.float32).reshape(-1)
    out = np.empty(a.shape, np.float32)
    if a.size == 0:
        return out
    carry = float(a[-1])
    for i in range(a.size - 1, -1, -1):
        if a[i] > 0.95:
            carry = 1.0
        elif a[i] < 0.05:
            carry = 0.0
        out[i] = carry
    return out


def apply_gripper_rule(values: np.ndarray, rule: str) -> np.ndarray:
    v = np.asarray(values, np.float32).reshape(-1)
    if rule == "none":
        return v
    if rule == "clip01":
        return np.clip(v, 0.0, 1.0)
    if rule == "invert":
        return 1.0 - v
    if rule == "clip01_invert":
        return 1.0 - np.clip(v, 0.0, 1.0)
    if rule == "rel2abs":
        return rel2abs_gripper(v)
    if rule == "binarize":
        return binarize_gripper(v)
    if rule == "pm1_to_01":
        return (v + 1.0) / 2.0
    if rule == "bool":
        return v.astype(bool).astype(np.float32)
    if rule == "divide255_invert":
        return 1.0 - v / 255.0
    raise DataValidationError(f"unknown gripper rule {rule!r}")


def quat_to_euler(quat_xyzw: np.ndarray) -> np.ndarray:
    """(…, 4) quaternions (x, y, z, w) → (…, 3) roll-pitch-yaw, R = Rz(yaw)·Ry(pitch)·Rx(roll).

    The convention of ``tensorflow_graphics.geometry.transformation.euler.from_quaternion``
    used by the OXE transforms of furniture_bench / iamlab_cmu_pickup_insert.
    """
    q = np.asarray(quat_xyzw, np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1).astype(np.float32)


# --------------------------------------------------------------------------- field access
def lookup(
    tree: Mapping[str, Any], path: tuple[str, ...] | str, *, dataset: str, episode: Any
) -> Any:
    """``tree['a']['b']`` for path ``a/b``, or a clear error naming the missing key."""
    if isinstance(path, str):
        path = tuple(path.split("/"))
    node: Any = tree
    for i, part in enumerate(path):
        if not isinstance(node, Mapping) or part not in node:
            have = sorted(node) if isinstance(node, Mapping) else type(node).__name__
            raise DataValidationError(
                f"{where(dataset, episode, '/'.join(path))}: missing key "
                f"{'/'.join(path[: i + 1])!r}; available here: {have}"
            )
        node = node[part]
    return node


def select(tree: Mapping[str, Any], expr: str, n: int, *, dataset: str, episode: Any) -> np.ndarray:
    """Evaluates a field expression on batched steps → float32 array (N, d)."""
    f = Field.parse(expr)
    if f.kind == "zeros":
        return np.zeros((n, f.size), np.float32)
    if f.kind == "ones":
        return np.ones((n, f.size), np.float32)
    raw = lookup(tree, f.path, dataset=dataset, episode=episode)
    arr = np.asarray(raw)
    if arr.dtype.kind not in "biuf":
        raise DataValidationError(
            f"{where(dataset, episode, f.key)}: expected a numeric array, got dtype {arr.dtype}"
        )
    if arr.shape[:1] != (n,):
        raise DataValidationError(
            f"{where(dataset, episode, f.key)}: expected {n} steps on the leading axis, got "
            f"shape {arr.shape}"
        )
    arr = arr.astype(np.float32).reshape(n, -1)
    if f.index is not None:
        if isinstance(f.index, int):
            if not -arr.shape[1] <= f.index < arr.shape[1]:
                raise DataValidationError(
                    f"{where(dataset, episode, f.key)}: index [{f.index}] out of range for "
                    f"per-step shape ({arr.shape[1]},)"
                )
            arr = arr[:, f.index : f.index + 1] if f.index != -1 else arr[:, -1:]
        else:
            arr = arr[:, f.index]
    if f.kind == "quat2euler":
        if arr.shape[1] != 4:
            raise DataValidationError(
                f"{where(dataset, episode, f.key)}: quat2euler expects 4 values (x, y, z, w), "
                f"got {arr.shape[1]}"
            )
        arr = quat_to_euler(arr)
    return arr


def _decode_language(raw: Any, encoding: str) -> str:
    if encoding == "unicode_codepoints":
        codes = np.asarray(raw).reshape(-1)
        end = np.flatnonzero(codes == 0)
        codes = codes[: end[0]] if end.size else codes
        return "".join(chr(int(c)) for c in codes)
    if isinstance(raw, bytes):
        return raw.decode("utf-8")
    if isinstance(raw, np.ndarray) and raw.shape == ():
        return _decode_language(raw.item(), encoding)
    return str(raw)


def decode_depth_frame(frame: Any) -> np.ndarray:
    """A stored depth frame (array or PNG bytes) → (H, W) float32 in the dataset's units."""
    if isinstance(frame, (bytes, np.bytes_)):
        from PIL import Image

        frame = np.asarray(Image.open(io.BytesIO(frame)))
    arr = np.asarray(frame)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    return arr.astype(np.float32)


# --------------------------------------------------------------------------- episode transform
def standardize_episode(
    steps: Mapping[str, Any],
    spec: DatasetSpec,
    *,
    episode: Any,
    image_formats: Mapping[str, str] | None = None,
) -> StandardEpisode:
    """One RLDS episode (batched steps) → :class:`StandardEpisode`.

    Args:
      steps: nested dict of arrays with a leading step axis (``observation/...``, ``action``…).
      spec: the dataset's spec.
      episode: an identifier for error messages.
      image_formats: view → "jpeg" / "png" / "raw" for images given as encoded bytes; when
        absent, bytes are sniffed and arrays are "raw".
    """
    name = spec.name
    try:
        n = len(np.asarray(lookup(steps, ("is_first",), dataset=name, episode=episode)))
    except DataValidationError:
        first = spec.arm[0] if not spec.arm[0].startswith(("zeros", "ones")) else spec.gripper
        n = len(np.asarray(lookup(steps, Field.parse(first).path, dataset=name, episode=episode)))
    if n == 0:
        raise DataValidationError(f"{where(name, episode)}: empty episode (0 steps)")

    arm = np.concatenate(
        [select(steps, e, n, dataset=name, episode=episode) for e in spec.arm], axis=1
    )
    if arm.shape[1] != 6:
        raise DataValidationError(
            f"{where(name, episode, 'action')}: arm fields {list(spec.arm)} give {arm.shape[1]} "
            f"dims, expected 6 (delta xyz + delta roll-pitch-yaw)"
        )
    if spec.gripper.startswith("const:"):
        grip = np.full((n,), float(spec.gripper.split(":", 1)[1]), np.float32)
    else:
        g = select(steps, spec.gripper, n, dataset=name, episode=episode)
        if g.shape[1] != 1:
            raise DataValidationError(
                f"{where(name, episode, Field.parse(spec.gripper).key)}: gripper field "
                f"{spec.gripper!r} gives {g.shape[1]} values per step, expected 1"
            )
        grip = g[:, 0]
    if spec.proprio:
        proprio = np.concatenate(
            [select(steps, e, n, dataset=name, episode=episode) for e in spec.proprio], axis=1
        )
    else:
        proprio = np.zeros((n, 1), np.float32)

    keep = np.arange(n)
    if spec.drop_first_step:
        keep = keep[1:]
        grip = grip[1:]
        arm = arm[1:]
    grip = apply_gripper_rule(grip, spec.gripper_rule)
    if spec.relabel_arm_from_state:
        state = select(steps, spec.relabel_arm_from_state, n, dataset=name, episode=episode)[keep]
        if state.shape[1] != 6:
            raise DataValidationError(
                f"{where(name, episode, Field.parse(spec.relabel_arm_from_state).key)}: "
                f"relabelling needs a 6-D EEF state, got {state.shape[1]}"
            )
        arm = state[1:] - state[:-1]
        grip = grip[:-1]
        keep = keep[:-1]
    if keep.size == 0:
        raise DataValidationError(
            f"{where(name, episode)}: episode has {n} steps, none left after the spec's "
            f"step drops (drop_first_step={spec.drop_first_step}, "
            f"relabel={bool(spec.relabel_arm_from_state)})"
        )
    action = np.concatenate([arm, grip[:, None]], axis=1).astype(np.float32)
    bad = ~np.isfinite(action)
    if bad.any():
        t, d = np.argwhere(bad)[0]
        raise DataValidationError(
            f"{where(name, episode, 'action')}: non-finite value {action[t, d]} at step "
            f"{int(keep[t])}, dim {int(d)}"
        )
    proprio = proprio[keep]
    if not np.isfinite(proprio).all():
        t, d = np.argwhere(~np.isfinite(proprio))[0]
        raise DataValidationError(
            f"{where(name, episode, 'proprio')}: non-finite value at step {int(keep[t])}, "
            f"dim {int(d)}"
        )

    language = ""
    if spec.language:
        lang_raw = lookup(steps, Field.parse(spec.language).path, dataset=name, episode=episode)
        lang_arr = (
            np.asarray(lang_raw, dtype=object)
            if spec.language_encoding == "text"
            else np.asarray(lang_raw)
        )
        if lang_arr.shape[:1] != (n,):
            raise DataValidationError(
                f"{where(name, episode, spec.language)}: expected one instruction per step "
                f"({n}), got shape {lang_arr.shape}"
            )
        language = _decode_language(lang_arr[keep[0]], spec.language_encoding)

    images: dict[str, Any] = {}
    formats: dict[str, str] = {}
    obs = lookup(steps, ("observation",), dataset=name, episode=episode)
    for view, key in spec.images.items():
        raw = _images_of(
            lookup(obs, (key,), dataset=name, episode=episode),
            n,
            name,
            episode,
            f"observation/{key}",
        )
        if isinstance(raw, np.ndarray):
            images[view] = raw[keep]
            formats[view] = "raw"
        else:
            images[view] = [raw[i] for i in keep]
            fmt = (image_formats or {}).get(view) or _sniff(images[view][0])
            formats[view] = fmt
    ep = StandardEpisode(
        images=images,
        image_formats=formats,
        action=action,
        proprio=proprio.astype(np.float32),
        language=language,
    )
    for view, key in spec.depth.items():
        raw = lookup(obs, (key,), dataset=name, episode=episode)
        frames = [decode_depth_frame(raw[i]) for i in keep]
        ep.depth[view] = np.stack(frames)
    for view, key in spec.depth_mask.items():
        ep.depth_mask[view] = np.asarray(lookup(obs, (key,), dataset=name, episode=episode), bool)[
            keep
        ]
    for table, out, shape in (
        (spec.intrinsics, ep.intrinsics, (3, 3)),
        (spec.extrinsics, ep.extrinsics, (3, 4)),
    ):
        for view, key in table.items():
            arr = np.asarray(lookup(obs, (key,), dataset=name, episode=episode), np.float32)
            if arr.shape[1:] != shape:
                raise DataValidationError(
                    f"{where(name, episode, 'observation/' + key)}: expected per-step shape "
                    f"{shape}, got {arr.shape[1:]}"
                )
            out[view] = arr[keep]
    return ep


def _images_of(raw: Any, n: int, dataset: str, episode: Any, key: str):
    if isinstance(raw, np.ndarray) and raw.dtype == np.uint8:
        if raw.ndim != 4 or raw.shape[0] != n or raw.shape[-1] != 3:
            raise DataValidationError(
                f"{where(dataset, episode, key)}: expected uint8 images of shape ({n}, H, W, 3), "
                f"got {raw.shape}"
            )
        return raw
    if isinstance(raw, np.ndarray) and raw.dtype != object and raw.dtype.kind != "S":
        raise DataValidationError(
            f"{where(dataset, episode, key)}: expected uint8 images or encoded bytes, got dtype "
            f"{raw.dtype} with shape {raw.shape}"
        )
    frames = list(raw)
    if len(frames) != n:
        raise DataValidationError(
            f"{where(dataset, episode, key)}: expected {n} frames, got {len(frames)}"
        )
    return frames


def _sniff(blob: bytes) -> str:
    if blob[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if blob[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    raise DataValidationError(f"cannot tell the image encoding of bytes starting {blob[:8]!r}")
