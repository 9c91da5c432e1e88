"""The package's layers import downwards only (README "Layout"): read from the import statements."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS = {"errors": 0, "geometry": 1, "envs": 2, "data": 3, "models": 4, "policies": 5, "training": 6, "callbacks": 7,
          "evaluation": 7, "parsing": 8, "sweeps": 9, "cli": 10}
# Imports against the order that are known and wait for their own change; each must still exist (a
# mended one fails here until it is taken off the list).
KNOWN: dict[tuple[str, str], str] = {}


def _imports() -> dict[tuple[str, str], list[str]]:
    """(importing layer, imported layer) -> the 'file:line' of each import of lift3dvla, lazy ones included."""
    found: dict[tuple[str, str], list[str]] = {}
    package = ROOT / "lift3dvla"
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package).with_suffix("").parts
        if parts == ("__init__",):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + ([f"lift3dvla.{a.name}" for a in node.names] if node.module == "lift3dvla" else [])
            else:
                continue
            for name in names:
                target = name.split(".")
                if target[0] == "lift3dvla" and len(target) > 1 and target[1] != parts[0]:
                    found.setdefault((parts[0], target[1]), []).append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_every_module_belongs_to_a_layer():
    assert {layer for pair in _imports() for layer in pair} <= set(LAYERS)


def test_no_layer_imports_a_higher_one():
    upward = {pair: where for pair, where in _imports().items() if LAYERS[pair[1]] > LAYERS[pair[0]]}
    assert {pair: where for pair, where in upward.items() if pair not in KNOWN} == {}
    assert set(KNOWN) <= set(upward), f"mended, take off KNOWN: {set(KNOWN) - set(upward)}"


@pytest.mark.parametrize("low,high", [("models", "training"), ("models", "policies"), ("policies", "training"),
                                      ("sweeps", "cli"), ("parsing", "cli")])
def test_layer_never_imports(low, high):
    assert _imports().get((low, high), []) == []


def test_evaluation_never_imports_training():
    assert _imports().get(("evaluation", "training"), []) == []
