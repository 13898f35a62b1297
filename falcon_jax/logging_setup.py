"""What ``train.py`` / ``eval.py`` print: the project's own lines, through the progress bars.

:func:`configure` (called first thing by the entry points) sends every log record through
``tqdm.write`` (a line never lands on a live progress bar), shows the project's loggers
(``falcon_jax.*``) at INFO and everything else from WARNING up, and filters a short list of known,
harmless third-party messages at their source. Each filter below names the library, the message and
why the user loses nothing by not seeing it; ``--verbose`` (``configure(verbose=True)``) installs no
filter and shows every library's INFO lines.
"""

from __future__ import annotations

import logging
import os
import re
import sys

PROJECT_LOGGER = "falcon_jax"

# (logger name, message prefix) of log records dropped in the default mode.
DROPPED_RECORDS = (
    # TFDS scans the store's directory for dataset versions and warns about every folder without a
    # dataset_info.json -- that is our converted store's own layout and the folder being written.
    ("absl", "Variant folder %s has no"),
)

# Patterns (``re.match``) of stdout lines dropped in the default mode: these libraries print()
# instead of logging, so the filter sits on sys.stdout (ANSI colour codes are stripped first).
DROPPED_PRINTS = (
    # mujoco.mjx probes its optional Warp backend at import and prints the ImportError; the suite
    # runs on MJX's JAX backend, which needs no Warp.
    r"Failed to import (mujoco_)?warp: ",
    # TFDS announces a "download" when it builds the simulated-demonstration RLDS dataset from
    # local episodes (nothing is downloaded) and again when the build is done.
    r"Downloading and preparing dataset ",
    r"Dataset \S+ downloaded and prepared to ",
)

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class _TqdmHandler(logging.Handler):
    """Writes records with ``tqdm.write``: live progress bars are cleared and redrawn around the
    line instead of being overwritten by it."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stdout)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


class _DropRecords(logging.Filter):
    def __init__(self, prefixes: tuple[str, ...]):
        super().__init__()
        self.prefixes = prefixes

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefixes)


class _FilteredStdout:
    """``sys.stdout`` minus whole lines that match one of ``patterns``.

    Complete lines are checked and written at once; a partial line waits for its newline (or a
    ``flush``), so a dropped line never leaves a fragment behind.
    """

    def __init__(self, stream, patterns: tuple[str, ...]):
        self._stream, self._pending = stream, ""
        self._dropped = re.compile("|".join(f"(?:{p})" for p in patterns))

    def _keep(self, line: str) -> bool:
        return not self._dropped.match(_ANSI.sub("", line).lstrip())

    def write(self, text: str) -> int:
        self._pending += text
        *lines, self._pending = self._pending.split("\n")
        for line in lines:
            if self._keep(line):
                self._stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        if self._pending:
            if self._keep(self._pending):
                self._stream.write(self._pending)
            self._pending = ""
        self._stream.flush()

    def __getattr__(self, name):  # isatty, fileno, encoding, ...
        return getattr(self._stream, name)


def configure(verbose: bool = False) -> None:
    """Installs the handlers and filters (idempotent). Call before TensorFlow or JAX is imported:
    the TensorFlow C++ log level is read once, at its import."""
    root = logging.getLogger()
    try:  # absl's app.run installs its own handler ("I1217 10:00:00.1 file.py:12] ...")
        from absl import logging as absl_logging

        root.removeHandler(absl_logging.get_absl_handler())
    except ImportError:
        pass
    for h in [h for h in root.handlers if isinstance(h, _TqdmHandler)]:
        root.removeHandler(h)
    handler = _TqdmHandler()
    handler.setFormatter(_ProjectFormatter("%(asctime)s %(message)s", datefmt="%H:%M:%S"))
    root.addHandler(handler)
    logging.getLogger(PROJECT_LOGGER).setLevel(logging.INFO)
    absl_logger = logging.getLogger("absl")
    for f in [f for f in absl_logger.filters if isinstance(f, _DropRecords)]:
        absl_logger.removeFilter(f)
    if verbose:
        root.setLevel(logging.INFO)
        absl_logger.setLevel(logging.INFO)
        if isinstance(sys.stdout, _FilteredStdout):
            sys.stdout = sys.stdout._stream
        return
    root.setLevel(logging.WARNING)
    absl_logger.setLevel(logging.WARNING)
    absl_logger.addFilter(_DropRecords(tuple(p for name, p in DROPPED_RECORDS if name == "absl")))
    # TensorFlow's C++ runtime logs INFO / WARNING lines to stderr -- e.g. tf.data's
    # "Optimization loop failed: CANCELLED" with its source location whenever an RLDS iterator is
    # closed before its end. Errors (level 2 keeps them) still show; real failures raise in Python.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if not isinstance(sys.stdout, _FilteredStdout):
        sys.stdout = _FilteredStdout(sys.stdout, DROPPED_PRINTS)


class _ProjectFormatter(logging.Formatter):
    """The project's lines as ``HH:MM:SS message``; another library's warning names its source."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if not record.name.startswith(PROJECT_LOGGER):
            head, _, rest = text.partition(" ")
            text = f"{head} {record.levelname.lower()} from {record.name}: {rest}"
        return text
