"""Plans: deterministic expansion of a protocol and a seed, balanced as the thesis designs, resumable."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from hicdev.experiment import seeds
from hicdev.experiment.plan import PERTURBED, Plan, expand, recompute_trial
from hicdev.experiment.schema import THESIS_ANGLES_DEG, load_protocol

ROOT = Path(__file__).resolve().parents[1]
STATIC = load_protocol(ROOT / "protocols" / "static_posture.toml")
DYNAMIC = load_protocol(ROOT / "protocols" / "dynamic_reaching.toml")


def test_same_seed_same_plan_different_seed_different_order():
    for proto in (STATIC, DYNAMIC):
        a, b, c = expand(proto, 7), expand(proto, 7), expand(proto, 8)
        assert a == b and a.to_json() == b.to_json()
        assert [t.angle_deg for t in a.trials] != [t.angle_deg for t in c.trials]
        assert [t.wait for t in a.trials] != [t.wait for t in c.trials]


def test_dynamic_plan_blocks_perturbed_trials_and_angles():
    plan = expand(DYNAMIC, 3)
    assert len(plan.trials) == 180 and plan.blocks == 3
    assert [t.trial for t in plan.trials] == list(range(1, 181))
    for b in (1, 2, 3):
        block = [t for t in plan.trials if t.block == b]
        assert [t.block_trial for t in block] == list(range(1, 61))
        perturbed = [t for t in block if t.perturbed]
        assert len(perturbed) == 20
        assert sorted(t.angle_deg for t in perturbed) == sorted(THESIS_ANGLES_DEG)  # once per block
    counts = Counter(t.angle_deg for t in plan.trials if t.condition == PERTURBED)
    assert set(counts) == set(THESIS_ANGLES_DEG) and set(counts.values()) == {3}
    assert all(t.angle_deg is None for t in plan.trials if not t.perturbed)
    assert all(t.start == (0.0, 0.30) and t.goal == (0.0, 0.55) for t in plan.trials)
    waits = np.array([t.wait for t in plan.trials])
    assert waits.min() >= 0.5 and waits.max() <= 1.5 and waits.std() > 0.2


def test_perturbed_slots_are_spread_uniformly_over_seeds():
    # over many seeds every slot of a block is perturbed about 1/3 of the time
    hits = np.zeros(60)
    for seed in range(150):
        for t in expand(DYNAMIC, seed).trials[:60]:
            hits[t.block_trial - 1] += t.perturbed
    assert hits.min() > 150 / 3 - 25 and hits.max() < 150 / 3 + 25


def test_static_plan_covers_positions_times_angles():
    plan = expand(STATIC, 11)
    assert len(plan.trials) == 100 and plan.blocks == 5
    cells = Counter((t.start, t.angle_deg) for t in plan.trials)
    assert len(cells) == 100 and set(cells.values()) == {1}
    assert [plan.trials[20 * b].start for b in range(5)] == [tuple(p) for p in STATIC.task.positions]
    assert all(t.perturbed and t.goal is None for t in plan.trials)
    waits = np.array([t.wait for t in plan.trials])
    assert waits.min() >= 1.0 and waits.max() <= 3.0
    # each block's angle order is its own permutation
    orders = [tuple(t.angle_deg for t in plan.trials if t.block == b) for b in range(1, 6)]
    assert len(set(orders)) == 5


def test_plan_json_round_trip_and_resume_from_trial_k():
    plan = expand(DYNAMIC, 5)
    stored = Plan.from_json(plan.to_json())
    assert stored == plan
    k = 38
    assert stored.from_trial(k) == expand(DYNAMIC, 5).trials[k - 1:]
    assert stored.from_trial(k)[0].trial == 38 and stored.from_trial(k)[-1].trial == 180
    with pytest.raises(ValueError, match="trial 181 is not in this plan of 180 trials"):
        stored.from_trial(181)
    with pytest.raises(ValueError, match="not a valid stored plan"):
        Plan.from_json('{"format": "something else"}')


def test_any_trial_is_recomputed_from_its_own_seed_nodes():
    for proto, picks in ((DYNAMIC, [(1, 1), (2, 17), (3, 60)]), (STATIC, [(1, 1), (4, 13), (5, 20)])):
        plan = expand(proto, 21)
        for block, bt in picks:
            trial = next(t for t in plan.trials if t.block == block and t.block_trial == bt)
            assert recompute_trial(proto, 21, block, bt) == trial


def test_seed_tree_is_the_numpy_spawn_tree():
    root = np.random.SeedSequence(42)
    session, block0, block1 = root.spawn(3)
    b1_draws, b1_t0, b1_t1 = block1.spawn(3)
    t1_draws, t1_pert = b1_t1.spawn(2)
    assert seeds.node(42, 0).generate_state(4).tolist() == session.generate_state(4).tolist()
    assert seeds.node(42, 2, 0).generate_state(4).tolist() == b1_draws.generate_state(4).tolist()
    assert seeds.node(42, 2, 2, 1).generate_state(4).tolist() == t1_pert.generate_state(4).tolist()
    a = seeds.trial_rng(42, 1, 1).random(3)
    b = np.random.Generator(np.random.PCG64(t1_draws)).random(3)
    assert a.tolist() == b.tolist()
    assert seeds.emulator_seed(42, 1) == 42 and seeds.emulator_seed(42, 2) != seeds.emulator_seed(42, 3)
    with pytest.raises(ValueError, match="non-negative integer"):
        seeds.node(-1)
