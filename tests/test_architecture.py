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


def _modules_imported(path: Path, root: Path = ROOT) -> set[str]:
    """The dotted modules a file imports (relative imports resolved against its package)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = path.relative_to(root).with_suffix("").parts[:-1]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = list(package[:len(package) - node.level + 1]) if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)
    return found


SOURCES = [p for top in ("servo", "drivers", "estimator") for p in sorted((ROOT / top).rglob(
    "*.py"))]


def test_no_source_file_is_over_450_lines():
    long = {p.relative_to(ROOT).as_posix(): n for p in SOURCES
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > 450}
    assert long == {}


def test_only_the_benchmarks_and_the_command_line_import_a_benchmark():
    bad = []
    for p in SOURCES:
        rel = p.relative_to(ROOT).as_posix()
        if rel.startswith("servo/bench/") or rel == "servo/app/cli.py":
            continue
        if any(m == "servo.bench" or m.startswith("servo.bench.") for m in _modules_imported(p)):
            bad.append(rel)
    assert bad == []


def test_the_control_cycle_is_built_in_one_place():
    """`InstrumentController` is constructed by the station alone: sim, run and the
    benchmark drive the station, so what is measured is what drives hardware."""
    builders = []
    for p in SOURCES:
        tree = ast.parse(p.read_text(encoding="utf-8"))
        if any(isinstance(n, ast.Call) and getattr(n.func, "id", getattr(n.func, "attr", None))
               == "InstrumentController" for n in ast.walk(tree)):
            builders.append(p.relative_to(ROOT).as_posix())
    assert builders == ["servo/station.py"]


def test_the_core_does_not_import_the_shell():
    """The control core (servo's own modules) reads without the shell: no import of the
    commands, the recording, the reports or the benchmarks."""
    shell = ("servo.app", "servo.record", "servo.report", "servo.bench")
    bad = []
    for p in sorted((ROOT / "servo").glob("*.py")):
        hits = {m for m in _modules_imported(p) if m.startswith(shell)}
        if hits:
            bad.append((p.name, sorted(hits)))
    assert bad == []


def test_the_module_checker_resolves_relative_imports(tmp_path):
    probe = tmp_path / "servo" / "app" / "probe.py"
    probe.parent.mkdir(parents=True)
    probe.write_text("from .sim import x\nfrom ..bench import can\nimport servo.record\n")
    found = _modules_imported(probe, tmp_path)
    assert {"servo.app.sim", "servo.bench.can", "servo.record"} <= found
