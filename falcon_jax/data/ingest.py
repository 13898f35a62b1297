"""One-off conversion of RLDS (TFDS), CALVIN and LeRobot data into the random-access store.

Usage::

    # an OXE / RLDS dataset from a local TFDS data dir (every split it has)
    python -m falcon_jax.data.ingest rlds --data_dir /data/oxe --name bridge_orig --out /data/store
    # a whole named mix
    python -m falcon_jax.data.ingest rlds --data_dir /data/oxe --mix oxe_magic_soup --out /data/store
    # a custom RLDS dataset declared by a spec (JSON with the DatasetSpec fields)
    python -m falcon_jax.data.ingest rlds --data_dir /data --name my_robot --spec my_robot.json ...
    # every dataset of a training config (custom datasets declare their spec in config.data)
    python -m falcon_jax.data.ingest config --config configs/oxe.py --data_dir /data/oxe --out /data/store
    # CALVIN (ABC→D: training = envs A, B, C; validation = env D)
    python -m falcon_jax.data.ingest calvin --task_dir /data/calvin/task_ABC_D --name calvin_abc_d --out /data/store
    # a LeRobot v2.1 / v3.0 dataset on local disk (mapping: docs/data.md, falcon_jax/data/lerobot.py)
    python -m falcon_jax.data.ingest lerobot --root /data/lerobot/my_arm --name my_arm --mapping m.json --out /data/store

Images keep their source encoding by default (``--image_encoding source``: the JPEG bytes of OXE
are copied, not re-encoded); ``--image_size H W`` stores them pre-resized (re-encoded), which
halves decode time at 224² (see docs/data.md for measurements).

A dataset's splits are written into hidden ``.<split>.partial-*`` siblings and renamed into
place only once every split is complete: a failed conversion (a truncated TFRecord shard is
reported with its file, record and byte offset) publishes nothing and keeps a previous store.
The command exits with status 2 and the error on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.data.registry import DatasetSpec, get_spec
from falcon_jax.data.store import StoreWriter
from falcon_jax.data.transforms import StandardEpisode


def progress_bar(iterable, total, desc, enabled, unit="ep"):
    """``iterable`` wrapped in a tqdm bar (a bare bar when ``iterable`` is None), or unchanged
    when disabled. Every converter's progress display."""
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, dynamic_ncols=True)


@contextlib.contextmanager
def publish_together() -> Iterator[list[StoreWriter]]:
    """Collects the StoreWriters of one dataset's splits (each closed with ``publish=False``)
    and publishes them only once every split is written; an exception aborts them all, so a
    failed conversion publishes no split and leaves a previous store of the dataset as it was.
    Every converter writes its splits inside it.
    """
    writers: list[StoreWriter] = []
    try:
        yield writers
    except BaseException:
        for writer in writers:
            writer.abort()
        raise
    for writer in writers:
        writer.publish()


def write_episodes(
    episodes: Iterable[StandardEpisode],
    out: str,
    name: str,
    split: str,
    *,
    spec: Mapping | None = None,
    image_encoding: str = "source",
    image_size: Sequence[int] | None = None,
    jpeg_quality: int = 95,
    source: str = "",
) -> dict[str, Any]:
    """Writes already-standardised episodes (e.g. made in memory by a test or a simulator)."""
    with StoreWriter(
        out,
        name,
        split,
        spec=spec,
        image_encoding=image_encoding,
        image_size=tuple(image_size) if image_size else None,
        jpeg_quality=jpeg_quality,
        source=source,
    ) as writer:
        for i, ep in enumerate(episodes):
            writer.add_episode(ep, episode=i)
        return writer.close()


def convert_rlds(
    data_dir: str,
    name: str,
    out: str,
    *,
    splits: Sequence[str] | None = None,
    spec: DatasetSpec | Mapping | str | None = None,
    version: str | None = None,
    image_encoding: str = "source",
    image_size: Sequence[int] | None = None,
    jpeg_quality: int = 95,
    max_episodes: int | None = None,
    skip_unlabeled: bool = False,
    progress: bool = True,
) -> dict[str, dict]:
    """Converts every (or the given) split of one RLDS dataset. Returns ``{split: meta}``."""
    from falcon_jax.data import rlds_reader
    from falcon_jax.data.transforms import standardize_episode

    spec = get_spec(name, spec)
    builder = rlds_reader.open_builder(data_dir, name, version)
    rlds_reader.validate_features(builder, spec)
    formats = rlds_reader.image_formats(builder, spec)
    metas = {}
    with publish_together() as writers:
        for split in splits or rlds_reader.split_names(builder):
            writer = StoreWriter(
                out,
                name,
                split,
                spec=spec.to_dict(),
                image_encoding=image_encoding,
                image_size=tuple(image_size) if image_size else None,
                jpeg_quality=jpeg_quality,
                source=str(builder.data_dir),
            )
            writers.append(writer)
            info = builder.info.splits
            total = info[split].num_examples if split in info else None
            if max_episodes is not None and total is not None:
                total = min(total, max_episodes)
            skipped = 0
            it = rlds_reader.iter_episodes(builder, split, spec, max_episodes=max_episodes)
            for i, steps, _ in progress_bar(it, total, f"{name}/{split}", progress):
                ep = standardize_episode(steps, spec, episode=i, image_formats=formats)
                if not ep.language.strip() and spec.language:
                    if skip_unlabeled:
                        skipped += 1
                        continue
                writer.add_episode(ep, episode=i)
            meta = writer.close(publish=False)
            meta["skipped_unlabeled"] = skipped
            metas[split] = meta
    return metas


