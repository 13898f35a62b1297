"""The random-access episode store: what RLDS is converted into once, and what grain reads.

One directory per (dataset, split)::

    <root>/<dataset>/<split>/
        meta.json              counts, views, encodings, image shapes, spec + content hashes
        episodes.npy           (E, 2) int64: first frame row, number of frames
        language.json          E instructions
        action.npy             (N, 7) float32 standardised actions (memory-mapped)
        proprio.npy            (N, P) float32 (memory-mapped)
        intrinsics_<view>.npy  (N, 3, 3) float32, optional
        extrinsics_<view>.npy  (N, 3, 4) float32, optional
        frames.array_record    N records, one per frame: the encoded images of every view
                               (+ zlib float32 depth and packed depth mask)

Why this split: actions and proprio of every dataset fit in a few hundred MB, are needed for
whole chunks (C future steps) and for the statistics pass, and are shared between grain worker
processes through the page cache when memory-mapped. Images are the bulk and are only needed for
the T history frames of a sample, so they live in ArrayRecord (random access by row, parallel
reads) in their source encoding. Episodes are (start, length) ranges into the frame rows, so
overlapping language segments (CALVIN) reference frames without duplicating them.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.data.transforms import StandardEpisode

FORMAT_VERSION = 1
IMAGE_ENCODINGS = ("source", "jpeg", "png", "raw")


# --------------------------------------------------------------------------- record packing
def pack_record(fields: Mapping[str, tuple[str, bytes, tuple[int, ...] | None]]) -> bytes:
    """{name: (format, payload, shape)} → one byte string (JSON header + payloads)."""
    header, blobs, offset = {}, [], 0
    for name, (fmt, payload, shape) in fields.items():
        header[name] = [fmt, offset, len(payload), list(shape) if shape is not None else None]
        blobs.append(payload)
        offset += len(payload)
    head = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<I", len(head)) + head + b"".join(blobs)


def unpack_record(blob: bytes) -> dict[str, tuple[str, memoryview, tuple[int, ...] | None]]:
    (n,) = struct.unpack_from("<I", blob, 0)
    header = json.loads(blob[4 : 4 + n])
    body = memoryview(blob)[4 + n :]
    return {
        k: (fmt, body[off : off + ln], tuple(shape) if shape is not None else None)
        for k, (fmt, off, ln, shape) in header.items()
    }


def encode_image(
    img: Any,
    source_format: str,
    encoding: str,
    quality: int = 95,
    resize: tuple[int, int] | None = None,
) -> tuple[str, bytes, tuple[int, ...]]:
    """One frame → (format, payload, shape) in the store's encoding."""
    from PIL import Image

    if encoding == "source" and resize is None:
        if source_format in ("jpeg", "png"):
            arr_shape = _encoded_shape(img)
            return source_format, bytes(img), arr_shape
        encoding = "png"
    arr = decode_image(source_format, img) if source_format != "raw" else np.asarray(img)
    if resize is not None and arr.shape[:2] != tuple(resize):
        arr = np.asarray(Image.fromarray(arr).resize((resize[1], resize[0]), Image.BICUBIC))
    if encoding == "raw":
        return "raw", np.ascontiguousarray(arr, np.uint8).tobytes(), arr.shape
    fmt = "jpeg" if encoding in ("jpeg",) else "png"
    if encoding == "source":
        fmt = source_format if source_format in ("jpeg", "png") else "png"
    buf = io.BytesIO()
    Image.fromarray(arr).save(
        buf,
        format="JPEG" if fmt == "jpeg" else "PNG",
        **({"quality": quality} if fmt == "jpeg" else {}),
    )
    return fmt, buf.getvalue(), arr.shape


def _encoded_shape(blob: bytes) -> tuple[int, ...]:
    from PIL import Image

    with Image.open(io.BytesIO(bytes(blob))) as im:
        return (im.height, im.width, 3)


def decode_image(fmt: str, payload: Any, shape: Sequence[int] | None = None) -> np.ndarray:
    """A stored frame → (H, W, 3) uint8."""
    if fmt == "raw":
        return np.frombuffer(payload, np.uint8).reshape(shape)
    from PIL import Image

    with Image.open(io.BytesIO(bytes(payload))) as im:
        return np.asarray(im.convert("RGB"))


