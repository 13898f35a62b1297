"""The suite's task families, one module each (docs/envs.md, "Adding a task family").

A family module defines ``ORDER`` (an int: its place in the registry, unique; task ids follow it)
and ``TASKS``, a tuple of ``registry.TaskDef``. :func:`discover` imports every module of this
package, so adding a family is adding a module: nothing else lists the families.
"""

from __future__ import annotations

import importlib
import pkgutil


def discover() -> tuple:
    """Every family module's TASKS, concatenated in ORDER."""
    found = []
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        missing = [k for k in ("ORDER", "TASKS") if not hasattr(module, k)]
        if missing:
            raise ValueError(f"task family module {module.__name__} lacks {missing}")
        found.append((module.ORDER, module.__name__, tuple(module.TASKS)))
    orders = [o for o, _, _ in found]
    dup = sorted({(o, n) for o, n, _ in found if orders.count(o) > 1})
    if dup:
        raise ValueError(f"task family modules share an ORDER: {dup}")
    return tuple(t for _, _, tasks in sorted(found) for t in tasks)
