"""Throughput bookkeeping (step time, samples/s, MFU) and the TensorBoard writer."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import jax

# Dense bf16 peak FLOP/s per device (vendor data sheets). First substring match (case-insensitive)
# on ``device.device_kind`` wins, so the more specific names come first.
PEAK_BF16_FLOPS = (
    ("H100 PCIe", 756e12),
    ("H100", 989e12),
    ("H200", 989e12),
    ("GH200", 989e12),
    ("B200", 2250e12),
    ("A100", 312e12),
    ("L40S", 362e12),
    ("L4", 121e12),
    ("A10G", 70e12),
    ("V100", 125e12),
    ("TPU v6", 918e12),
    ("TPU v5 lite", 197e12),
    ("TPU v5e", 197e12),
    ("TPU v5", 459e12),
    ("TPU v4", 275e12),
    ("TPU v3", 123e12),
)


def peak_flops_per_device(device: Any | None = None, override: float | None = None) -> float | None:
    """Peak bf16 FLOP/s of ``device`` (default: the first local device), or ``override``.

    Returns ``None`` for unknown kinds (e.g. CPU), in which case MFU is not reported.
    """
    if override is not None:
        return float(override)
    device = device or jax.local_devices()[0]
    kind = getattr(device, "device_kind", "").lower()
    for name, flops in PEAK_BF16_FLOPS:
        if name.lower() in kind:
            return flops
    return None


def compiled_flops_per_device(compiled: Any) -> float | None:
    """FLOPs of one call of an AOT-compiled function, per device.

    XLA's ``cost_analysis()`` of an SPMD program describes the per-device (partitioned) module. It
    counts what the compiled HLO executes (rematerialised forward passes included), so it is an
    upper bound on "model FLOPs"; supply analytic FLOPs to the loop for the strict definition.
    """
    try:
        cost = compiled.cost_analysis()
    except Exception:  # some backends do not implement it
        return None
    if isinstance(cost, (list, tuple)):  # older jax returned one dict per program
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    flops = float(cost["flops"])
    return flops if flops > 0 else None


def mfu(
    flops_per_device_per_step: float | None, step_time_s: float, peak: float | None
) -> float | None:
    if not flops_per_device_per_step or not peak or step_time_s <= 0:
        return None
    return flops_per_device_per_step / step_time_s / peak


class MetricWriter:
    """Scalars to TensorBoard event files (process 0 only; a no-op elsewhere or when disabled)."""

    def __init__(self, logdir: str | None, enabled: bool = True):
        self._writer = None
        if logdir and enabled and jax.process_index() == 0:
            from tensorboardX import SummaryWriter

            os.makedirs(logdir, exist_ok=True)
            self._writer = SummaryWriter(logdir=logdir)

    def scalars(self, step: int, values: Mapping[str, float], prefix: str = "train/") -> None:
        if self._writer is None:
            return
        for name, value in values.items():
            if value is not None:
                self._writer.add_scalar(prefix + name, float(value), global_step=step)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
