"""The import direction of the architecture: estimator is pure, only drivers/sim sees it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _violations(package: str, forbidden: set[str], allowed_under: str | None = None):
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if allowed_under and rel.startswith(allowed_under):
            continue
        bad = _imported_packages(path) & forbidden
        if bad:
            found.append(f"{rel} imports {sorted(bad)}")
    return found


def test_estimator_imports_neither_servo_nor_drivers():
    assert _violations("estimator", {"servo", "drivers"}) == []


def test_only_drivers_sim_imports_estimator():
    assert _violations("drivers", {"estimator", "servo"}, allowed_under="drivers/sim/") == []


def test_the_checker_sees_imports(tmp_path):
    # the parser must catch both import forms, or the two tests above could never fail
    probe = tmp_path / "probe.py"
    probe.write_text("import servo.app\nfrom drivers.sim import x\nfrom . import local\n")
    assert _imported_packages(probe) == {"servo", "drivers"}
