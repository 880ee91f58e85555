"""Helpers for tests that run whole sessions on the emulated linear-axes rig."""

from __future__ import annotations

from pathlib import Path

from hicdev.config import load_rig

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "linear-axes.toml"


def rig_config(**sections):
    """The emulated default rig with some sections' fields replaced, e.g. limits={"max_force": 500}."""
    cfg = load_rig(RIG)
    update = {}
    for name, fields in sections.items():
        update[name] = getattr(cfg, name).model_copy(update=fields)
    return cfg.model_copy(update=update)


class Probe:
    """Collects per-cycle samples through the loop's on_cycle_end hook."""

    def __init__(self, sess, also=None):
        self.sess = sess
        self.rows = []
        self.also = also
        loop = sess.loop
        prev = loop.on_cycle_end

        def hook(t):
            if prev is not None:
                prev(t)
            rig = sess.rig
            sim = rig.emulator.sim
            self.rows.append((t, [a.position for a in rig.axes], [a.velocity for a in rig.axes],
                              [a.state for a in rig.axes], [d.state for d in sim.drives],
                              sess.safety.stopped))
            if self.also:
                self.also(t)

        loop.on_cycle_end = hook


#: where the emulators of the sessions built by emulated_session_kwargs() run; the
#: ``emulator_placement`` fixture (conftest.py) runs a test once per placement
PLACEMENT = {"process": False}


def emulator_process() -> bool:
    """True: the session's emulators run in their own process (hicdev/emulator_process.py)."""
    return PLACEMENT["process"]
