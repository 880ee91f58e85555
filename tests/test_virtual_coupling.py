"""Issue 10's coupling acceptance: the wrist rig of rigs/wrist-dyad.toml in lockstep, recorded, checked on the wire.

Hand 1 pushes 1 N m for 2 s, then both hands are relaxed (passive wrists). From the raw CAN of the
recording, cycle by cycle (SYNC to SYNC): the current command each I/O module was sent (RPDO1, analog
output code x peak current / 32767, x torque constant) equals the coupling law applied to the encoder
angles the controller read in that cycle (TPDO1 of both counters), within half a converter step. The law,
written out here independently of hicdev/controllers/virtual_coupling.py:

    d_k = theta_2,k - theta_1,k,  tau_1 = clip(k_VC d_k + b_VC (d_k - d_k-1) / T),  tau_2 = -tau_1

with the damper b_VC = k_VC (1.5 T + 1 / (2 pi 2 kHz)) (docs/wrist-rig.md; 0 in the first cycle, which has no
d_k-1). And |d| decays, with no 2 s window after the push larger than the one before (one count of slack),
over 20 s, at the thesis's 17.2 N m/rad and at twice that.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from hicdev.config import load_wrist_rig
from hicdev.coupling_session import run_coupling
from hicdev.recording import read_recording
from hicdev.wrist_rig import HANDLES

RIG = "rigs/wrist-dyad.toml"
COUNT = 2 * math.pi / 20000              # rad per count
STEP = 0.75 * 20.0 / 32767               # N m per analog output code (torque constant x peak current)
PUSH_END = 2.5                           # s: the rig file's push, 0.5 s + 2 s
T = 0.001


def _angle(data: bytes) -> float:
    counts = struct.unpack_from("<L", data)[0]
    return (counts - 20000 if counts >= 10000 else counts) * COUNT


def _cycles(rec, enc_ids, io_ids):
    """Per SYNC: the angles of TPDO1 of both encoders and the codes of RPDO1 of both I/O modules."""
    out, cur = [], None
    f = rec.frames
    for i in range(len(f)):
        arb, rx = int(f.id[i]), bool(f.rx[i])
        if arb == 0x080 and not rx:
            cur = {"t": float(f.t[i])}
            out.append(cur)
        elif cur is None:
            continue  # bring-up
        elif rx and arb in enc_ids:
            cur[("theta", enc_ids.index(arb))] = _angle(f.payload(i))
        elif not rx and arb in io_ids:
            cur.setdefault(("rpdo", io_ids.index(arb)), struct.unpack("<Bh", f.payload(i)))  # the cycle's, not the close's
    return out


@pytest.mark.slow
@pytest.mark.parametrize("stiffness", [17.2, 34.4])
def test_commanded_torque_is_the_coupling_law_of_the_angles_read_and_the_pair_settles(tmp_path, stiffness):
    cfg = load_wrist_rig(RIG)
    limit = cfg.limits.torque_limit
    out = tmp_path / "coupling.mcap"
    sess = run_coupling(cfg, PUSH_END + 20.0, lockstep=True, out=out, stiffness=stiffness)
    assert sess.safety.stop is None
    rec = read_recording(out)
    enc_ids = [0x180 + cfg.handles[h].encoder_node_id for h in HANDLES]
    io_ids = [0x200 + cfg.handles[h].io_node_id for h in HANDLES]
    cycles = _cycles(rec, enc_ids, io_ids)
    assert len(cycles) == 22500
    b = stiffness * (1.5 * T + 1 / (2 * math.pi * 2000.0))
    worst, prev, diffs = 0.0, None, []
    for c in cycles:
        d = c[("theta", 1)] - c[("theta", 0)]
        tau = stiffness * d + (b * (d - prev) / T if prev is not None else 0.0)
        tau = max(-limit, min(limit, tau))
        prev = d
        diffs.append(d)
        (en1, code1), (en2, code2) = c[("rpdo", 0)], c[("rpdo", 1)]
        assert en1 == en2 == 0x01  # enable lines on
        worst = max(worst, abs(code1 * STEP - tau), abs(code2 * STEP + tau))
    assert worst <= STEP / 2 + 1e-12
    diffs = np.abs(np.array(diffs))
    t = np.array([c["t"] for c in cycles])
    assert np.abs(rec.channels["/wrist/truth"]["theta2"]).max() > 0.15  # the spring pulled handle 2 along
    after = t >= PUSH_END
    windows = [diffs[after & (t >= PUSH_END + w) & (t < PUSH_END + w + 2.0)].max() for w in range(0, 20, 2)]
    for earlier, later in zip(windows, windows[1:]):
        assert later <= earlier + COUNT + 1e-12, windows  # no growing oscillation
    assert windows[-1] <= 2 * COUNT + 1e-12, windows     # settled to the encoder's resolution
