"""Device-timeline summaries of a ``jax.profiler`` trace, without TensorBoard.

``profile_calls(call, carry, steps, log_dir)`` traces ``steps`` blocking calls and returns what
bounds them: kernels per call, the device's busy time (union of kernel intervals) against the
call's wall time (the rest is launch gaps, host work and synchronisation) and the kernels that
take the most time. It reads the Perfetto JSON that ``jax.profiler.trace(...,
create_perfetto_trace=True)`` writes next to the XPlane protobuf.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import time
from collections.abc import Callable
from typing import Any

import jax


def _merge_busy(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of ``[start, end)`` intervals."""
    busy, end = 0.0, -float("inf")
    for s, e in sorted(intervals):
        if s > end:
            busy += e - s
            end = e
        elif e > end:
            busy += e - end
            end = e
    return busy


def _short(name: str) -> str:
    """Kernel names without template arguments / parameter lists, for grouping."""
    name = re.sub(r"<.*>", "<…>", name)
    name = re.sub(r"\(.*\)", "", name)
    return name[:90]


# Kernel classes, by name: what the time goes to.
KERNEL_CLASSES = (
    ("attention", r"sdpa|fmha|flash|attention"),
    ("matmul", r"gemm|nvjet|cublas|cutlass|xmma|sm90_.*wgmma|dot"),
    ("copy / memset", r"memcpy|memset|copy"),
    ("reduction fusions", r"reduce"),
    ("convolution", r"(^|_)conv(olution)?($|_|\.)"),
)


def kernel_class(name: str) -> str:
    low = name.lower()
    for label, pattern in KERNEL_CLASSES:
        if re.search(pattern, low):
            return label
    return "elementwise / other fusions"


def summarize_trace(path: str, steps: int, wall_s: float, top: int = 15) -> dict:
    """Summary of the device streams of one Perfetto JSON trace (``*.json.gz``) of ``steps`` calls."""
    with gzip.open(path, "rt") if path.endswith(".gz") else open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    proc_names, thread_names = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            proc_names[e["pid"]] = str(e.get("args", {}).get("name", ""))
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            thread_names[(e["pid"], e.get("tid"))] = str(e.get("args", {}).get("name", ""))
    device_pids = {p for p, n in proc_names.items() if re.search(r"/device:(GPU|TPU)", n)}
    # Kernel rows are the "Stream #…" threads; the "XLA Ops" / "XLA Modules" rows repeat them.
    kernel_threads = {k for k, n in thread_names.items() if k[0] in device_pids and "Stream" in n}
    if not kernel_threads:
        kernel_threads = {
            k
            for k in thread_names
            if k[0] in device_pids
            and not re.search(r"XLA (Ops|Modules)|Steps|Launch", thread_names[k])
        }
    if not device_pids:  # CPU backend: XLA's thunks run on its Eigen / PjRt client threads
        kernel_threads = {
            k for k, n in thread_names.items() if re.search(r"XLAEigen|PjRtCpuClient", n)
        }
    kernels = [
        e for e in events if e.get("ph") == "X" and (e.get("pid"), e.get("tid")) in kernel_threads
    ]
    if not kernels:
        return {
            "error": f"no device kernels in {path} (device processes: "
            f"{sorted(proc_names[p] for p in device_pids)})"
        }
    by_name: dict = collections.defaultdict(lambda: [0, 0.0])
    by_class: dict = collections.defaultdict(lambda: [0, 0.0])
    intervals = []
    for e in kernels:
        s, d = float(e["ts"]), float(e.get("dur", 0.0))
        intervals.append((s, s + d))
        # Unrolled layers get numbered copies of one fusion (gemm_fusion_dot_646, _647, …).
        name = re.sub(r"[._]\d+$", "", _short(str(e.get("name", "?"))))
        for agg in (by_name[name], by_class[kernel_class(name)]):
            agg[0] += 1
            agg[1] += d
    busy_us = _merge_busy(intervals)
    kernel_us = sum(d for _, d in by_name.values())
    rows = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    per_call_ms = wall_s * 1e3 / steps
    return {
        "steps": steps,
        "wall_ms_per_call": per_call_ms,
        "kernels_per_call": len(kernels) / steps,
        "kernel_ms_per_call": kernel_us / 1e3 / steps,
        "busy_ms_per_call": busy_us / 1e3 / steps,
        "busy_fraction": busy_us / 1e3 / steps / per_call_ms if per_call_ms else None,
        "mean_kernel_us": kernel_us / len(kernels),
        "classes": {
            c: {
                "kernels_per_call": n / steps,
                "ms_per_call": d / 1e3 / steps,
                "share": d / kernel_us,
            }
            for c, (n, d) in sorted(by_class.items(), key=lambda kv: -kv[1][1])
        },
        "top_kernels": [
            {
                "name": n,
                "calls_per_step": c / steps,
                "ms_per_step": d / 1e3 / steps,
                "share": d / kernel_us,
            }
            for n, (c, d) in rows
        ],
        "trace": path,
    }


def profile_calls(
    call: Callable[[Any], Any], carry: Any, steps: int, log_dir: str
) -> tuple[Any, dict]:
    """Traces ``steps`` blocking calls of ``carry = call(carry)``; returns (carry, summary)."""
    os.makedirs(log_dir, exist_ok=True)
    before = set(glob.glob(os.path.join(log_dir, "**", "*.json.gz"), recursive=True))
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        for _ in range(steps):
            carry = call(carry)
            jax.block_until_ready(carry)
        wall = time.perf_counter() - t0
    found = sorted(
        set(glob.glob(os.path.join(log_dir, "**", "*.json.gz"), recursive=True)) - before,
        key=os.path.getmtime,
    )
    if not found:
        return carry, {"error": f"jax.profiler wrote no Perfetto trace under {log_dir}"}
    return carry, summarize_trace(found[-1], steps, wall)


def format_profile(name: str, summary: dict | None) -> str:
    if not summary:
        return ""
    if "error" in summary:
        return f"profile [{name}]: {summary['error']}"
    lines = [
        f"profile [{name}]: {summary['kernels_per_call']:.0f} kernels/call, device busy "
        f"{summary['busy_ms_per_call']:.3f} of {summary['wall_ms_per_call']:.3f} ms "
        f"({100 * summary['busy_fraction']:.0f} %), mean kernel {summary['mean_kernel_us']:.1f} µs"
    ]
    for c, v in summary["classes"].items():
        lines.append(
            f"  {v['ms_per_call']:8.3f} ms {v['kernels_per_call']:7.1f} kernels {100 * v['share']:5.1f} %  [{c}]"
        )
    for k in summary["top_kernels"]:
        lines.append(
            f"  {k['ms_per_step']:8.3f} ms {k['calls_per_step']:6.1f}x {100 * k['share']:5.1f} %  {k['name']}"
        )
    return "\n".join(lines)
