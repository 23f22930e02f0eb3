"""The layers run one way: estimator ← ingest ← (replay | service), never back."""

from __future__ import annotations

import ast

import pytest

from tests.conftest import ROOT

PKG = ROOT / "companion"


def _imports(package: str) -> dict[str, set[str]]:
    """companion.* modules imported by each module of `package` (any depth, lazy imports too)."""
    out: dict[str, set[str]] = {}
    for path in (PKG / package).rglob("*.py"):
        if "dialect" in path.parts:
            continue
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("companion"):
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(a.name for a in node.names if a.name.startswith("companion"))
        out[path.relative_to(PKG).as_posix()] = names
    return out


ALLOWED = {
    "estimator": ("companion.estimator", "companion.errors"),
    "ingest": ("companion.ingest", "companion.estimator", "companion.config", "companion.errors",
               "companion.mavlink.messages", "companion.timing"),
    "timing": ("companion.timing",),
    "replay": ("companion.replay", "companion.ingest", "companion.estimator", "companion.config",
               "companion.errors", "companion.mavlink", "companion.process", "companion.progress", "companion.sim",
               "companion.timing"),
    "service": ("companion.service", "companion.ingest", "companion.estimator", "companion.config",
                "companion.errors", "companion.mavlink", "companion.process", "companion.timing"),
}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_the_layers_below(package: str) -> None:
    bad = []
    for module, names in _imports(package).items():
        for name in names:
            if name in ("companion", "companion.records"):  # the conventions; the slotted dataclasses
                continue
            if not name.startswith(ALLOWED[package]):
                bad.append(f"{module} imports {name}")
    assert not bad, "\n".join(bad)
