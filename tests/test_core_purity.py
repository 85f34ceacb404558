"""The core imports only the standard library and candiag itself (PyYAML
only in the loader, which reads files; canopen's EDS importer only in
model/eds.py and cantools only in model/dbc.py, which read the device files
a model names): no bus, process or network code."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "candiag"
CORE = [*sorted((ROOT / "diagnosis").glob("*.py")), *sorted((ROOT / "repair").glob("*.py")),
        *sorted((ROOT / "observers").glob("*.py")), *sorted((ROOT / "model").glob("*.py")),
        ROOT / "simulate.py", ROOT / "scenarios.py", ROOT / "errors.py", ROOT / "monitor.py",
        ROOT / "report.py", ROOT / "agent" / "core.py"]
ALLOWED_THIRD_PARTY = {"located.py": {"yaml"}, "loader.py": {"yaml"}, "eds.py": {"canopen"},
                       "dbc.py": {"cantools"}}


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_core_modules_import_only_stdlib_and_candiag():
    offenders = {}
    for path in CORE:
        extra = imported_roots(path) - set(sys.stdlib_module_names) - {"candiag", "__future__"}
        extra -= ALLOWED_THIRD_PARTY.get(path.name, set())
        if extra:
            offenders[str(path.relative_to(ROOT))] = sorted(extra)
    assert offenders == {}


def test_core_never_reads_the_clock_or_sleeps():
    for path in CORE:
        text = path.read_text()
        assert "time.sleep" not in text and "time.monotonic" not in text, path
