"""hicdev analyze tracking on a recording whose numbers are known in closed form (issue 11 item 5).

The recording is written with the project's Recorder as the dyadic engine writes one
(docs/dyadic.md): trials of 4 s at 1 kHz, the target 0, participant i's angle
+-a (1 + t) (alternating sign), so |e_theta| = a (1 + t) and its mean over 2 s < t < 4 s
is 4 a; k_w = b + c t at 200 Hz, so the mean over t > 2 s is b + 3 c and the temporal
mean's maximum is mean(b) + mean(c) 3.995.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.analysis.tracking import TrackingError, analyze_paths
from hicdev.cli import main
from hicdev.recording import Recorder

DT, DURATION, FROM = 0.001, 4.0, 2.0
# (condition 1, condition 2, a1, a2 (rad), (b1, c1), (b2, c2), complete)
TRIALS = [("S1", "S1", 0.010, 0.020, (5.0, 1.0), (6.0, 0.0), True),
          ("CN", "NC", 0.004, 0.008, (20.0, 1.0), (8.0, -0.5), True),
          ("CC", "CC", 0.003, 0.005, (18.0, 2.0), (16.0, 0.0), True),
          ("CN", "NC", 0.006, 0.012, (22.0, 3.0), (10.0, 0.5), True),
          ("NN", "NN", 0.030, 0.040, (7.0, 0.0), (9.0, 0.0), False),  # incomplete: not counted
          ("NN", "NN", 0.020, 0.025, (7.0, 0.0), (8.0, 0.0), True)]


def write_known(path, with_model: bool = True) -> None:
    rec = Recorder(str(path), metadata={"protocol": {"kind": "dyadic", "interaction_model": "3"}})
    tgt = rec.define_channel("/wrist/target", {"theta_t": "rad"})
    enc = rec.define_channel("/wrist/encoders", {"theta1": "rad", "theta2": "rad"})
    models = [rec.define_channel(f"/wrist/model{i}", {"k_w": "N m/rad"}) for i in (1, 2)] if with_model else []
    t = 0.5
    for n, (c1, c2, a1, a2, kw1, kw2, complete) in enumerate(TRIALS):
        t0 = t
        rec.event(t0, "trial_start", trial=n, condition1=c1, condition2=c2)
        steps = int(round(DURATION / DT)) if complete else 1500
        for k in range(steps):
            tt = k * DT
            sign = 1 if k % 2 else -1
            tgt.write(t0 + tt, (0.0,))
            enc.write(t0 + tt, (sign * a1 * (1 + tt), -sign * a2 * (1 + tt)))
            if k % 5 == 0:
                for ch, (b, c) in zip(models, (kw1, kw2)):
                    ch.write(t0 + tt, (b + c * tt,))
        t = t0 + steps * DT
        rec.event(t, "trial_end", trial=n, complete=complete)
        t += 0.3
    rec.close()


def expected() -> dict:
    out = {}
    for i in (0, 1):
        for row in TRIALS:
            if row[6]:
                out.setdefault(row[i], []).append((row[2 + i], row[4 + i]))
    res = {}
    for cond, members in out.items():
        a = np.mean([m[0] for m in members])
        b = np.mean([m[1][0] for m in members])
        c = np.mean([m[1][1] for m in members])
        res[cond] = {"abs_error_deg": math.degrees(4 * a), "k_w_mean": b + 3 * c,
                     "k_w_max": max(b, b + c * 3.995), "trials": len(members)}
    return res


def test_the_numbers_of_a_known_recording(tmp_path):
    path = tmp_path / "known.mcap"
    write_known(path)
    got = analyze_paths([path], steady_from=FROM)
    assert got["interaction_model"] == "3"
    want = expected()
    assert set(got["conditions"]) == set(want) == {"S1", "CN", "NC", "CC", "NN"}
    for cond, w in want.items():
        g = got["conditions"][cond]
        assert g["trials"] == w["trials"]
        for key in ("abs_error_deg", "k_w_mean", "k_w_max"):
            assert g[key] == pytest.approx(w[key], rel=1e-9), (cond, key)
    assert got["conditions"]["CC"]["trials"] == 2 and got["conditions"]["NN"]["trials"] == 2  # both members


def test_the_cli_json_and_a_recording_without_ground_truth(tmp_path):
    path = tmp_path / "real.mcap"
    write_known(path, with_model=False)  # a real rig: no model channels
    res = CliRunner().invoke(main, ["analyze", "tracking", str(path), "--json", "--from", "2"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    assert got["conditions"]["CN"]["k_w_mean"] is None and got["conditions"]["CN"]["k_w_max"] is None
    assert got["conditions"]["CN"]["abs_error_deg"] == pytest.approx(expected()["CN"]["abs_error_deg"], rel=1e-9)
    res = CliRunner().invoke(main, ["analyze", "tracking", str(path), "--report", str(tmp_path / "rep"), "--from", "2"])
    assert res.exit_code == 0 and "CN: |e|" in res.output and "k_w -" in res.output, res.output
    assert (tmp_path / "rep" / "abs_error_time.png").stat().st_size > 1000
    assert not (tmp_path / "rep" / "k_w.png").exists() and not (tmp_path / "rep" / "k_w_time.png").exists()


def test_a_recording_that_is_not_a_dyadic_session_is_refused(tmp_path):
    other = tmp_path / "other.mcap"
    rec = Recorder(str(other), metadata={"protocol": {"kind": "static"}})
    rec.close()
    with pytest.raises(TrackingError, match="not a dyadic tracking session"):
        analyze_paths([other])
    res = CliRunner().invoke(main, ["analyze", "tracking", str(other)])
    assert res.exit_code == 1 and res.output.count("\n") == 1 and "not a dyadic tracking session" in res.output
    res = CliRunner().invoke(main, ["analyze", "tracking", str(tmp_path / "missing.mcap")])
    assert res.exit_code != 0 and "cannot read the recording" in res.output
