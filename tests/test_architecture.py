"""The import rules of docs/architecture.md, checked on the source."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "hicdev"

FORBIDDEN = {
    "drivers": {"emulators", "models", "controllers", "experiment", "analysis", "session", "rig"},
    "emulators": {"controllers", "experiment", "analysis", "session"},
    "models": {"wire", "drivers", "emulators", "controllers", "experiment", "session", "rig"},
    "analysis": {"drivers", "emulators", "controllers", "experiment", "session", "rig"},
    "controllers": {"drivers", "emulators", "wire", "rig", "experiment"},
    "wire": {"drivers", "emulators", "models", "controllers", "experiment", "analysis", "session", "rig"},
    "live": {"wire", "drivers", "emulators", "models", "controllers", "experiment", "analysis", "session", "rig"},
}


def imported_hicdev_rooms(path: Path) -> set[str]:
    rooms = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "hicdev" and len(parts) > 1:
                rooms.add(parts[1])
    return rooms


@pytest.mark.parametrize("room", sorted(FORBIDDEN))
def test_room_imports_only_what_it_may(room):
    bad = []
    for path in sorted((PKG / room).rglob("*.py")):
        wrong = imported_hicdev_rooms(path) & FORBIDDEN[room]
        if wrong:
            bad.append(f"{path.relative_to(PKG.parent)} imports {sorted(wrong)}")
    assert not bad, "\n".join(bad)
