"""Protocol files: the thesis protocols load; invalid files are refused naming file, field and reason."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hicdev.config import ConfigError, load_rig
from hicdev.experiment.schema import (THESIS_ANGLES_DEG, check_against_rig, handle_origin, load_protocol,
                                      parse_protocol)

ROOT = Path(__file__).resolve().parents[1]
STATIC = ROOT / "protocols" / "static_posture.toml"
DYNAMIC = ROOT / "protocols" / "dynamic_reaching.toml"
RIG = ROOT / "rigs" / "linear-axes.toml"


def edited(path: Path, pattern: str, replacement: str) -> str:
    text = path.read_text()
    new, n = re.subn(pattern, replacement, text, count=1, flags=re.M)
    assert n == 1, f"pattern {pattern!r} not in {path.name}"
    return new


def refusal(text: str, source: str = "protocols/bad.toml", rig=None) -> str:
    with pytest.raises(ConfigError) as info:
        proto = parse_protocol(text, source)
        check_against_rig(proto, rig or load_rig(RIG))
    return str(info.value)


def test_thesis_protocols_load_and_fit_the_default_rig():
    rig = load_rig(RIG)
    static, dynamic = load_protocol(STATIC), load_protocol(DYNAMIC)
    for proto in (static, dynamic):
        check_against_rig(proto, rig)
        assert tuple(proto.perturbation.angles_deg) == THESIS_ANGLES_DEG
        assert handle_origin(proto, rig) == (0.0, 0.45)
    assert static.task.kind == "static" and len(static.task.positions) == 5
    assert static.task.wait == (1.0, 3.0) and static.perturbation.amplitude == 0.008
    assert (static.perturbation.T_rho1, static.perturbation.T_pert) == (0.160, 0.400)
    assert dynamic.task.kind == "dynamic" and dynamic.task.trials == 180
    assert dynamic.task.start == (0.0, 0.30) and dynamic.task.goal == (0.0, 0.55)
    p = dynamic.perturbation
    assert (p.amplitude, p.T_rho1, p.T_pert, p.onset_x2, p.repetitions) == (40.0, 0.070, 0.175, 0.40, 3)
    assert static.source == str(STATIC) and static.text == STATIC.read_text()


def test_unknown_key_is_refused():
    msg = refusal(edited(DYNAMIC, r"^goal_speed = .*$", "goal_speed = 0.05\ngoal_colour = 'red'"))
    assert msg.startswith("protocols/bad.toml: task.goal_colour: ")
    assert "Extra inputs are not permitted" in msg


def test_unknown_table_is_refused():
    msg = refusal(STATIC.read_text() + "\n[display]\nfps = 60\n")
    assert "protocols/bad.toml: display: Extra inputs are not permitted" in msg


def test_negative_duration_is_refused():
    msg = refusal(edited(DYNAMIC, r"^movement_duration = .*$", "movement_duration = -2.0"))
    assert "protocols/bad.toml: task.movement_duration: Input should be greater than 0" in msg
    msg = refusal(edited(STATIC, r"^T_rho1 = .*$", "T_rho1 = -0.16"))
    assert "protocols/bad.toml: perturbation.T_rho1: Input should be greater than 0" in msg
    msg = refusal(edited(STATIC, r"^wait = .*$", "wait = [-1.0, 3.0]"))
    assert "protocols/bad.toml: task.wait: the range must be [low, high] with 0 <= low <= high" in msg


def test_force_above_the_rigs_limit_is_refused():
    msg = refusal(edited(DYNAMIC, r"^amplitude = .*$", "amplitude = 200.0"))
    assert msg == ("protocols/bad.toml: perturbation.amplitude: 200.0 N exceeds the rig's limits.max_force "
                   f"150.0 N ({RIG})")
    # the same file is fine on a rig with a higher limit
    rig = load_rig(RIG)
    strong = rig.model_copy(update={"limits": rig.limits.model_copy(update={"max_force": 250.0})})
    check_against_rig(parse_protocol(edited(DYNAMIC, r"^amplitude = .*$", "amplitude = 200.0"), "x"), strong)


def test_empty_angle_set_is_refused():
    text = re.sub(r"^angles_deg = \[[^\]]*\]", "angles_deg = []", STATIC.read_text(), count=1, flags=re.M)
    msg = refusal(text)
    assert "protocols/bad.toml: perturbation.angles_deg: the angle set is empty" in msg


def test_cross_field_checks_name_their_field():
    # 3 blocks x 20 perturbed trials but 20 angles x 2 repetitions
    msg = refusal(edited(DYNAMIC, r"^repetitions = .*$", "repetitions = 2"))
    assert msg.startswith("protocols/bad.toml: task.perturbed_per_block: 3 blocks x 20 perturbed trials = 60")
    msg = refusal(edited(DYNAMIC, r"^onset_x2 = .*$", "onset_x2 = 0.60"))
    assert "perturbation.onset_x2: 0.6 m is not between start x2 0.3 m and goal x2 0.55 m" in msg
    msg = refusal(edited(DYNAMIC, r'^kind = "force"$', 'kind = "position"\namplitude_m = 1'))
    assert "perturbation" in msg


def test_positions_outside_the_workspace_are_refused():
    msg = refusal(edited(DYNAMIC, r"^goal = .*$", "goal = [0.0, 0.70]"))
    assert msg.startswith("protocols/bad.toml: task.goal: x2 = 0.7 m (arm) is +0.250 m on the rig")
    assert "limits.workspace [-0.2, 0.2]" in msg


def test_not_toml_and_missing_file():
    with pytest.raises(ConfigError, match=r"^protocols/bad.toml: not valid TOML"):
        parse_protocol("[protocol\nname=", "protocols/bad.toml")
    with pytest.raises(ConfigError, match=r"nope.toml: cannot read protocol file"):
        load_protocol(ROOT / "nope.toml")