def convert_calvin(
    task_dir: str,
    out: str,
    *,
    name: str = "calvin",
    splits: Sequence[str] = ("train", "val"),
    image_encoding: str = "source",
    image_size: Sequence[int] | None = None,
    jpeg_quality: int = 95,
    with_depth: bool = True,
    max_segments: int | None = None,
    progress: bool = True,
) -> dict[str, dict]:
    """Converts a CALVIN task directory (``training`` → ``train``, ``validation`` → ``val``)."""
    from falcon_jax.data.calvin import calvin_split_dir, iter_calvin_chunks, load_annotations

    metas = {}
    with publish_together() as writers:
        for split in splits:
            split_dir = calvin_split_dir(task_dir, split)
            n_seg = len(load_annotations(split_dir, dataset=name))
            writer = StoreWriter(
                out,
                name,
                split,
                spec={"name": name, "source_format": "calvin"},
                image_encoding=image_encoding,
                image_size=tuple(image_size) if image_size else None,
                jpeg_quality=jpeg_quality,
                source=split_dir,
            )
            writers.append(writer)
            segments_total = min(n_seg, max_segments or n_seg)
            bar = progress_bar(None, segments_total, f"{name}/{split}", progress, unit="seg")
            for first, ep, segments in iter_calvin_chunks(
                split_dir, dataset=name, with_depth=with_depth, max_segments=max_segments
            ):
                row0 = writer.add_frames(ep, episode=first)
                for s, e, text in segments:
                    writer.add_segment(row0 + (s - first), e - s + 1, text, episode=s)
                if bar is not None:
                    bar.update(len(segments))
            if bar is not None:
                bar.close()
            metas[split] = writer.close(publish=False)
    return metas


def convert_config(
    config: Any, raw_data_dir: str, *, out: str | None = None, **kw
) -> dict[str, dict[str, dict]]:
    """Converts every RLDS dataset of a ``config.data`` (its mix and explicit entries), using
    each entry's ``spec`` when it declares one — a custom dataset needs no code, only config.

    ``out`` defaults to ``config.data.data_dir``. Returns ``{name: {split: meta}}``.
    """
    from falcon_jax.data.pipeline import _as_config, _entries

    cfg = _as_config(config)
    out = out or cfg.data_dir
    if not out:
        raise DataValidationError("convert_config: config.data.data_dir is empty and no out given")
    metas = {}
    for name, _, entry in _entries(cfg):
        spec = entry.spec if entry is not None and entry.spec else None
        metas[name] = convert_rlds(
            raw_data_dir, name, out, spec=spec, skip_unlabeled=cfg.skip_unlabeled, **kw
        )
    return metas


