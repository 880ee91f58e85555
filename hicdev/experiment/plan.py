"""A protocol and a seed expanded into the full ordered list of trials.

The plan is deterministic (seed tree of :mod:`hicdev.experiment.seeds`) and is
stored as JSON in the recording's ``protocol`` metadata, so a resumed session
continues with exactly the trials the first part would have run, and the
analysis knows every trial's condition without re-deriving it.

Numbering is 1-based where people read it: ``trial`` (in the session),
``block`` and ``block_trial``. Positions are arm coordinates (m).

- static task: block = position (listed or random order); every trial is
  perturbed; the block's angles (each ``repetitions`` times) in a random order;
  ``wait`` is T_random before the onset (perturbation node).
- dynamic task: the session's angles (each ``repetitions`` times) are dealt to
  the blocks round by round (each round a random permutation of the set, so a
  block of as many perturbed trials as there are angles gets each angle once);
  each block picks its perturbed trials uniformly at random; ``wait`` is the
  random wait before the go cue (trial node).
- tracking task: one block; trial = one repetition of the reference trajectory, all
  unperturbed, starting at the reference's start point; ``wait`` (before the go cue) only
  matters for the first trial (the others follow without pause).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from hicdev.experiment import seeds
from hicdev.experiment.schema import DynamicTask, ProtocolFile, StaticTask, TrackingTask

PLAN_FORMAT = "hicdev-plan 1"
PERTURBED = "perturbed"
UNPERTURBED = "unperturbed"

Point = tuple[float, float]


@dataclass(frozen=True)
class Trial:
    trial: int            # 1-based, in the session
    block: int            # 1-based
    block_trial: int      # 1-based, in the block
    condition: str        # "perturbed" | "unperturbed"
    angle_deg: float | None
    start: Point          # arm coordinates, m
    goal: Point | None    # dynamic task only
    wait: float           # s: before the go cue (dynamic) or before the onset (static)

    @property
    def perturbed(self) -> bool:
        return self.condition == PERTURBED

    def to_dict(self) -> dict:
        d = asdict(self)
        d["start"] = list(self.start)
        d["goal"] = None if self.goal is None else list(self.goal)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Trial":
        goal = d.get("goal")
        angle = d.get("angle_deg")
        return cls(int(d["trial"]), int(d["block"]), int(d["block_trial"]), str(d["condition"]),
                   None if angle is None else float(angle), (float(d["start"][0]), float(d["start"][1])),
                   None if goal is None else (float(goal[0]), float(goal[1])), float(d["wait"]))


@dataclass(frozen=True)
class Plan:
    protocol: str
    task: str
    seed: int
    trials: tuple[Trial, ...]

    @property
    def blocks(self) -> int:
        return max((t.block for t in self.trials), default=0)

    def from_trial(self, number: int) -> tuple[Trial, ...]:
        """Trials ``number`` (1-based) to the end."""
        if not 1 <= number <= len(self.trials):
            raise ValueError(f"trial {number} is not in this plan of {len(self.trials)} trials")
        return self.trials[number - 1:]

    def to_json(self) -> str:
        return json.dumps({"format": PLAN_FORMAT, "protocol": self.protocol, "task": self.task,
                           "seed": self.seed, "seed_tree": seeds.SEED_TREE_DOC,
                           "trials": [t.to_dict() for t in self.trials]}, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "Plan":
        try:
            d = json.loads(text)
            if d.get("format") != PLAN_FORMAT:
                raise ValueError(f"plan format {d.get('format')!r}, expected {PLAN_FORMAT!r}")
            trials = tuple(Trial.from_dict(t) for t in d["trials"])
            plan = cls(str(d["protocol"]), str(d["task"]), int(d["seed"]), trials)
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"not a valid stored plan: {exc}") from None
        if [t.trial for t in trials] != list(range(1, len(trials) + 1)):
            raise ValueError("not a valid stored plan: trial numbers are not 1..N in order")
        return plan


def expand(proto: ProtocolFile, seed: int) -> Plan:
    """The full ordered trial list of ``proto`` for ``seed``."""
    task = proto.task
    if isinstance(task, StaticTask):
        trials = _static(proto, task, seed)
    elif isinstance(task, TrackingTask):
        trials = [_tracking_trial(task, seed, t) for t in range(task.repetitions)]
    else:
        trials = _dynamic(proto, task, seed)
    return Plan(proto.name, task.kind, int(seed), tuple(trials))


def recompute_trial(proto: ProtocolFile, seed: int, block: int, block_trial: int) -> Trial:
    """One trial rebuilt from its own nodes of the seed tree (and its block's), not the whole plan."""
    task = proto.task
    if isinstance(task, StaticTask):
        order = _static_block_order(task, seed)
        return _static_block(proto, task, seed, order, block - 1, only=block_trial - 1)[0]
    if isinstance(task, TrackingTask):
        if block != 1 or not 1 <= block_trial <= task.repetitions:
            raise ValueError(f"the tracking protocol has block 1 with trials 1..{task.repetitions}")
        return _tracking_trial(task, seed, block_trial - 1)
    deal = _dynamic_deal(proto, task, seed)
    return _dynamic_block(task, seed, deal, block - 1, only=block_trial - 1)[0]


# -- static --------------------------------------------------------------
def _static_block_order(task: StaticTask, seed: int) -> list[int]:
    n = len(task.positions)
    if task.position_order == "random":
        return [int(i) for i in seeds.session_rng(seed).permutation(n)]
    return list(range(n))


def _static_block(proto: ProtocolFile, task: StaticTask, seed: int, order: list[int], b: int,
                  only: int | None = None) -> list[Trial]:
    pert = proto.perturbation
    angles = [a for a in pert.angles_deg for _ in range(pert.repetitions)]
    perm = seeds.block_rng(seed, b).permutation(len(angles))
    pos = task.positions[order[b]]
    per_block = len(angles)
    lo, hi = task.wait
    out = []
    for t in range(per_block) if only is None else (only,):
        if not 0 <= t < per_block:
            raise ValueError(f"block {b + 1} has trials 1..{per_block}, not {t + 1}")
        wait = float(seeds.perturbation_rng(seed, b, t).uniform(lo, hi))
        out.append(Trial(b * per_block + t + 1, b + 1, t + 1, PERTURBED, float(angles[perm[t]]),
                         (float(pos[0]), float(pos[1])), None, wait))
    return out


def _static(proto: ProtocolFile, task: StaticTask, seed: int) -> list[Trial]:
    order = _static_block_order(task, seed)
    return [t for b in range(len(order)) for t in _static_block(proto, task, seed, order, b)]


# -- dynamic -------------------------------------------------------------
def _dynamic_deal(proto: ProtocolFile, task: DynamicTask, seed: int) -> list[list[float]]:
    """The session's angles dealt to the blocks, round by round (each round a permutation of the set)."""
    pert = proto.perturbation
    rng = seeds.session_rng(seed)
    angles = list(pert.angles_deg)
    stream = [float(angles[i]) for _ in range(pert.repetitions) for i in rng.permutation(len(angles))]
    p = task.perturbed_per_block
    return [stream[b * p:(b + 1) * p] for b in range(task.blocks)]


def _dynamic_block(task: DynamicTask, seed: int, deal: list[list[float]], b: int,
                   only: int | None = None) -> list[Trial]:
    n, p = task.trials_per_block, task.perturbed_per_block
    if not 0 <= b < task.blocks:
        raise ValueError(f"the protocol has blocks 1..{task.blocks}, not {b + 1}")
    slots = sorted(int(i) for i in seeds.block_rng(seed, b).choice(n, size=p, replace=False))
    angle_at = dict(zip(slots, deal[b]))
    lo, hi = task.wait
    start = (float(task.start[0]), float(task.start[1]))
    goal = (float(task.goal[0]), float(task.goal[1]))
    out = []
    for t in range(n) if only is None else (only,):
        if not 0 <= t < n:
            raise ValueError(f"block {b + 1} has trials 1..{n}, not {t + 1}")
        wait = float(seeds.trial_rng(seed, b, t).uniform(lo, hi))
        angle = angle_at.get(t)
        out.append(Trial(b * n + t + 1, b + 1, t + 1, UNPERTURBED if angle is None else PERTURBED,
                         angle, start, goal, wait))
    return out


def _dynamic(proto: ProtocolFile, task: DynamicTask, seed: int) -> list[Trial]:
    deal = _dynamic_deal(proto, task, seed)
    return [t for b in range(task.blocks) for t in _dynamic_block(task, seed, deal, b)]


# -- tracking ------------------------------------------------------------
def _tracking_trial(task: TrackingTask, seed: int, t: int) -> Trial:
    lo, hi = task.wait
    wait = float(seeds.trial_rng(seed, 0, t).uniform(lo, hi))
    return Trial(t + 1, 1, t + 1, UNPERTURBED, None, task.start, None, wait)
