"""The wire described as data: DBC and EDS files, plus the Python definitions both sides share.

Spec files are package data of ``hicdev.specs`` (see pyproject's package-data),
so they are found the same way from a source tree, an editable install or a
wheel. Drivers and emulators both import from here; nothing here imports them.
"""

from __future__ import annotations

import pathlib
from importlib import resources

SPEC_SUFFIXES = (".dbc", ".eds")


def spec_dir() -> pathlib.Path:
    """The directory that holds the spec files."""
    return pathlib.Path(str(resources.files(__name__)))


def list_specs() -> list[str]:
    """File names of every spec file shipped with hicdev (DBC, EDS), sorted."""
    return sorted(p.name for p in spec_dir().iterdir() if p.suffix.lower() in SPEC_SUFFIXES)


def spec_path(name: str) -> pathlib.Path:
    """Path of the spec file ``name`` (e.g. ``"jr3_mbed.dbc"``); a clear error if it is not shipped."""
    if not name or pathlib.PurePath(name).name != name:
        raise ValueError(f"spec file name {name!r}: give a bare file name such as 'jr3_mbed.dbc'")
    path = spec_dir() / name
    if not path.is_file():
        shipped = ", ".join(list_specs()) or "none"
        raise FileNotFoundError(f"spec file {name!r} is not in {spec_dir()} (shipped: {shipped})")
    return path


def spec_text(name: str, encoding: str = "utf-8") -> str:
    """The text of the spec file ``name``."""
    return spec_path(name).read_text(encoding=encoding)