# --------------------------------------------------------------------------- writer
class _NpyAppender:
    """Streams rows of a fixed trailing shape to disk, then publishes a ``.npy`` — conversion
    memory stays O(1) in the number of frames (DROID has 27 M)."""

    def __init__(self, path: str, dtype=np.float32):
        self.path, self.dtype = path, np.dtype(dtype)
        self._tmp = open(path + ".part", "wb")
        self.rows, self.shape = 0, None

    def append(self, arr: np.ndarray) -> None:
        arr = np.ascontiguousarray(arr, self.dtype)
        if self.shape is None:
            self.shape = arr.shape[1:]
        elif arr.shape[1:] != self.shape:
            raise DataValidationError(
                f"{os.path.basename(self.path)}: rows of shape {arr.shape[1:]} after {self.shape}"
            )
        self._tmp.write(arr.tobytes())
        self.rows += arr.shape[0]

    def close(self) -> None:
        self._tmp.close()
        header = {
            "descr": np.lib.format.dtype_to_descr(self.dtype),
            "fortran_order": False,
            "shape": (self.rows, *(self.shape or ())),
        }
        with open(self.path, "wb") as out, open(self.path + ".part", "rb") as src:
            np.lib.format.write_array_header_1_0(out, header)
            while chunk := src.read(1 << 24):
                out.write(chunk)
        os.remove(self.path + ".part")


