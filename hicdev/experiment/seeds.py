"""The seed tree of a session: session -> block -> trial -> perturbation.

Every random draw of a protocol comes from one integer seed through
:class:`numpy.random.SeedSequence` spawn keys, so any node can be rebuilt on its
own from the seed and its path; a trial's draws never depend on how many
numbers another trial drew. At every node, child 0 is the node's own draws and
children 1, 2, ... are its sub-nodes (block b, trial t are 0-based here):

=====================  =======================  ===========================================
node                   spawn key                what it draws
=====================  =======================  ===========================================
session draws          ``(0,)``                 block order, the deal of angles to blocks
block b                ``(b + 1,)``             (its children only)
block b draws          ``(b + 1, 0)``           which trials are perturbed, angle order
trial t of block b     ``(b + 1, t + 1)``       (its children only)
trial draws            ``(b + 1, t + 1, 0)``    the random wait before the go cue
perturbation           ``(b + 1, t + 1, 1)``    T_random before the onset (static task)
=====================  =======================  ===========================================

``SeedSequence(seed, spawn_key=k)`` is exactly the node that
``SeedSequence(seed).spawn(...)`` would reach along ``k``, so the tree is the
usual numpy spawn tree, addressed directly. Generators are PCG64.
"""

from __future__ import annotations

import numpy as np

SEED_TREE_DOC = ("numpy SeedSequence(seed, spawn_key=k), PCG64; session draws (0,), block b (b+1,) with draws "
                 "(b+1,0), trial t (b+1,t+1) with draws (b+1,t+1,0), perturbation (b+1,t+1,1); b, t 0-based")
#: spawn key of the emulator seed of part p >= 2 of a resumed session (part 1 uses the seed itself)
EMULATOR_PART_KEY = 0xE


def _check(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"a session seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def node(seed: int, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(_check(seed), spawn_key=tuple(int(k) for k in key))


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(node(seed, *key)))


def session_rng(seed: int) -> np.random.Generator:
    return _rng(seed, 0)


def block_rng(seed: int, block: int) -> np.random.Generator:
    return _rng(seed, block + 1, 0)


def trial_rng(seed: int, block: int, trial: int) -> np.random.Generator:
    return _rng(seed, block + 1, trial + 1, 0)


def perturbation_rng(seed: int, block: int, trial: int) -> np.random.Generator:
    return _rng(seed, block + 1, trial + 1, 1)


def emulator_seed(seed: int, part: int) -> int:
    """The emulated rig's seed for part ``part`` of a session: fresh noise after a resume."""
    if part <= 1:
        return _check(seed)
    return int(node(seed, EMULATOR_PART_KEY, part).generate_state(1)[0])
