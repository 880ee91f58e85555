"""The wrist participant at a rig handle, the model-only dyad, determinism and the fit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.models import wrist
from hicdev.models.wrist import WristParams
from hicdev.models.wrist_dyad import chapter5_conditions, rmse, simulate
from hicdev.models.wrist_fit import FIT_FILE, check_scenarios, compute_fit, load_scenarios
from hicdev.models.wrist_participant import WristParticipant

SCEN = {"clean": 0.03, "noisy": 0.11, "sigma_vc": 0.012}


def _rig(participants, instructions, t0, seconds, k_vc=17.2, dt=1e-3):
    """A minimal 1 kHz stand-in for the rig: two handles, iota theta'' = tau_w + tau_VC (semi-implicit)."""
    p = WristParams()
    theta, dtheta = [0.0, 0.0], [0.0, 0.0]
    for part, ins in zip(participants, instructions):
        part.reset(0.0, 0.0)
        part.instruct(ins)
    coupled = len(participants) == 2
    angles, gts = [], []
    for i in range(int(round(seconds / dt))):
        t = i * dt
        vc = k_vc * (theta[1] - theta[0]) if coupled else 0.0
        target = float(wrist.multisine_target(t0 + t))
        if i % 5 == 0:
            angles.append(list(theta))
        torques = [part.step(t, dt, theta[j], dtheta[j], vc if j == 0 else -vc, target)
                   for j, part in enumerate(participants)]
        if i % 5 == 0:
            gts.append([part.ground_truth() for part in participants])
        for j in range(len(participants)):
            dtheta[j] += dt / p.inertia * (torques[j] + (vc if j == 0 else -vc))
        for j in range(len(participants)):
            theta[j] += dt * dtheta[j]
    return np.array(angles), gts


def test_participants_on_a_1khz_rig_match_the_model_only_dyad():
    t0, seconds = float(wrist.target_start_times()[3]), 2.0
    parts = [WristParticipant(seed=11, scenarios=SCEN), WristParticipant(seed=12, scenarios=SCEN)]
    ins = [{"event": "trial_start", "scenario": "clean", "coupled": True, "partner_scenario": "noisy"},
           {"event": "trial_start", "scenario": "noisy", "coupled": True, "partner_scenario": "clean"}]
    angles, gts = _rig(parts, ins, t0, seconds)
    rngs = [np.random.default_rng(np.random.SeedSequence([s, 0])) for s in (11, 12)]
    tr = simulate(WristParams(), 1, (0.03, 0.11), seed=0, sigma_vc=0.012, duration=seconds,
                  t0=np.array([t0]), noise_rngs=rngs)
    assert angles[:, 0] == pytest.approx(tr.theta_w[0][0], abs=1e-9)
    assert angles[:, 1] == pytest.approx(tr.theta_w[1][0], abs=1e-9)
    k_w = np.array([[g["k_w"] for g in row] for row in gts])
    assert k_w[:, 0] == pytest.approx(tr.k_w[0][0], rel=1e-9)
    assert k_w[:, 1] == pytest.approx(tr.k_w[1][0], rel=1e-9)
    assert np.abs(angles).max() > 0.05  # it tracked something


def test_ground_truth_carries_the_model_state_and_the_activation_identities():
    part = WristParticipant(seed=3, scenarios=SCEN)
    _, gts = _rig([part], [{"event": "trial_start", "scenario": "noisy"}], 0.0, 1.0)
    g = gts[-1][0]
    for key in ("k_w", "e_hat", "e_hat_sd", "estimate_sd", "tau_ra", "tau_ca", "a_fcr", "a_ecrl"):
        assert np.isfinite(g[key]), key
    assert g["e_hat_sd"] == SCEN["noisy"] and g["sigma_h"] is None and not g["coupled"]
    assert g["a_ra"] == pytest.approx(g["tau_ra"] + g["tau_ca"])          # eq. 5.37 on the model's torque
    assert g["a_ca"] == pytest.approx(g["k_w"] * WristParams().coactivation_per_stiffness)  # eq. 5.38
    assert g["torque"] == pytest.approx(g["tau_ra"] + g["tau_ca"])
    assert g["a_fcr"] >= 0 >= g["a_ecrl"]


def test_coupled_trial_uses_the_partner_oracle():
    part = WristParticipant(seed=3, scenarios=SCEN)
    part.reset(0.0, 0.0)
    part.instruct({"event": "trial_start", "scenario": "clean", "coupled": True, "partner_scenario": "noisy"})
    part.step(0.0, 1e-3, 0.0, 0.0, 0.0, 0.0)
    g = part.ground_truth()
    sigma_h = np.hypot(SCEN["noisy"], SCEN["sigma_vc"])
    assert g["sigma_h"] == pytest.approx(sigma_h)                                  # eq. 5.24
    assert g["e_hat_sd"] == pytest.approx(wrist.error_estimate_sd(SCEN["clean"], sigma_h))  # eq. 5.30


def test_torque_is_held_between_model_samples_and_zero_outside_trials():
    part = WristParticipant(seed=1, scenarios=SCEN)
    part.reset(0.0, 0.0)
    assert part.step(0.0, 1e-3, 0.1, 0.0, 0.0, 0.0) == 0.0  # no trial yet
    part.instruct({"event": "trial_start", "sigma_v": 0.05})
    torques = [part.step(i * 1e-3, 1e-3, 0.05, 0.0, 0.0, 0.0) for i in range(10)]
    assert torques[0] < 0 and len(set(torques[:5])) == 1 and len(set(torques[5:])) == 1
    part.instruct({"event": "trial_end", "cue": "rest"})
    assert part.step(0.01, 1e-3, 0.05, 0.0, 0.0, 0.0) == 0.0
    assert part.ground_truth() == {"t": pytest.approx(0.011), "trial": False, "torque": 0.0, "cue": "rest"}


@pytest.mark.parametrize("ins,match", [
    ({"event": "trial_start"}, "needs scenario"),
    ({"event": "trial_start", "scenario": "foggy"}, "needs scenario"),
    ({"event": "trial_start", "scenario": "clean", "coupled": True}, "needs partner_scenario"),
    ({"event": "trial_start", "scenario": "clean", "partner_scenario": "noisy"}, "only with coupled"),
    ({"event": "trial_start", "sigma_v": -0.1}, "sigma_v must be an SD > 0"),
    ({"event": "trial_start", "scenario": "clean", "k_vc": 0}, "k_vc must be"),
    ({"event": "trial_start", "scenario": "clean", "speed": 2}, "does not take"),
    ({"event": "jump"}, "unknown event"),
    ({"scenario": "clean"}, "need an 'event'"),
    ({"cue": 3}, "a cue must be a string"),
    ("start", "must be a dict"),
])
def test_bad_instructions_are_refused_and_change_nothing(ins, match):
    part = WristParticipant(seed=1, scenarios=SCEN)
    part.reset(0.0, 0.0)
    part.instruct({"event": "trial_start", "scenario": "clean"})
    before = part.ground_truth()
    with pytest.raises(ValueError, match=match):
        part.instruct(ins)
    assert part.ground_truth() == before


def test_step_checks_its_period_and_the_target():
    part = WristParticipant(seed=1, scenarios=SCEN)
    with pytest.raises(RuntimeError, match="before reset"):
        part.step(0.0, 1e-3, 0.0, 0.0, 0.0, 0.0)
    part.reset(0.0, 0.0)
    with pytest.raises(ValueError, match="differs from the participant's control_period"):
        part.step(0.0, 2e-3, 0.0, 0.0, 0.0, 0.0)
    part.instruct({"event": "trial_start", "scenario": "clean"})
    with pytest.raises(ValueError, match="shows no target"):
        part.step(0.0, 1e-3, 0.0, 0.0, 0.0, None)
    with pytest.raises(ValueError, match="must divide the model period"):
        WristParticipant(control_period=3e-3, scenarios=SCEN)


def test_model_only_runs_are_deterministic_for_a_seed():
    a = simulate(WristParams(), 4, (0.03, 0.11), seed=7, label="CN", sigma_vc=0.012, duration=1.0)
    b = simulate(WristParams(), 4, (0.03, 0.11), seed=7, label="CN", sigma_vc=0.012, duration=1.0)
    c = simulate(WristParams(), 4, (0.03, 0.11), seed=8, label="CN", sigma_vc=0.012, duration=1.0)
    assert np.array_equal(a.theta_w[0], b.theta_w[0]) and np.array_equal(a.k_w[1], b.k_w[1])
    assert np.array_equal(a.t0, b.t0)
    assert not np.array_equal(a.theta_w[0], c.theta_w[0])


def test_participant_is_deterministic_for_a_seed():
    runs = []
    for seed in (5, 5, 6):
        part = WristParticipant(seed=seed, scenarios=SCEN)
        _, gts = _rig([part], [{"event": "trial_start", "scenario": "clean"}], 1.547, 0.5)
        runs.append([g[0]["k_w"] for g in gts])
    assert runs[0] == runs[1] and runs[0] != runs[2]


def test_every_interaction_function_runs_a_dyad():
    for model in ("1", "2a", "2b", "3"):
        res = chapter5_conditions(WristParams(interaction=model), 1, 0.03, 0.11, 0.012, n=3, duration=2.0,
                                  solo=False)
        assert set(res) == {"CC", "CN", "NC", "NN"}
        for cond in res.values():
            s = cond.summary(steady_from=1.0)
            assert np.isfinite(s["abs_error_deg"]) and s["k_w_max"] >= 2.0


def test_summary_of_a_short_trial_says_why_it_cannot():
    cond = chapter5_conditions(WristParams(), 1, 0.03, 0.11, 0.012, n=1, duration=0.5, solo=False)["CC"]
    with pytest.raises(ValueError, match="no samples after t = 10"):
        cond.summary()


def test_explicit_eq_5_5_plant_is_available():
    tr = simulate(WristParams(), 2, (0.05,), seed=1, duration=1.0, plant="eq5.5")
    assert np.all(np.isfinite(tr.theta_w[0]))
    with pytest.raises(ValueError, match="plant must be one of"):
        simulate(WristParams(), 2, (0.05,), seed=1, plant="rk4")


# ---- the polynomial fit (5.5.1) ------------------------------------------------------

def test_fit_maps_rmse_to_sigma_v_and_orders_the_scenarios():
    fit = compute_fit(n=12, duration=6.0, seed=3)
    c = np.array(fit["coefficients"])
    samples = fit["samples"]
    assert len(samples["sigma_v"]) == 12 and min(samples["sigma_v"]) >= 0 and max(samples["sigma_v"]) <= 0.14
    # a larger visual noise gives a larger solo RMSE, and the fit inverts that
    order = np.argsort(samples["sigma_v"])
    assert np.corrcoef(np.array(samples["sigma_v"])[order], np.array(samples["rmse"])[order])[0, 1] > 0.95
    assert fit["sigma_vc"] == pytest.approx(np.polynomial.polynomial.polyval(0.00763, c))
    assert fit["sigma_v"]["clean"] < fit["eta_int3_sign_change"] < fit["sigma_v"]["noisy"]


def test_stored_fit_is_consistent_and_loads():
    stored = json.loads(FIT_FILE.read_text())
    c = np.array(stored["coefficients"])
    assert stored["trials"] == 50 and stored["duration_s"] == 20.0
    assert stored["sigma_vc"] == pytest.approx(np.polynomial.polynomial.polyval(stored["inputs"]["sigma_vc"], c))
    for key in ("clean", "noisy"):
        assert stored["sigma_v"][key] == pytest.approx(
            np.polynomial.polynomial.polyval(stored["inputs"][key], c))
    # the stored samples are the solo trials the command ran: refit them
    refit = np.polynomial.polynomial.polyfit(stored["samples"]["rmse"], stored["samples"]["sigma_v"], 2)
    assert refit == pytest.approx(c, rel=1e-9)
    scen = load_scenarios()
    assert scen["clean"] < 0.0917 < scen["noisy"]
    # one stored trial re-simulated gives its stored RMSE (the fit is the model's, not typed in)
    i = 0
    again = simulate(WristParams(), 1, (stored["samples"]["sigma_v"][i],), stored["seed"], label=f"fit{i}")
    assert rmse(again.error[0])[0] == pytest.approx(stored["samples"]["rmse"][i], rel=1e-12)


def test_scenarios_on_the_wrong_side_are_refused(tmp_path):
    with pytest.raises(ValueError, match="need 0 < clean"):
        check_scenarios({"sigma_v": {"clean": 0.1, "noisy": 0.12}, "sigma_vc": 0.01,
                         "eta_int3_sign_change": 0.0917})
    bad = tmp_path / "fit.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="not a wrist fit"):
        load_scenarios(bad)


def test_wrist_fit_command_writes_its_file(tmp_path):
    out = tmp_path / "fit.json"
    res = CliRunner().invoke(main, ["model", "wrist-fit", "--out", str(out), "--seed", "4", "--trials", "8",
                                    "--duration", "5"])
    assert res.exit_code == 0, res.output
    printed = json.loads(res.output)
    stored = json.loads(out.read_text())
    assert printed["sigma_vc"] == stored["sigma_vc"] and stored["seed"] == 4 and stored["trials"] == 8
    assert load_scenarios(out)["noisy"] == stored["sigma_v"]["noisy"]