def _load_config_file(path: str):
    """``configs/x.py[:arg]`` → its ``get_config(arg)`` (ml_collections convention)."""
    import importlib.util

    file, _, arg = path.partition(":")
    spec = importlib.util.spec_from_file_location("_falcon_data_config", file)
    if spec is None or spec.loader is None:
        raise DataValidationError(f"--config {file!r}: cannot import this file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise DataValidationError(f"--config {file!r}: defines no get_config()")
    return module.get_config(arg) if arg else module.get_config()


# --------------------------------------------------------------------------- command line
# One ``_add_<source>`` per subcommand: it declares the subparser and sets ``run`` to a function
# ``(args, **common) -> {name: {split: meta}}``; a new source is one more such pair in
# _SUBCOMMANDS (``common`` = the encoding / progress options every source shares).
def _episode_selection() -> argparse.ArgumentParser:
    """The options that choose what of a dataset is converted (sources with episode splits)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--split", nargs="*", default=None, help="splits (default: all)")
    p.add_argument("--max_episodes", type=int, default=None)
    return p


def _add_rlds(sub, common: argparse.ArgumentParser) -> None:
    r = sub.add_parser(
        "rlds", parents=[common, _episode_selection()], help="an RLDS/TFDS dataset (or a named mix)"
    )
    r.add_argument("--data_dir", required=True)
    g = r.add_mutually_exclusive_group(required=True)
    g.add_argument("--name", help="TFDS builder name, e.g. bridge_orig")
    g.add_argument("--mix", help="a named mix of falcon_jax.data.mixes: converts every member")
    r.add_argument(
        "--spec",
        default=None,
        help="JSON file with a custom DatasetSpec, or a registered spec name to reuse "
        "(e.g. falcon_sim for falcon_jax.envs.collect datasets)",
    )
    r.add_argument("--version", default=None)
    r.add_argument(
        "--skip_unlabeled",
        action="store_true",
        help="drop episodes without an instruction (counted in the report)",
    )
    r.set_defaults(run=_run_rlds)


def _run_rlds(args, **common) -> dict[str, dict[str, dict]]:
    from falcon_jax.data.mixes import resolve_mix

    names = [args.name] if args.name else [n for n, _ in resolve_mix(args.mix)]
    spec = None
    if args.spec and args.spec.endswith(".json"):
        with open(args.spec) as f:
            spec = json.load(f)
    elif args.spec:
        spec = args.spec  # a registered spec reused under --name (e.g. falcon_sim)
    return {
        n: convert_rlds(
            args.data_dir,
            n,
            args.out,
            splits=args.split,
            spec=spec,
            version=args.version,
            max_episodes=args.max_episodes,
            skip_unlabeled=args.skip_unlabeled,
            **common,
        )
        for n in names
    }


def _add_calvin(sub, common: argparse.ArgumentParser) -> None:
    c = sub.add_parser("calvin", parents=[common], help="a CALVIN task directory")
    c.add_argument("--task_dir", required=True)
    c.add_argument("--name", default="calvin")
    c.add_argument("--split", nargs="*", default=["train", "val"])
    c.add_argument("--no_depth", action="store_true")
    c.add_argument("--max_segments", type=int, default=None)
    c.set_defaults(run=_run_calvin)


def _run_calvin(args, **common) -> dict[str, dict[str, dict]]:
    return {
        args.name: convert_calvin(
            args.task_dir,
            args.out,
            name=args.name,
            splits=args.split,
            with_depth=not args.no_depth,
            max_segments=args.max_segments,
            **common,
        )
    }


def _add_config(sub, common: argparse.ArgumentParser) -> None:
    k = sub.add_parser(
        "config", parents=[common], help="every RLDS dataset of a training config's config.data"
    )
    k.add_argument("--config", required=True, help="configs/x.py[:arg] defining get_config()")
    k.add_argument("--data_dir", required=True, help="the raw TFDS data dir")
    k.set_defaults(run=_run_config)


def _run_config(args, **common) -> dict[str, dict[str, dict]]:
    return convert_config(_load_config_file(args.config), args.data_dir, out=args.out, **common)


def _add_lerobot(sub, common: argparse.ArgumentParser) -> None:
    from falcon_jax.data.lerobot import add_subcommand

    add_subcommand(sub, [common, _episode_selection()])


_SUBCOMMANDS = (_add_rlds, _add_calvin, _add_config, _add_lerobot)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m falcon_jax.data.ingest", description=__doc__.split("\n\n")[0]
    )
    sub = parser.add_subparsers(dest="source", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, help="store root directory")
    common.add_argument(
        "--image_encoding", default="source", choices=["source", "jpeg", "png", "raw"]
    )
    common.add_argument(
        "--image_size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        default=None,
        help="store images pre-resized to H×W (bicubic)",
    )
    common.add_argument("--jpeg_quality", type=int, default=95)
    common.add_argument("--no_progress", action="store_true")
    for add in _SUBCOMMANDS:
        add(sub, common)

    args = parser.parse_args(argv)
    try:
        metas = args.run(
            args,
            image_encoding=args.image_encoding,
            image_size=args.image_size,
            jpeg_quality=args.jpeg_quality,
            progress=not args.no_progress,
        )
    except DataValidationError as e:
        # the failing dataset published no split (see publish_together); datasets of a mix
        # converted before it are complete and kept
        print(f"error: {e}", file=sys.stderr)
        return 2
    for n, per_split in metas.items():
        for split, m in per_split.items():
            print(
                f"{where(n, split=split)}: {m['num_episodes']} episodes, {m['num_frames']} "
                f"frames, views {m['views']} {m['image_formats']}, depth {m['depth_views']}, "
                f"proprio {m['proprio_dim']}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
