"""The XLA flags of the test run, and the same flags for a subprocess with its own device count.

- ``--xla_force_host_platform_device_count=4``: four simulated CPU devices, so sharding tests can
  compare 1 device with N devices in one process.
- ``FAST_COMPILE`` (LLVM at -O0 without its expensive passes) is only for the benchmark scripts'
  CPU smoke runs, which compile full programs to execute them once. It is not the run's default:
  it slows execution-bound tests (tests/test_envs_experts.py 89 s -> 327 s in a fresh-clone CI
  run at 8fde57f) and XLA's CPU code at -O0 turned the ESM's backward pass non-finite in
  tests/test_esm_model.py::test_forward_backward_finite_with_all_heads (finite at the default).
"""

import os

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
TEST_XLA_FLAGS = f"{DEVICE_COUNT_FLAG}=4"
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def xla_flags_with_devices(n: int, *extra: str) -> str:
    """This run's XLA_FLAGS with the simulated device count set to ``n`` and ``extra`` flags
    appended (for a subprocess)."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    kept = [f for f in flags if not f.startswith(DEVICE_COUNT_FLAG)]
    return " ".join([*kept, f"{DEVICE_COUNT_FLAG}={n}", *extra])
