"""Study files: TOML that names a rig, protocols, seeds, a grid and an analysis; validated up front.

A study expands into tasks, one per (grid point, seed). Every task's rig and
protocols are built and checked here (pydantic, ``check_against_rig``) before any
task runs, so a bad field path, an empty grid, a repeated seed or a value a rig
or protocol field refuses is one ``file: field: reason`` line and nothing starts.

Grid field paths (docs/studies.md):

- ``rig.SECTION.FIELD...``: a rig file field (``rig.limits.max_velocity``,
  ``rig.emulator.jr3_noise``, ``rig.rig.period_us``);
- ``participant.FIELD``: the emulated participant, ``rig.emulator.participant.FIELD``;
- ``protocol.NAME.SECTION.FIELD``: a field of the study's protocol NAME
  (``protocol.dynamic.task.movement_duration``).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from hicdev.config import ConfigError, RigConfig, format_validation, load_rig, read_text
from hicdev.experiment.schema import _TAGS, ProtocolFile, check_against_rig, load_protocol

from .analyses import ANALYSES

RIG_TAGS = ("hand", "arm")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_seeds(v: list[int] | None) -> list[int] | None:
    if v is None:
        return v
    if not v:
        raise ValueError("the seed list is empty: give at least one seed")
    if any(s < 0 for s in v):
        raise ValueError(f"seeds must be >= 0, got {v}")
    seen = set()
    for s in v:
        if s in seen:
            raise ValueError(f"seed {s} is listed twice (each seed is one simulation)")
        seen.add(s)
    return v


class StudySection(_Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    reference: str = Field("", description="where the design comes from, e.g. a thesis table")
    rig: str = Field(description="rig file, relative to the study file")
    analysis: str = Field(description="the analysis run on each task's sessions: " + ", ".join(ANALYSES))
    seeds: list[int] = Field(description="session seeds; each is one simulation")
    scheduler: str | None = Field(None, description="address of an existing Dask scheduler (tcp://HOST:8786)")

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        return _check_seeds(v)

    @field_validator("analysis")
    @classmethod
    def _analysis(cls, v):
        if v not in ANALYSES:
            raise ValueError(f"unknown analysis {v!r}; known: {', '.join(ANALYSES)}")
        return v


class Point(_Strict):
    label: str = ""
    set: dict[str, Any] = Field(default_factory=dict, description="field path -> value at this grid point")
    seeds: list[int] | None = Field(None, description="this point's seeds (default: study.seeds)")

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        return _check_seeds(v)


class Aggregate(_Strict):
    sd: Literal["sample", "population"] = Field(
        "sample", description="SD across simulations: sample (n - 1) or population (n)")


class StudyFile(_Strict):
    study: StudySection
    protocols: dict[str, str] = Field(description="name -> protocol file, relative to the study file; run in "
                                                  "this order in each task")
    grid: dict[str, list[Any]] | None = Field(None, description="field path -> values; every combination")
    points: list[Point] | None = Field(None, description="the grid points, listed")
    aggregate: Aggregate = Field(default_factory=Aggregate)

    @model_validator(mode="after")
    def _check(self):
        if not self.protocols:
            raise ValueError("protocols: no protocol: name at least one protocol file")
        if self.grid is not None and self.points is not None:
            raise ValueError("grid: give either [grid] (every combination) or [[points]] (listed), not both")
        if self.grid is not None:
            if not self.grid:
                raise ValueError("grid: the grid is empty: give at least one field path with its values")
            for path, values in self.grid.items():
                if not values:
                    raise ValueError(f"grid: the grid is empty along {path}: give it at least one value")
        if self.points is not None and not self.points:
            raise ValueError("points: the grid is empty: list at least one point")
        return self


# -- tasks ---------------------------------------------------------------------------
@dataclass(frozen=True)
class GridPoint:
    id: str
    label: str
    params: dict[str, Any]
    seeds: tuple[int, ...]


@dataclass(frozen=True)
class TaskSpec:
    """One (grid point, seed): everything a worker needs, picklable."""

    study: str
    point: GridPoint
    seed: int
    rig: RigConfig
    protocols: dict[str, ProtocolFile]
    analysis: str
    key: str = field(default="")          # what the task's result depends on (resume checks it)

    @property
    def id(self) -> str:
        return f"{self.point.id}/seed{self.seed}"


@dataclass(frozen=True)
class Study:
    source: str
    file: StudyFile
    tasks: list[TaskSpec]
    points: list[GridPoint]

    @property
    def name(self) -> str:
        return self.file.study.name


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.=-]+", "_", text).strip("_")
    return s or "point"


def _point_id(label: str, params: dict[str, Any]) -> str:
    if label:
        return _slug(label)
    if not params:
        return "baseline"
    return _slug(",".join(f"{p.rsplit('.', 1)[-1]}={json.dumps(v)}" for p, v in params.items()))


def grid_points(sf: StudyFile) -> list[GridPoint]:
    seeds = tuple(sf.study.seeds)
    if sf.grid is not None:
        paths = list(sf.grid)
        raw = [(("", dict(zip(paths, combo))), None) for combo in itertools.product(*sf.grid.values())]
    elif sf.points is not None:
        raw = [((p.label, dict(p.set)), p.seeds) for p in sf.points]
    else:
        raw = [(("", {}), None)]
    return [GridPoint(_point_id(label, params), label, params, tuple(s) if s is not None else seeds)
            for (label, params), s in raw]


# -- field paths ---------------------------------------------------------------------
def _target(path: str, protocols: dict[str, ProtocolFile]) -> tuple[str, list[str]]:
    """('rig' or a protocol name, the field path inside that file) of a grid path."""
    parts = path.split(".")
    if parts[0] == "rig" and len(parts) >= 3:
        return "rig", parts[1:]
    if parts[0] == "participant" and len(parts) >= 2:
        return "rig", ["emulator", "participant", *parts[1:]]
    if parts[0] == "protocol" and len(parts) >= 4:
        if parts[1] not in protocols:
            raise ValueError(f"no protocol named {parts[1]!r} in [protocols] (names: {', '.join(protocols)})")
        return parts[1], parts[2:]
    raise ValueError("unknown field path: a grid path is rig.SECTION.FIELD, participant.FIELD or "
                     "protocol.NAME.SECTION.FIELD")


def _check_exists(obj: Any, parts: list[str], where: str) -> None:
    """Refuse a path that names no field of the loaded rig or protocol (defaults included)."""
    for i, name in enumerate(parts):
        if isinstance(obj, BaseModel):
            if name not in type(obj).model_fields or name in ("source", "text"):
                raise ValueError(f"unknown field path: {where} has no field {'.'.join(parts[:i + 1])}")
            obj = getattr(obj, name)
        elif isinstance(obj, dict) and name in obj:
            obj = obj[name]
        else:
            raise ValueError(f"unknown field path: {where} has no field {'.'.join(parts[:i + 1])}")


def _set(data: dict, parts: list[str], value: Any) -> None:
    for name in parts[:-1]:
        data = data.setdefault(name, {})
    data[parts[-1]] = value


def _override_text(text: str, changes: list[tuple[list[str], Any]]) -> str:
    """The file's text with the grid point's values noted (the recording's provenance)."""
    if not changes:
        return text
    lines = [f"# {'.'.join(p)} = {json.dumps(v)}" for p, v in changes]
    return text.rstrip("\n") + "\n\n# hicdev study grid point: these values replace the file's\n" + "\n".join(lines) + "\n"


def _build(base: BaseModel, model: type[BaseModel], tags, changes, where: str):
    data = tomllib.loads(base.text)
    for parts, value in changes:
        _set(data, parts, value)
    try:
        obj = model.model_validate(data)
    except ValidationError as exc:
        raise ValueError(format_validation(where, exc, tags).replace("\n", "; ")) from None
    return obj.model_copy(update={"source": base.source, "text": _override_text(base.text, changes)})


def _apply(point: GridPoint, rig: RigConfig, protocols: dict[str, ProtocolFile]):
    changes: dict[str, list] = {}
    for path, value in point.params.items():
        try:
            target, parts = _target(path, protocols)
            base = rig if target == "rig" else protocols[target]
            _check_exists(base, parts, f"the rig file ({rig.source})" if target == "rig"
                          else f"protocol {target} ({base.source})")
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        changes.setdefault(target, []).append((parts, value))
    new_rig = rig
    if "rig" in changes:
        new_rig = _build(rig, RigConfig, RIG_TAGS, changes["rig"], f"rig {rig.source}")
    new_protocols = {name: (_build(p, ProtocolFile, tuple(_TAGS), changes[name], f"protocol {name} {p.source}")
                            if name in changes else p) for name, p in protocols.items()}
    return new_rig, new_protocols


def task_key(spec: TaskSpec) -> str:
    """A digest of everything a task's result depends on: texts, values, seed, analysis."""
    h = hashlib.sha256()
    for part in (spec.rig.text, *(f"{n}\n{p.text}" for n, p in spec.protocols.items()),
                 json.dumps(spec.point.params, sort_keys=True), str(spec.seed), spec.analysis):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


# -- loading ---------------------------------------------------------------------------
def _resolve(base: Path, name: str) -> Path:
    p = Path(name)
    return p if p.is_absolute() else base / p


def parse_study(text: str, source: str = "<study>") -> Study:
    sf = parse_study_file(text, source)
    base = Path(source).resolve().parent
    try:  # name the study and the field: the rig's own message alone does not say which file asked for it
        rig = load_rig(_resolve(base, sf.study.rig))
    except ConfigError as exc:
        raise ConfigError(f"{source}: study.rig: {exc}") from None
    if not (rig.rig.emulated or rig.rig.emulator_peer):
        raise ConfigError(f"{source}: study.rig: {rig.source} names real hardware; a study runs emulated "
                          "sessions in lockstep (emulated = true)")
    protocols = {}
    for name, path in sf.protocols.items():
        try:
            protocols[name] = load_protocol(_resolve(base, path))
        except ConfigError as exc:
            raise ConfigError(f"{source}: protocols.{name}: {exc}") from None
    try:
        ANALYSES[sf.study.analysis].check(protocols)
    except ValueError as exc:
        raise ConfigError(f"{source}: study.analysis: {exc}") from None
    points = grid_points(sf)
    ids = [p.id for p in points]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ConfigError(f"{source}: points: two grid points have the same label/values {dup[0]!r}")
    tasks = []
    for i, point in enumerate(points):
        where = f"grid point {i + 1} ({point.label or point.id})"
        try:
            p_rig, p_protocols = _apply(point, rig, protocols)
            for proto in p_protocols.values():
                check_against_rig(proto, p_rig)
        except (ValueError, ConfigError) as exc:
            raise ConfigError(f"{source}: {where}: {exc}") from None
        for seed in point.seeds:
            spec = TaskSpec(sf.study.name, point, seed, p_rig, p_protocols, sf.study.analysis)
            tasks.append(TaskSpec(**{**spec.__dict__, "key": task_key(spec)}))
    return Study(source, sf, tasks, points)


def parse_study_file(text: str, source: str) -> StudyFile:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    try:
        return StudyFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation(source, exc, ())) from None


def load_study(path: str | Path) -> Study:
    return parse_study(read_text(path, "study file"), str(path))


__all__ = ["GridPoint", "Study", "StudyFile", "TaskSpec", "grid_points", "load_study", "parse_study", "task_key"]
