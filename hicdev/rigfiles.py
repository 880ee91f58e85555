"""Rig and protocol files by name: ``--rig linear-axes`` from any directory; paths still work.

The files ship in the source tree (``rigs/``, ``protocols/``). An editable install
finds them beside the package; a wheel installs them under
``<prefix>/share/hicdev/`` (pyproject.toml, ``data-files``). A name that matches
nothing gets the closest known names ("did you mean").
"""

from __future__ import annotations

import difflib
import sys
from pathlib import Path

from hicdev.config import ConfigError

_SOURCE_TREE = Path(__file__).resolve().parents[1]


def packaged_dirs(kind: str) -> list[Path]:
    """Where the packaged ``rigs`` or ``protocols`` are, first found first."""
    dirs = [_SOURCE_TREE / kind, Path(sys.prefix) / "share" / "hicdev" / kind]
    return [d for d in dirs if d.is_dir()]


def packaged(kind: str) -> dict[str, Path]:
    """Name (the file's stem) -> path of every packaged file of ``kind``."""
    out: dict[str, Path] = {}
    for d in packaged_dirs(kind):
        for p in sorted(d.glob("*.toml")):
            out.setdefault(p.stem, p)
    return out


def did_you_mean(word: str, choices, n: int = 3) -> str:
    """' (did you mean a, b?)' for the closest choices, or ''."""
    close = difflib.get_close_matches(word, list(choices), n=n, cutoff=0.6)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def resolve(name_or_path: str, kind: str, what: str) -> str:
    """A path that exists: ``name_or_path`` itself, or the packaged file of that name."""
    p = Path(name_or_path)
    if p.is_file():
        return str(p)
    known = packaged(kind)
    stem = p.name.removesuffix(".toml")
    if stem in known and (p.parent == Path(".") or p.parent.name == kind):
        return str(known[stem])
    hint = did_you_mean(stem, known)
    names = ", ".join(known) or "none found"
    raise ConfigError(f"{name_or_path}: no such {what}{hint}; give a path or one of the packaged names: {names}")


def resolve_rig(name_or_path: str) -> str:
    return resolve(name_or_path, "rigs", "rig file")


def resolve_protocol(name_or_path: str) -> str:
    return resolve(name_or_path, "protocols", "protocol file")
