"""Chapter 3 on the rig: the tracking protocol, its session in lockstep, the analyses on recordings."""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.analysis.bayesian import study
from hicdev.analysis.bayesian.sessions import TrackingSession, downsample, read_tracking_session
from hicdev.cli import main
from hicdev.config import ConfigError, load_rig
from hicdev.experiment.engine import run_protocol
from hicdev.experiment.plan import expand
from hicdev.experiment.schema import check_against_rig, load_protocol, parse_protocol
from hicdev.experiment.tracking import PathProgress
from hicdev.models.tasks import reference_plan

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "trajectory_following.toml"
RIG_CH3 = ROOT / "rigs" / "linear-axes-arm-ch3.toml"
TABLE_3_2_HIGH = {"d": 48.07, "k": 576.8}  # x1, high stiffness


@pytest.fixture(autouse=True)
def one_blas_thread():
    """As hicdev analyze bayesian runs: BLAS threads fight on the shared 2-core machine."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        yield


def test_protocol_file_is_the_thesis_design_and_refuses_another_admittance():
    proto = load_protocol(PROTOCOL)
    task = proto.task
    assert (task.kind, task.repetitions, task.admittance_mass, task.admittance_damping) == \
        ("tracking", 15, (5.0, 5.0), (15.0, 15.0))
    plan = expand(proto, 4)
    assert [t.trial for t in plan.trials] == list(range(1, 16)) and all(not t.perturbed for t in plan.trials)
    check_against_rig(proto, load_rig(RIG_CH3))
    with pytest.raises(ConfigError, match=r"task.admittance_damping: the protocol needs \[15.0, 15.0\], the rig "
                                          r"renders admittance.damping = \[20.0, 20.0\]"):
        check_against_rig(proto, load_rig(ROOT / "rigs" / "linear-axes-arm.toml"))


def test_tracking_takes_no_perturbation_and_the_others_need_one():
    with pytest.raises(ConfigError, match="the tracking task has no perturbation"):
        parse_protocol('[protocol]\nname = "x"\n[task]\nkind = "tracking"\n[perturbation]\nkind = "force"\n'
                       'amplitude = 1.0\nT_rho1 = 0.07\nT_pert = 0.175\nonset_x2 = 0.4\nangles_deg = [15]\n')
    with pytest.raises(ConfigError, match=r"perturbation: the static task needs a \[perturbation\] table"):
        parse_protocol('[protocol]\nname = "x"\n[task]\nkind = "static"\npositions = [[0.0, 0.45]]\n')


def test_path_progress_completes_once_at_the_end_and_never_jumps_at_the_crossings():
    prog = PathProgress((0.0, 0.0), 0.04)
    path = reference_plan((0.0, 0.0)).x  # the smoothed desired path the arm follows, not the raw one
    done_at, last = [], 0
    for k, (x1, x2) in enumerate(path[::5]):
        if prog.update(x1, x2):
            done_at.append(k)
            prog.restart()
        assert prog.index >= last or done_at  # forward only
        # 0.5 mm of path per 5 ms step; where the smoothed path cuts a corner of the raw one the
        # nearest point moves faster, but never by the ~4 cm to another branch at a crossing
        assert prog.index - last < 0.02 / 0.001
        last = prog.index
    assert len(done_at) == 1 and done_at[0] >= len(path[::5]) - 3


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Two repetitions on the emulated rig with the chapter-3 high-stiffness arm, lockstep."""
    text = PROTOCOL.read_text().replace("repetitions = 15", "repetitions = 2")
    proto = parse_protocol(text, "two_repetitions.toml")
    out = tmp_path_factory.mktemp("ch3") / "two.mcap"
    run = run_protocol(proto, load_rig(RIG_CH3), lockstep=True, seed=3, out=out)
    assert run.completed
    return read_tracking_session(out)


def test_session_records_two_repetitions_at_the_arms_pace_and_its_truth(session):
    assert session.repetitions == [1, 2]
    dur = [len(session.select([r])) * 1e-3 for r in (1, 2)]
    period = reference_plan().duration  # 8 pi rad at 2.618 rad/s
    assert dur[1] == pytest.approx(period, abs=0.05)  # the second follows without pause
    assert dur[0] == pytest.approx(period, abs=0.05)  # the first without its lead-in
    i = session.select([1, 2])
    assert session.alpha_k == 16800.0
    # the truth is the arm's: its stiffness profile near Table 3.2 (our arm has no internal model of the
    # handle, docs/chapter3.md), the hand near its desired path
    assert np.mean(session.true_k[i, 0]) == pytest.approx(TABLE_3_2_HIGH["k"], rel=0.2)
    assert np.mean(session.true_d[i, 0]) == pytest.approx(TABLE_3_2_HIGH["d"], rel=0.2)
    assert 1e-4 < np.sqrt(np.mean((session.x[i] - session.xd[i]) ** 2)) < 0.01
    # the force drives the admittance: M x'' + D x' (eq. 3.40) explains it
    adm = 5.0 * session.ddx[i] + 15.0 * session.dx[i]
    assert np.corrcoef(adm[:, 0], session.u[i, 0])[0, 1] > 0.9


