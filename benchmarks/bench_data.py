"""Data-pipeline throughput (samples/s) on the host CPU.

Builds a synthetic Bridge-like store (256×256 JPEG frames, a second camera, 7-D actions), then
times ``make_dataset`` batches for window 1 and 16 at 224², with and without augmentation, for
the store encodings worth choosing between (source JPEG at 256², JPEG pre-resized to 224² at
conversion, raw uint8). Prints a table and a JSON line.

    python benchmarks/bench_data.py            # full run (a few minutes on 2 cores)
    python benchmarks/bench_data.py --quick    # CI smoke run
    python benchmarks/bench_data.py --workers 2 --threads 1 --json out.json

Pin the cores with ``taskset -c 0,1`` to measure "per 2 cores" on a bigger host. The
``samples/CPU-s`` column (in-process runs) divides by the CPU time the pipeline actually used,
so it is the per-core cost even on a shared, oversubscribed machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from falcon_jax.data import DataConfig, make_dataset  # noqa: E402
from falcon_jax.data.ingest import write_episodes  # noqa: E402
from falcon_jax.data.transforms import StandardEpisode  # noqa: E402


class _Tokenizer:
    def batch(self, texts, max_length):
        ids = np.zeros((len(texts), max_length), np.int32)
        mask = np.zeros((len(texts), max_length), bool)
        for i, t in enumerate(texts):
            n = min(len(t.split()) + 2, max_length)
            ids[i, :n] = np.arange(n)
            mask[i, :n] = True
        return ids, mask


def _frames(rng, n, hw):
    """Natural-ish frames (smooth gradients + noise + blobs) so JPEG sizes are realistic."""
    h, w = hw
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        blob = 120 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * (w / 8) ** 2))
        base = np.stack([x / w * 200 + blob, y / h * 180, 90 + blob * 0.5], -1)
        out[t] = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
    return out


def build_store(root, episodes, steps, hw=(256, 256)):
    rng = np.random.default_rng(0)
    eps = []
    for e in range(episodes):
        eps.append(
            StandardEpisode(
                images={"primary": _frames(rng, steps, hw), "secondary": _frames(rng, steps, hw)},
                image_formats={"primary": "raw", "secondary": "raw"},
                action=rng.normal(size=(steps, 7)).astype(np.float32),
                proprio=rng.normal(size=(steps, 8)).astype(np.float32),
                language=f"put the object {e % 7} in the bowl",
            )
        )
    sizes = {}
    for label, enc, size in (
        ("jpeg256", "jpeg", None),
        ("jpeg224", "jpeg", (224, 224)),
        ("raw256", "raw", None),
    ):
        write_episodes(
            eps,
            root,
            f"bench_{label}",
            "train",
            image_encoding=enc,
            image_size=size,
            jpeg_quality=95,
        )
        path = os.path.join(root, f"bench_{label}", "train", "frames.array_record")
        sizes[label] = os.path.getsize(path) / (episodes * steps)
    return sizes


def measure(root, label, window, augment, *, batches, batch_size, workers, threads):
    cfg = DataConfig(
        data_dir=root,
        datasets=[f"bench_{label}"],
        batch_size=batch_size,
        window=window,
        chunk=5,
        image_size=(224, 224),
        val_fraction=0.0,
        augment={"enabled": augment},
        num_workers=workers,
        read_threads=threads,
        prefetch_batches=max(2, threads),
        verbose=False,
    )
    it, _ = make_dataset(cfg, _Tokenizer(), seed=0)
    # warm-up: worker start-up and the prefetch buffer fill would inflate short runs
    for _ in range(cfg.prefetch_batches + max(workers, 1) * cfg.worker_buffer_size + 1):
        next(it)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(it)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    del it
    n = batches * batch_size
    # CPU seconds of this process (all its threads); worker processes are not counted, so the
    # per-core figure is only reported for in-process runs
    return n / dt, (n / cpu if workers == 0 and cpu > 0 else float("nan"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny run for CI smoke tests")
    p.add_argument("--workers", type=int, default=0, help="grain worker processes")
    p.add_argument("--threads", type=int, default=2, help="read/decode threads per process")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)
    episodes, steps = (4, 20) if args.quick else (24, 40)
    batch_size = 4 if args.quick else 16
    results = {
        "cores": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)),
        "workers": args.workers,
        "threads": args.threads,
        "batch_size": batch_size,
        "image_size": 224,
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as root:
        t0 = time.perf_counter()
        sizes = build_store(root, episodes, steps)
        results["build_s"] = time.perf_counter() - t0
        results["bytes_per_frame_2_views"] = sizes
        for label in ("jpeg256", "jpeg224", "raw256"):
            for window in (1, 16):
                for augment in (False, True):
                    if args.quick and (label == "raw256" or (window == 16 and augment)):
                        continue
                    n_batches = 3 if args.quick else (60 if window == 1 else 8)
                    sps, per_cpu = measure(
                        root,
                        label,
                        window,
                        augment,
                        batches=n_batches,
                        batch_size=batch_size,
                        workers=args.workers,
                        threads=args.threads,
                    )
                    results["rows"].append(
                        {
                            "store": label,
                            "window": window,
                            "augment": augment,
                            "samples_per_s": sps,
                            "frames_per_s": sps * window,
                            "samples_per_cpu_s": per_cpu,
                        }
                    )
    results["loadavg_1min"] = os.getloadavg()[0]
    print(
        f"data pipeline throughput — {results['affinity']} usable cores, workers="
        f"{args.workers}, threads={args.threads}, batch {batch_size}, 224², primary view, "
        f"load average {results['loadavg_1min']:.1f}"
    )
    print(
        f"{'store':<9} {'window':>6} {'augment':>8} {'samples/s':>10} {'frames/s':>9} "
        f"{'samples/CPU-s':>14}"
    )
    for r in results["rows"]:
        print(
            f"{r['store']:<9} {r['window']:>6} {str(r['augment']):>8} "
            f"{r['samples_per_s']:>10.1f} {r['frames_per_s']:>9.1f} "
            f"{r['samples_per_cpu_s']:>14.1f}"
        )
    print("bytes/frame (2 views):", {k: int(v) for k, v in sizes.items()})
    print(json.dumps(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return results


if __name__ == "__main__":
    main()
