"""Test-suite configuration.

- XLA flags (tests/jax_env.py): four simulated CPU devices, so sharding tests can compare 1 device
  with N devices in one process. (XLA reads them when JAX first initialises, hence before any jax
  import; a user's XLA_FLAGS wins.)
- One JAX persistent compilation cache for the whole run (below).
- ``fixtures_dir``: the official golden fixtures (``../shared/fixtures`` beside the checkout when
  present, else the copy committed under ``tests/fixtures/official``; ``FALCON_FIXTURES`` overrides).
"""

import atexit
import os
import pathlib
import shutil
import tempfile

from jax_env import TEST_XLA_FLAGS

os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("MUJOCO_GL", "egl")
# One persistent compilation cache per run, shared by the xdist workers (they inherit the variable
# from the controller, which loads this file first) and by the train.py / eval.py subprocesses tests
# start: many tests compile the same tiny-model programs from fresh closures, and a cache hit costs
# milliseconds where the compile costs seconds. A user's own JAX_COMPILATION_CACHE_DIR is kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _JIT_CACHE = tempfile.mkdtemp(prefix="falcon_jax-tests-jit-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _JIT_CACHE
    atexit.register(shutil.rmtree, _JIT_CACHE, ignore_errors=True)

import pytest  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]


def _fixtures_dir() -> pathlib.Path:
    candidates = []
    if os.environ.get("FALCON_FIXTURES"):
        candidates.append(pathlib.Path(os.environ["FALCON_FIXTURES"]))
    candidates += [REPO.parent / "shared" / "fixtures", REPO / "tests" / "fixtures" / "official"]
    for c in candidates:
        if (c / "esm.safetensors").exists() and (c / "head.safetensors").exists():
            return c
    raise FileNotFoundError(f"official fixtures not found in any of {candidates}")


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    return _fixtures_dir()


@pytest.fixture
def highest_precision():
    """Full-precision matmuls for parity checks (TF32/bf16 passes would exceed the tolerances)."""
    import jax

    with jax.default_matmul_precision("highest"):
        yield