def test_simulation_grid_and_intention_on_the_recorded_session(session):
    grid = study.simulation_grid(session, "t", grid_d=(20.0, 45.0), grid_k=(300.0, 600.0))
    assert np.array(grid["smse"]).shape == (2, 2) and np.isfinite(grid["msll"]).all()
    assert 0.0 < grid["naive_smse"] < 1.0 and grid["training_points"] == pytest.approx(3 * 19.2, abs=2)
    near = study.near_truth(grid)
    assert near["cells"] == 1  # mu_d 45, mu_k 600 (truth ~42, ~510); mu_d 20 and mu_k 300 are > 30 % off
    it = study.intention(session, "t")
    assert it["high"]["rms_xd_error_m"] < 3 * it["rms_x_error_m"]
    assert 0 < it["high"]["mean_sd_m"] < 1e-3  # prior SD of x_d: 1 mm


@pytest.mark.parametrize("gamma", ["x", "t"])
def test_simulation_validation_holds_out_the_training_samples(session, gamma):
    """Both grids start at the first sample: without the hold-out every 0.2 Hz and every third 3 Hz training
    sample was also validated, where a naive GP whose ML-II noise collapsed scores its noise level."""
    idx = session.select(session.repetitions)
    rate = study.SIM[gamma][0]
    tr, va = study.simulation_split(session, idx, rate)
    full = downsample(session.t, idx, study.VALIDATION_HZ)
    assert np.intersect1d(tr, va).size == 0 and np.intersect1d(tr, full).size > 0
    assert va.size == full.size - np.intersect1d(tr, full).size and np.all(np.diff(va) > 0)


