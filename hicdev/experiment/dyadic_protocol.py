"""The dyadic tracking protocol of chapter 5 (section 5.4.3) on the wrist rig: file, plan, seeds.

A protocol file of ``[task] kind = "dyadic"`` (docs/dyadic.md lists every field):
``solo_before`` solo trials, one block of ``trials_per_block`` interaction trials per
visual-feedback combination (the order of the combinations drawn from the seed),
``solo_after`` solo trials; ``trial_duration`` s each, ``rest`` s between trials.
Each trial's target start t_t0 of eq. 5.35 is drawn uniformly from the zeros of
theta_t in [0, 20] s (:func:`hicdev.models.wrist.draw_target_start`, so theta_t(t0) = 0).

Seeds (the tree of :mod:`hicdev.experiment.seeds`): the block order from the
session draws ``(0,)``; the t0 of trial j of segment s from the trial draws
``(s + 1, j + 1, 0)``, where segment 0 is the solo trials before, 1..B the
blocks in the order run, B + 1 the solo trials after. Trial numbers are 0-based
over the whole plan (the contract of docs/dyadic.md), blocks 0-based, None for solo.

Conditions are participant-specific (5.4.4): own scenario then partner's, C(lean)
or N(oisy); S1, S2 the solo trials before and after the interaction.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hicdev.config import ConfigError, parse_toml, read_text
from hicdev.experiment import seeds
from hicdev.models import wrist
from hicdev.models.wrist import INTERACTION_MODELS

PLAN_FORMAT = "hicdev-dyadic-plan 1"
SCENARIOS = ("clean", "noisy")
ALL_COMBINATIONS = (("clean", "clean"), ("clean", "noisy"), ("noisy", "clean"), ("noisy", "noisy"))
SEED_DOC = ("numpy SeedSequence(seed, spawn_key=k), PCG64: block order from (0,); t_t0 of trial j of segment s "
            "from (s+1, j+1, 0); segment 0 solo before, 1..B the blocks as run, B+1 solo after; s, j 0-based")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Header(_Strict):
    name: str = Field(min_length=1)
    description: str = ""
    reference: str = ""


class DyadicTask(_Strict):
    kind: Literal["dyadic"]
    trial_duration: float = Field(20.0, gt=0, le=600, description="s per trial (5.4.3)")
    rest: float = Field(3.0, ge=0, le=600, description="s between trials, the RMSE on the display (assumed)")
    solo_before: int = Field(5, ge=0, le=100)
    solo_after: int = Field(5, ge=0, le=100)
    solo_scenario: Literal["clean", "noisy"] = Field("clean", description="5.4.3: solo trials without noise")
    trials_per_block: int = Field(10, ge=1, le=100)
    combinations: list[tuple[Literal["clean", "noisy"], Literal["clean", "noisy"]]] = Field(
        default_factory=lambda: [list(c) for c in ALL_COMBINATIONS],
        description="(participant 1, participant 2) scenarios, one block each, in a random order")
    return_stiffness: float = Field(2.0, ge=0, le=20, description=(
        "N m/rad: during the rest the rig brings each handle back to theta = 0, where the next target "
        "starts (theta_t(t_t0) = 0), with this spring (0: off; assumed, 5.4.3 says nothing)"))
    return_damping: float = Field(0.2, ge=0, le=2, description="N m s/rad of that return (about critical "
                                                                "for a relaxed hand's 0.005 kg m^2)")
    cue: str = Field("The visual feedback changes", min_length=1,
                     description="shown on both displays before each block after the first (5.4.3)")

    @field_validator("combinations")
    @classmethod
    def _distinct(cls, v):
        if not v:
            raise ValueError("no combinations: list at least one [scenario 1, scenario 2] block")
        if len({tuple(c) for c in v}) != len(v):
            raise ValueError(f"combinations repeat: {[list(c) for c in v]}")
        return v


class Emulated(_Strict):
    """The participants of an emulated rig in this process (hicdev.models.wrist_participant)."""

    model: Literal["wrist-tracking"] = "wrist-tracking"
    interaction: str = Field("3", description="eta_int of eq. 5.31-5.34: 1, 2a, 2b or 3")

    @field_validator("interaction")
    @classmethod
    def _known(cls, v):
        if v not in INTERACTION_MODELS:
            raise ValueError(f"interaction must be one of {', '.join(INTERACTION_MODELS)}, got {v!r}")
        return v


class Calibration(_Strict):
    protocol: str = Field(min_length=1, description="the calibration phase's protocol file, relative to this one")


class DyadicProtocol(_Strict):
    protocol: Header
    task: DyadicTask
    emulated: Emulated = Field(default_factory=Emulated)
    calibration: Calibration | None = None
    source: str = Field("", exclude=True)
    text: str = Field("", exclude=True)

    @property
    def name(self) -> str:
        return self.protocol.name

    def calibration_path(self) -> Path | None:
        if self.calibration is None:
            return None
        return Path(self.source).parent / self.calibration.protocol

    @model_validator(mode="after")
    def _some_trials(self):
        t = self.task
        if t.solo_before + t.solo_after + len(t.combinations) * t.trials_per_block == 0:
            raise ValueError("task: the protocol has no trials")
        return self


def is_dyadic(text: str) -> bool:
    """Whether a protocol file's text is a dyadic one (``[task] kind = "dyadic"``)."""
    import tomllib

    try:
        return tomllib.loads(text).get("task", {}).get("kind") == "dyadic"
    except (tomllib.TOMLDecodeError, AttributeError):
        return False