class StoreWriter:
    """Writes one (dataset, split) directory; call :meth:`close` to publish ``meta.json``.

    ``meta.json`` is written last, so a crashed conversion leaves no readable store.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        name: str,
        split: str,
        *,
        spec: Mapping | None,
        image_encoding: str = "source",
        jpeg_quality: int = 95,
        image_size: tuple[int, int] | None = None,
        source: str = "",
    ):
        from array_record.python.array_record_module import ArrayRecordWriter

        if image_encoding not in IMAGE_ENCODINGS:
            raise DataValidationError(
                f"image_encoding {image_encoding!r} unknown; expected one of {IMAGE_ENCODINGS}"
            )
        self.dir = os.path.join(os.fspath(root), name, split)
        os.makedirs(self.dir, exist_ok=True)
        if os.path.exists(os.path.join(self.dir, "meta.json")):
            os.remove(os.path.join(self.dir, "meta.json"))
        self.name, self.split, self.spec, self.source = name, split, dict(spec or {}), source
        self.image_encoding, self.jpeg_quality = image_encoding, jpeg_quality
        self.image_size = tuple(image_size) if image_size else None
        self._writer = ArrayRecordWriter(
            os.path.join(self.dir, "frames.array_record"), "group_size:1"
        )
        self._actions = _NpyAppender(os.path.join(self.dir, "action.npy"))
        self._proprio = _NpyAppender(os.path.join(self.dir, "proprio.npy"))
        self._cams: dict[str, _NpyAppender] = {}
        self._episodes: list[tuple[int, int]] = []
        self._language: list[str] = []
        self._frames = 0
        self._views: list[str] | None = None
        self._depth_views: list[str] = []
        self._image_shapes: dict[str, list[int]] = {}
        self._formats: dict[str, str] = {}
        self._hash = hashlib.sha256()

    def add_frames(self, ep: StandardEpisode, *, episode: Any) -> int:
        """Appends the frames of ``ep``; returns the row of its first frame."""
        n = len(ep)
        views = sorted(ep.images)
        if self._views is None:
            self._views, self._depth_views = views, sorted(ep.depth)
            self._proprio_dim = ep.proprio.shape[1]
            self._cam_keys = sorted(
                [f"intrinsics_{v}" for v in ep.intrinsics]
                + [f"extrinsics_{v}" for v in ep.extrinsics]
            )
        else:
            if views != self._views or sorted(ep.depth) != self._depth_views:
                raise DataValidationError(
                    f"{where(self.name, episode, split=self.split)}: camera views "
                    f"{views} / depth {sorted(ep.depth)} differ from the first episode's "
                    f"{self._views} / {self._depth_views}"
                )
            if ep.proprio.shape[1] != self._proprio_dim:
                raise DataValidationError(
                    f"{where(self.name, episode, 'proprio', split=self.split)}: proprio has "
                    f"{ep.proprio.shape[1]} dims, the first episode had {self._proprio_dim}"
                )
        start = self._frames
        for t in range(n):
            fields = {}
            for v in views:
                img = ep.images[v][t]
                fmt, payload, shape = encode_image(
                    img,
                    ep.image_formats[v],
                    self.image_encoding,
                    self.jpeg_quality,
                    self.image_size,
                )
                fields[f"image/{v}"] = (fmt, payload, shape)
                if v not in self._image_shapes:
                    self._image_shapes[v], self._formats[v] = list(shape), fmt
                elif list(shape) != self._image_shapes[v]:
                    raise DataValidationError(
                        f"{where(self.name, episode, 'observation/' + v, split=self.split)}: "
                        f"frame {t} has shape {tuple(shape)}, earlier frames "
                        f"{tuple(self._image_shapes[v])}"
                    )
            for v, depth in ep.depth.items():
                d = np.ascontiguousarray(depth[t], np.float32)
                fields[f"depth/{v}"] = ("zf32", zlib.compress(d.tobytes(), 1), d.shape)
                if v in ep.depth_mask:
                    m = np.asarray(ep.depth_mask[v][t], bool)
                    fields[f"depth_mask/{v}"] = ("bits", np.packbits(m).tobytes(), m.shape)
            self._writer.write(pack_record(fields))
        self._actions.append(ep.action)
        self._proprio.append(ep.proprio)
        cams = {
            **{f"intrinsics_{v}": a for v, a in ep.intrinsics.items()},
            **{f"extrinsics_{v}": a for v, a in ep.extrinsics.items()},
        }
        if sorted(cams) != self._cam_keys:
            raise DataValidationError(
                f"{where(self.name, episode, split=self.split)}: camera arrays {sorted(cams)} "
                f"differ from the first episode's {self._cam_keys}"
            )
        for k, arr in cams.items():
            if k not in self._cams:
                self._cams[k] = _NpyAppender(os.path.join(self.dir, f"{k}.npy"))
            self._cams[k].append(arr)
        self._hash.update(ep.action.astype(np.float32).tobytes())
        self._hash.update(ep.proprio.astype(np.float32).tobytes())
        self._frames += n
        return start

    def add_segment(self, start: int, length: int, language: str, *, episode: Any) -> None:
        """Registers an episode = ``length`` frames from row ``start`` (already written)."""
        if length <= 0:
            raise DataValidationError(
                f"{where(self.name, episode, split=self.split)}: empty episode (0 steps)"
            )
        if start < 0 or start + length > self._frames:
            raise DataValidationError(
                f"{where(self.name, episode, split=self.split)}: segment [{start}, "
                f"{start + length}) outside the {self._frames} written frames"
            )
        self._episodes.append((int(start), int(length)))
        self._language.append(language)
        self._hash.update(f"{start}:{length}:{language}\n".encode())

    def add_episode(self, ep: StandardEpisode, *, episode: Any) -> None:
        start = self.add_frames(ep, episode=episode)
        self.add_segment(start, len(ep), ep.language, episode=episode)

    def close(self) -> dict[str, Any]:
        self._writer.close()
        if not self._episodes:
            raise DataValidationError(
                f"{where(self.name, split=self.split)}: no episodes were written"
            )
        np.save(os.path.join(self.dir, "episodes.npy"), np.asarray(self._episodes, np.int64))
        for appender in [self._actions, self._proprio, *self._cams.values()]:
            appender.close()
        with open(os.path.join(self.dir, "language.json"), "w") as f:
            json.dump(self._language, f)
        meta = {
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "split": self.split,
            "num_episodes": len(self._episodes),
            "num_frames": self._frames,
            "views": self._views,
            "depth_views": self._depth_views,
            "image_shapes": self._image_shapes,
            "image_formats": self._formats,
            "camera_arrays": self._cam_keys,
            "action_dim": 7,
            "proprio_dim": int(self._proprio_dim),
            "spec": self.spec,
            "content_hash": self._hash.hexdigest()[:16],
            "source": self.source,
        }
        with open(os.path.join(self.dir, "meta.json.tmp"), "w") as f:
            json.dump(meta, f, indent=1)
        os.replace(os.path.join(self.dir, "meta.json.tmp"), os.path.join(self.dir, "meta.json"))
        return meta


# --------------------------------------------------------------------------- reader
class EpisodeStore:
    """Read side of one (dataset, split) directory. Picklable: handles open lazily per process."""

    def __init__(self, path: str | os.PathLike, *, dataset: str | None = None):
        self.path = os.fspath(path)
        meta_path = os.path.join(self.path, "meta.json")
        if not os.path.exists(meta_path):
            raise DataValidationError(
                f"{where(dataset)}: no converted store at {self.path!r} (missing meta.json); "
                f"convert it first with `python -m falcon_jax.data.convert`"
            )
        with open(meta_path) as f:
            self.meta = json.load(f)
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise DataValidationError(
                f"{where(dataset)}: store {self.path!r} has format_version "
                f"{self.meta.get('format_version')}, expected {FORMAT_VERSION}; re-convert it"
            )
        self.name = self.meta["name"]
        self.episodes = np.load(os.path.join(self.path, "episodes.npy"))
        with open(os.path.join(self.path, "language.json")) as f:
            self.language: list[str] = json.load(f)
        self._arrays: dict[str, np.ndarray] = {}
        self._frames = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_arrays"], state["_frames"] = {}, None
        return state

    # ------------------------------------------------------------------ arrays
    def array(self, key: str) -> np.ndarray:
        """A memory-mapped per-frame array: ``action``, ``proprio``, ``intrinsics_<view>``…"""
        if key not in self._arrays:
            path = os.path.join(self.path, f"{key}.npy")
            if not os.path.exists(path):
                raise DataValidationError(
                    f"{where(self.name, key=key)}: store {self.path!r} has no array {key!r}"
                )
            self._arrays[key] = np.load(path, mmap_mode="r")
        return self._arrays[key]

    @property
    def actions(self) -> np.ndarray:
        return self.array("action")

    @property
    def proprio(self) -> np.ndarray:
        return self.array("proprio")

    @property
    def num_episodes(self) -> int:
        return int(self.meta["num_episodes"])

    @property
    def num_frames(self) -> int:
        return int(self.meta["num_frames"])

    # ------------------------------------------------------------------ frames
    def _frame_source(self):
        if self._frames is None:
            import grain

            self._frames = grain.sources.ArrayRecordDataSource(
                [os.path.join(self.path, "frames.array_record")]
            )
        return self._frames

    def read_frames(self, rows: Sequence[int]) -> list[dict[str, tuple[str, memoryview, Any]]]:
        """Raw (still encoded) records of the given frame rows."""
        src = self._frame_source()
        blobs = src.__getitems__([int(r) for r in rows])
        return [unpack_record(b) for b in blobs]


def decode_field(fmt: str, payload: Any, shape: Sequence[int] | None) -> np.ndarray:
    """Decodes one packed field (image, depth or depth mask)."""
    if fmt == "zf32":
        return np.frombuffer(zlib.decompress(bytes(payload)), np.float32).reshape(shape)
    if fmt == "bits":
        n = int(np.prod(shape))
        return np.unpackbits(np.frombuffer(payload, np.uint8))[:n].reshape(shape).astype(bool)
    return decode_image(fmt, payload, shape)


def store_path(root: str | os.PathLike, name: str, split: str) -> str:
    return os.path.join(os.fspath(root), name, split)


def available_splits(root: str | os.PathLike, name: str) -> list[str]:
    d = os.path.join(os.fspath(root), name)
    if not os.path.isdir(d):
        return []
    return sorted(s for s in os.listdir(d) if os.path.exists(os.path.join(d, s, "meta.json")))