def test_lockstep_answer_timeout_comes_from_the_environment(monkeypatch, tmp_path):
    """A slow host (qemu TCG) raises the lockstep answer timeout; a bad value is one line and no file."""
    from hicdev.session import ANSWER_TIMEOUT_ENV, Session

    cfg = load_rig(RIG_CH3)
    monkeypatch.setenv(ANSWER_TIMEOUT_ENV, "7.5")
    sess = Session(cfg, lockstep=True)
    try:
        assert sess.clock.answer_timeout == 7.5
    finally:
        sess.close()
    for bad in ("soon", "0", "-1", "inf"):
        monkeypatch.setenv(ANSWER_TIMEOUT_ENV, bad)
        with pytest.raises(ConfigError, match=ANSWER_TIMEOUT_ENV):
            Session(cfg, lockstep=True, out=tmp_path / "x.mcap")
        assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_cli_json_and_plots_of_a_simulation_session(session, tmp_path):
    import json

    res = CliRunner().invoke(main, ["analyze", "bayesian", session.path, "--json", "--report", str(tmp_path)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert set(out) == {"simulation", "intention"}  # two repetitions: no experiment
    for gamma in ("x", "t"):
        grid = out["simulation"][gamma]["high"]
        assert np.array(grid["smse"]).shape == (10, 10) and np.array(grid["msll"]).shape == (10, 10)
        assert grid["mu_d"][0] == 5.0 and grid["mu_d"][-1] == 50.0 and grid["mu_k"][-1] == 1000.0
        for key in ("naive_smse", "naive_msll", "true_d", "true_k"):
            assert np.isfinite(grid[key])
    assert out["intention"]["rms_xd_error_m"] > 0 and out["intention"]["rms_x_error_m"] > 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["intention_t.png", "intention_x.png", "simulation_t_high.png", "simulation_x_high.png"]


def synthetic_session(reps=15, seed=0) -> TrackingSession:
    """15 repetitions of the reference path with a known impedance force about it, plus noise."""
    rng = np.random.default_rng(seed)
    plan = reference_plan()
    step = 10  # 100 Hz
    xd, vd, ad = (np.tile(a[::step], (reps, 1)) for a in (plan.x, plan.v, plan.a))
    n = len(xd)
    t = np.arange(n) * step * 1e-3
    lag = 3
    x, dx, ddx = (np.roll(a, lag, 0) for a in (xd, vd, ad))
    u = 2.0 * (ad - ddx) + 20.0 * (vd - dx) + 100.0 * (xd - x) + 0.01 * rng.standard_normal((n, 2))
    rep = np.repeat(np.arange(1, reps + 1), len(plan.x[::step]))
    return TrackingSession("synthetic", t, x, dx, ddx, u, rep, (0.0, 0.45))


def test_experiment_smse_falls_with_the_training_points():
    res = study.experiment(synthetic_session(), repeats=3, hs=(2, 10, 40), naive_pool=40)
    ident, diff = res["identical"]["mean"], res["different"]["mean"]
    assert ident[0] > ident[1] > ident[2], ident
    assert diff[2] >= ident[2] and diff[0] > diff[2], (ident, diff)  # unseen regions predict worse
    assert res["identical"]["candidates"] > res["different"]["candidates"] > 40
    for scen in ("identical", "different"):  # every candidate trains: identical regions predict best
        ref = res[scen]["references"]
        assert all(np.isfinite(v) and v >= 0 for v in ref.values()), (scen, ref)
    assert res["identical"]["references"]["smse_all_candidates"] < res["identical"]["mean"][-1]


def test_downsample_picks_the_nearest_samples_of_the_grid():
    t = np.arange(0, 10, 0.001)
    idx = downsample(t, np.arange(2000, 7000), 10.0)
    np.testing.assert_allclose(np.diff(t[idx]), 0.1, atol=1e-9)
    assert idx[0] == 2000


def test_cli_refuses_a_session_that_is_not_trajectory_following(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    res = CliRunner().invoke(main, ["analyze", "bayesian", str(bad)])
    assert res.exit_code == 1 and "cannot read the recording" in res.output
    res = CliRunner().invoke(main, ["analyze", "bayesian", str(tmp_path / "missing.mcap")])
    assert res.exit_code == 1 and "no such recording" in res.output


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("can_remote") is None,
                    reason="python-can-remote is not installed (pip install python-can-remote): "
                           "no cross-process bus without SocketCAN")
def test_tracking_protocol_in_two_processes_equals_one_process(tmp_path):
    """hicdev emulate (the chapter-3 arm) and hicdev run (client rig file) over python-can-remote and the
    participant link, lockstep, one repetition: the arm hears the reference, the repetition ends, and
    /axes equal the same protocol run in one process."""
    from test_cross_process import HICDEV, REPO, SLACK, START_TIMEOUT, free_port, read, start, stop, \
        wait_for_line, wait_for_port

    from hicdev.recording.reader import read_recording

    bus_port, link = free_port(), f"127.0.0.1:{free_port()}"
    url = f"remote:ws://127.0.0.1:{bus_port}/"
    proto = tmp_path / "one_repetition.toml"
    proto.write_text(PROTOCOL.read_text().replace("repetitions = 15", "repetitions = 1"))
    rig = tmp_path / "client.toml"
    rig.write_text((ROOT / "rigs" / "linear-axes-arm-ch3-client.toml").read_text().replace("127.0.0.1:47001", link))
    out = tmp_path / "two.mcap"
    procs = []
    try:
        server = start([sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0",
                        f"--port={bus_port}", "--host=127.0.0.1"], tmp_path / "server.log")
        procs.append(server)
        wait_for_port(bus_port, server, START_TIMEOUT)
        emulator = start([*HICDEV, "emulate", "linear-axes", "--rig", str(RIG_CH3), "--bus", url, "--lockstep",
                          "--instructions", link, "--seed", "3"], tmp_path / "emulate.log")
        procs.append(emulator)
        wait_for_line(emulator, emulator.log_path, "emulating", START_TIMEOUT)
        client = subprocess.run([*HICDEV, "run", str(proto), "--rig", str(rig), "--bus", url, "--lockstep",
                                 "--seed", "3", "--out", str(out)],
                                cwd=REPO, capture_output=True, text=True, timeout=120.0 * SLACK)
        assert client.returncode == 0, f"client failed:\n{client.stderr}\nemulator:\n{read(emulator)}"
        assert "1 trials completed (0 perturbed), 0 incomplete" in client.stderr, client.stderr
        assert stop(emulator) == 0, read(emulator)
    finally:
        for proc in reversed(procs):
            stop(proc, signal.SIGTERM if proc is procs[0] else signal.SIGINT)
    two = read_recording(out)
    assert "trial.repetition_end" in [e["kind"] for e in two.events]
    one = read_recording(run_protocol(parse_protocol(proto.read_text(), str(proto)), load_rig(RIG_CH3),
                                      lockstep=True, seed=3, out=tmp_path / "one.mcap").out)
    a, b = one.channels["/axes"], two.channels["/axes"]
    for field in a:
        assert np.array_equal(a[field], b[field]), f"/axes {field} differs from the one-process run"


def test_cli_says_when_a_recording_is_truncated_and_strict_refuses_it(session, tmp_path):
    """As analyze impedance does (issue 14): a killed recording is read, and said to be truncated."""
    from pathlib import Path

    data = Path(session.path).read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])  # what a SIGKILL leaves: no summary, a partial chunk
    ok = CliRunner().invoke(main, ["analyze", "bayesian", session.path, "--json"])
    assert ok.exit_code == 0 and "warning" not in ok.output.split("\n")[0]
    res = CliRunner().invoke(main, ["analyze", "bayesian", str(cut), "--json"])
    assert res.exit_code == 0, res.output
    assert "warning:" in res.output and "truncated" in res.output
    strict = CliRunner().invoke(main, ["analyze", "bayesian", str(cut), "--json", "--strict"])
    assert strict.exit_code == 1 and "Error:" in strict.output and "truncated" in strict.output