def parse_dyadic(text: str, source: str = "<protocol>") -> DyadicProtocol:
    proto = parse_toml(text, source, DyadicProtocol, ("dyadic",))
    path = proto.calibration_path()
    if path is not None and not path.is_file():
        raise ConfigError(f"{source}: calibration.protocol: {path} does not exist (the path is relative to the "
                          "protocol file)")
    return proto


def load_dyadic(path: str | Path) -> DyadicProtocol:
    return parse_dyadic(read_text(path, "protocol file"), str(path))


@dataclass(frozen=True)
class DyadicTrial:
    trial: int               # 0-based over the plan
    block: int | None        # 0-based, None: solo
    kind: str                # "solo" | "interaction"
    coupled: bool
    scenario1: str
    scenario2: str
    condition1: str          # S1 S2 CC CN NC NN: own then partner
    condition2: str
    t0: float                # s, target start of eq. 5.35

    def start_fields(self) -> dict:
        """The fields of the trial_start event (the contract's)."""
        d = asdict(self)
        d.pop("t0")
        # an /events record's "kind" is the event's own ("trial_start"): the trial's kind is "trial_kind"
        d["trial_kind"] = d.pop("kind")
        return d


@dataclass(frozen=True)
class DyadicPlan:
    protocol: str
    seed: int
    trials: tuple[DyadicTrial, ...]
    block_order: tuple[int, ...]   # indices into the protocol's combinations, in the order run

    def to_json(self) -> str:
        return json.dumps({"format": PLAN_FORMAT, "protocol": self.protocol, "seed": self.seed,
                           "seed_tree": SEED_DOC, "block_order": list(self.block_order),
                           "trials": [asdict(t) for t in self.trials]}, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "DyadicPlan":
        try:
            d = json.loads(text)
            if d.get("format") != PLAN_FORMAT:
                raise ValueError(f"plan format {d.get('format')!r}, expected {PLAN_FORMAT!r}")
            trials = tuple(DyadicTrial(**t) for t in d["trials"])
            plan = cls(str(d["protocol"]), int(d["seed"]), trials, tuple(int(b) for b in d["block_order"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"not a valid stored dyadic plan: {exc}") from None
        if [t.trial for t in trials] != list(range(len(trials))):
            raise ValueError("not a valid stored dyadic plan: trial numbers are not 0..N-1 in order")
        return plan


def _letter(scenario: str) -> str:
    return "C" if scenario == "clean" else "N"


def _t0(seed: int, segment: int, j: int) -> float:
    return float(wrist.draw_target_start(seeds.trial_rng(seed, segment, j)))


def block_order(proto: DyadicProtocol, seed: int) -> list[int]:
    return [int(i) for i in seeds.session_rng(seed).permutation(len(proto.task.combinations))]


def expand_dyadic(proto: DyadicProtocol, seed: int) -> DyadicPlan:
    """The full ordered trial list of ``proto`` for ``seed``."""
    task = proto.task
    order = block_order(proto, seed)
    trials: list[DyadicTrial] = []

    def solo(segment: int, count: int, condition: str) -> None:
        s = task.solo_scenario
        for j in range(count):
            trials.append(DyadicTrial(len(trials), None, "solo", False, s, s, condition, condition,
                                      _t0(seed, segment, j)))

    solo(0, task.solo_before, "S1")
    for b, combo in enumerate(order):
        s1, s2 = task.combinations[combo]
        for j in range(task.trials_per_block):
            trials.append(DyadicTrial(len(trials), b, "interaction", True, s1, s2, _letter(s1) + _letter(s2),
                                      _letter(s2) + _letter(s1), _t0(seed, b + 1, j)))
    solo(len(order) + 1, task.solo_after, "S2")
    return DyadicPlan(proto.name, int(seed), tuple(trials), tuple(order))


__all__ = ["DyadicPlan", "DyadicProtocol", "DyadicTrial", "expand_dyadic", "is_dyadic", "load_dyadic",
           "parse_dyadic"]
