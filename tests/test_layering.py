"""The package's import graph respects its layers: no module imports a layer above its own.

Layers, lowest first (docs/design.md, "Layers"); a module may import its own layer and those below.
Function-level imports count too (they hide a dependency, they do not remove it).
"""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "falcon_jax"

LAYERS = (
    # leaves: key names, tree paths, numerics helpers, logging, version checks
    ("batch_keys", "tree", "nn", "logging_setup", "versions"),
    # the model families and the simulator, independent of each other
    ("models", "envs"),
    # data pipeline (tokenises with the VLM's tokenizer)
    ("data",),
    # model-agnostic training: loop, checkpoints, optimiser stages, sharding
    ("train",),
    # the FALCON recipe: configs, stages, tasks, simulated demonstrations, parameter summaries
    ("recipe",),
    # weight conversion (writes checkpoints), the policy and its evaluation
    ("convert", "policy"),
    # entry points built on the policy: server, experiments
    ("serve", "experiments"),
)
LAYER_OF = {name: i for i, names in enumerate(LAYERS) for name in names}


def _top(module: str) -> str | None:
    """falcon_jax.<top>[...] → <top>; other modules → None."""
    parts = module.split(".")
    return parts[1] if parts[0] == "falcon_jax" and len(parts) > 1 else None


def _unit(path: pathlib.Path) -> str:
    """The layered unit a file belongs to: its sub-package, or the root module's name."""
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: pathlib.Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module
            if node.module == "falcon_jax":  # from falcon_jax import data
                for alias in node.names:
                    yield node.lineno, f"falcon_jax.{alias.name}"


def _files():
    return sorted(
        p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE
    )


def test_every_unit_has_a_layer():
    units = {_unit(p) for p in _files()}
    missing = sorted(units - set(LAYER_OF))
    assert not missing, f"falcon_jax units without a layer in tests/test_layering.py: {missing}"


def test_no_module_imports_a_layer_above_its_own():
    violations = []
    for path in _files():
        unit = _unit(path)
        if unit not in LAYER_OF:
            continue  # reported by test_every_unit_has_a_layer
        for lineno, module in _imports(path):
            target = _top(module)
            if target is None or target not in LAYER_OF:
                continue
            if LAYER_OF[target] > LAYER_OF[unit]:
                violations.append(
                    f"{path.relative_to(PACKAGE.parent)}:{lineno} ({unit}, layer "
                    f"{LAYER_OF[unit]}) imports {module} (layer {LAYER_OF[target]})"
                )
    assert not violations, "upward imports:\n" + "\n".join(violations)


@pytest.mark.parametrize("leaf", LAYERS[0])
def test_leaves_import_nothing_from_the_package(leaf):
    paths = [PACKAGE / f"{leaf}.py"] if (PACKAGE / f"{leaf}.py").exists() else []
    paths += sorted((PACKAGE / leaf).rglob("*.py")) if (PACKAGE / leaf).is_dir() else []
    assert paths, f"no module for leaf {leaf!r}"
    for path in paths:
        outside = [m for _, m in _imports(path) if _top(m) not in (None, leaf)]
        assert not outside, f"{path.name} imports {outside}"


def test_the_checker_sees_a_planted_upward_import(tmp_path, monkeypatch):
    """The checker is not vacuous: a models module importing train is reported."""
    fake = tmp_path / "falcon_jax"
    (fake / "models").mkdir(parents=True)
    (fake / "models" / "bad.py").write_text(
        "def f():\n    from falcon_jax.train.checkpoints import Checkpointer\n"
    )
    monkeypatch.setattr(__import__(__name__), "PACKAGE", fake)
    with pytest.raises(AssertionError, match=r"models/bad.py:2 \(models, layer 1\) imports"):
        test_no_module_imports_a_layer_above_its_own()
