"""The participant display (hicdev/display, docs/display.md): the headless frames as the thesis describes them.

Section 5.4.2: black background, grey dashed arc, blue line cursor at the wrist
angle, one red dot (clean) or a cloud of 8 red dots (eta_1 SD 0.015 m on the
screen, eta_2 SD 0.080 rad, eta_3 SD 0.070 rad/s; one dot replaced every
100 ms) for the target; the RMSE after a trial; the cue; the yellow EMG
calibration target. Checked on the pixels of the headless raster.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import ndimage

from hicdev.config import ConfigError, DisplayConfig, parse_rig
from hicdev.display import AxesDisplay, RecordOnlyRenderer, WristDisplay, trial_rmse
from hicdev.display import scene as sc
from hicdev.display.raster import to_px
from hicdev.models.wrist_participant import WristParticipant

CFG = DisplayConfig()
SMALL = DisplayConfig(pixels_per_m=1000.0, dot_radius_m=0.0025)  # 531 x 299 px: cheap frames for statistics


def pixels(display) -> np.ndarray:
    return np.asarray(display.renderer.image)


def mask(img: np.ndarray, color) -> np.ndarray:
    return np.all(img == np.array(color, dtype=np.uint8), axis=-1)


def blobs(img: np.ndarray, color) -> list[tuple[float, float]]:
    """Centroids (x, y in image coordinates, pixel centres at i + 0.5) of the regions of exactly ``color``."""
    labels, n = ndimage.label(mask(img, color))
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs]
    count = np.bincount(lab, minlength=n + 1)[1:]
    cx = np.bincount(lab, xs + 0.5, minlength=n + 1)[1:] / count
    cy = np.bincount(lab, ys + 0.5, minlength=n + 1)[1:] / count
    return list(zip(cx.tolist(), cy.tolist()))


def expected_px(cfg, radius, angle):
    return to_px(cfg, *sc.polar(cfg, radius, angle))


def test_clean_scenario_frame_is_black_grey_blue_and_one_red_dot():
    d = WristDisplay(CFG, seed=3)
    d.trial_start(0.0, "clean")
    rec = d.draw(0.5, angle=-0.12, target=0.21)
    img = pixels(d)
    packed = np.unique((img[..., 0].astype(np.int32) << 16) | (img[..., 1].astype(np.int32) << 8) | img[..., 2])
    colours = {(int(c) >> 16, (int(c) >> 8) & 255, int(c) & 255) for c in packed}
    assert colours == {sc.BLACK, sc.GREY, sc.BLUE, sc.RED}
    assert tuple(img[0, 0]) == sc.BLACK and mask(img, sc.BLACK).mean() > 0.95
    # one red dot, on the arc at the target angle
    red = blobs(img, sc.RED)
    assert len(red) == 1
    x, y = expected_px(CFG, CFG.arc_radius_m, 0.21)
    assert math.dist(red[0], (x, y)) < 1.5  # Pillow places a disc on whole pixels
    assert rec.dots == [list(sc.polar(CFG, CFG.arc_radius_m, 0.21))] and rec.dot_ids == []
    # the blue cursor: a radial line across the arc at the wrist angle
    ys, xs = np.nonzero(mask(img, sc.BLUE)) + np.array([[0.5], [0.5]])
    cx, cy = to_px(CFG, *sc.pivot(CFG))
    angles = np.arctan2(xs - cx, cy - ys)  # from vertical, positive to the right (image y down)
    assert np.allclose(angles, -0.12, atol=0.01)
    radii = np.hypot(xs - cx, cy - ys) / CFG.pixels_per_m
    assert radii.min() < CFG.arc_radius_m - 0.4 * CFG.cursor_length_m
    assert radii.max() > CFG.arc_radius_m + 0.4 * CFG.cursor_length_m
    assert rec.cursor_angle == -0.12 and rec.target_angle == 0.21


def test_arc_is_grey_dashed_and_on_the_radius():
    d = WristDisplay(CFG)
    d.trial_start(0.0, "clean")
    d.draw(0.0, angle=None, target=0.0)
    img = pixels(d)
    ys, xs = np.nonzero(mask(img, sc.GREY)) + np.array([[0.5], [0.5]])
    cx, cy = to_px(CFG, *sc.pivot(CFG))
    radii = np.hypot(xs - cx, cy - ys) / CFG.pixels_per_m
    assert np.allclose(radii, CFG.arc_radius_m, atol=3 / CFG.pixels_per_m)
    # dashed: walking along the arc, grey and black alternate (24 dashes)
    angles = np.linspace(-CFG.arc_span_rad, CFG.arc_span_rad, 2000)
    on = []
    for a in angles:
        x, y = expected_px(CFG, CFG.arc_radius_m, a)
        on.append(bool(mask(img[int(round(y)) - 1:int(round(y)) + 2, int(round(x)) - 1:int(round(x)) + 2],
                            sc.GREY).any()))
    runs = np.count_nonzero(np.diff(np.array(on, dtype=int)) == 1) + on[0]
    assert 20 <= runs <= 24


def test_noisy_scenario_draws_eight_red_dots_where_the_record_says():
    cfg = DisplayConfig(screen_size_m=(0.3, 0.2), pixels_per_m=3000.0, dot_radius_m=0.0015)  # small dots: few touch
    d = WristDisplay(cfg, seed=5)
    d.trial_start(0.0, "noisy")
    checked = 0
    for k in range(100):
        t = k * 0.013
        target = 0.3 * math.sin(t)
        rec = d.draw(t, angle=None, target=target)  # no cursor over the dots
        assert len(rec.dots) == 8 and len(set(rec.dot_ids)) == 8
        pts = [to_px(cfg, x, y) for x, y in rec.dots]
        apart = min(math.dist(a, b) for i, a in enumerate(pts) for b in pts[i + 1:])
        if apart < 2 * cfg.dot_radius_m * cfg.pixels_per_m + 3:
            continue  # two dots touch: one blob on the screen
        red = blobs(pixels(d), sc.RED)
        assert len(red) == 8
        for p in pts:
            assert min(math.dist(p, q) for q in red) < 1.5  # Pillow places a disc on whole pixels
        checked += 1
    assert checked >= 20  # frames with no two dots touching


def test_cloud_parameters_have_the_thesis_sds_over_many_frames():
    """eta_1, eta_2, eta_3 recovered from what was drawn: per dot, its screen radius and its angle to
    the target over its 800 ms life (a straight line in time: intercept at birth eta_2, slope eta_3).
    From the frame records, which the test above ties to the pixels."""
    d = WristDisplay(SMALL, seed=11, renderer=RecordOnlyRenderer())
    d.trial_start(0.0, "noisy")
    track: dict[int, list] = {}
    pivot = np.array(sc.pivot(SMALL))
    for k in range(4000):  # 100 s at 40 frames/s: about 1000 dots
        t = k * 0.025
        target = 0.3229 * math.sin(0.6464 * math.pi * t) * math.sin(0.3478 * math.pi * t)
        rec = d.draw(t, angle=0.0, target=target)
        for i, (x, y) in zip(rec.dot_ids, rec.dots):
            dx, dy = x - pivot[0], y - pivot[1]
            track.setdefault(i, []).append((t, math.hypot(dx, dy), math.atan2(dx, dy) - target))
    eta1, eta2, eta3 = [], [], []
    for i, obs in track.items():
        obs = np.array(obs)
        if i < SMALL.cloud_dots or len(obs) < 30:
            continue  # the trial's first dots were born before it; the last ones are cut off
        born = 0.1 * (i - SMALL.cloud_dots + 1)  # the k-th replacement is at t0 + k x 100 ms
        assert obs[0, 0] >= born - 1e-9 and obs[-1, 0] < born + 0.8
        assert np.ptp(obs[:, 1]) < 1e-9  # constant radius
        slope, intercept = np.polyfit(obs[:, 0] - born, obs[:, 2], 1)
        assert np.allclose(intercept + slope * (obs[:, 0] - born), obs[:, 2], atol=1e-9)  # straight line
        eta1.append(obs[0, 1] - SMALL.arc_radius_m)
        eta2.append(intercept)
        eta3.append(slope)
    n = len(eta1)
    assert n > 900
    for values, sd in ((eta1, 0.015), (eta2, 0.080), (eta3, 0.070)):
        values = np.array(values)
        assert abs(values.std(ddof=1) / sd - 1) < 0.08, (values.std(ddof=1), sd)
        assert abs(values.mean()) < 4 * sd / math.sqrt(n)


def test_one_dot_is_replaced_every_100_ms_and_each_lives_800_ms():
    d = WristDisplay(SMALL, seed=2, renderer=RecordOnlyRenderer())
    t0 = 1.234
    d.trial_start(t0, "noisy")
    seen: dict[int, list[float]] = {}
    previous = None
    for k in range(3000):  # 3 s at 1 kHz
        t = t0 + k * 1e-3
        ids = d.draw(t, angle=0.0, target=0.0).dot_ids
        for i in ids:
            seen.setdefault(i, []).append(t)
        if previous is not None:
            changed = set(ids) - set(previous)
            boundary = math.floor((t - t0) / 0.1 + 1e-9) != math.floor((t - 1e-3 - t0) / 0.1 + 1e-9)
            assert len(changed) == (1 if boundary else 0), (t, changed)
            if changed:
                assert set(previous) - set(ids) == {min(previous)}  # the oldest goes
        previous = ids
    lives = [ts[-1] - ts[0] for i, ts in seen.items() if 8 <= i < max(seen) - 8]
    assert lives and np.allclose(lives, 0.799, atol=1.5e-3)


def test_rmse_after_a_trial_and_cue_at_a_block_change():
    d = WristDisplay(CFG)
    d.trial_start(0.0, "clean")
    d.draw(0.0, angle=0.0, target=0.0)
    errors = np.radians([1.0, -2.0, 2.0])
    d.trial_end(20.0, trial_rmse(errors))
    d.cue(20.0, "The feedback changes")
    rec = d.draw(20.0, angle=0.0)
    assert rec.rmse_deg == pytest.approx(math.sqrt(3.0)) and rec.cue == "The feedback changes"
    assert rec.dots == [] and not mask(pixels(d), sc.RED).any()
    text_rows = np.nonzero(mask(pixels(d), sc.WHITE).any(axis=1))[0]
    assert len(text_rows) > 10 and text_rows.max() < pixels(d).shape[0] / 2  # text in the upper half
    d.trial_start(21.0, "noisy")
    rec = d.draw(21.0, angle=0.0, target=0.0)
    assert rec.rmse_deg is None and rec.cue is None and not mask(pixels(d), sc.WHITE).any()


def test_calibration_shows_a_yellow_target_dot_for_the_torque():
    d = WristDisplay(CFG)
    d.calibration(0.0, -3.0)  # an extension of 3 N m
    rec = d.draw(0.0, angle=None, torque=-1.0)
    yellow = blobs(pixels(d), sc.YELLOW)
    assert len(yellow) == 1 and not mask(pixels(d), sc.RED).any()
    assert math.dist(yellow[0], expected_px(CFG, CFG.arc_radius_m, -3.0 * CFG.torque_rad_per_nm)) < 1.5
    assert rec.torque_target == -3.0 and rec.cursor_angle == pytest.approx(-1.0 * CFG.torque_rad_per_nm)
    d.calibration(9.0, None)  # rest: no target
    d.draw(9.0, angle=None)
    assert not mask(pixels(d), sc.YELLOW).any()


def test_linear_axes_scene_box_cart_goals_reference():
    ws = ((-0.20, 0.20), (-0.20, 0.20))
    d = AxesDisplay(CFG, ws)
    d.show_goals([(0.0, 0.15, 0.01)])
    d.show_reference([(0.1 * math.cos(a), 0.1 * math.sin(a)) for a in np.linspace(0, math.pi, 40)])
    rec = d.draw(0.0, cart=(0.05, -0.10))
    img = pixels(d)
    s = CFG.workspace_scale * CFG.pixels_per_m
    cart = blobs(img, sc.BLUE)
    assert len(cart) == 1 and math.dist(cart[0], to_px(CFG, 0.05 * CFG.workspace_scale, -0.10 * CFG.workspace_scale)) < 1.5
    goal = blobs(img, sc.GREEN)
    assert len(goal) == 1 and math.dist(goal[0], to_px(CFG, 0.0, 0.15 * CFG.workspace_scale)) < 1.5
    assert mask(img, sc.GREEN).sum() == pytest.approx(math.pi * (0.01 * s) ** 2, rel=0.1)
    # the box: grey at its corners' pixels, nothing grey inside it
    for c in ((-0.2, -0.2), (0.2, -0.2), (0.2, 0.2), (-0.2, 0.2)):
        x, y = to_px(CFG, c[0] * CFG.workspace_scale, c[1] * CFG.workspace_scale)
        assert mask(img[round(y) - 2:round(y) + 3, round(x) - 2:round(x) + 3], sc.GREY).any()
    x0, y0 = to_px(CFG, -0.19 * CFG.workspace_scale, 0.19 * CFG.workspace_scale)
    x1, y1 = to_px(CFG, 0.19 * CFG.workspace_scale, -0.19 * CFG.workspace_scale)
    assert not mask(img[round(y0):round(y1), round(x0):round(x1)], sc.GREY).any()
    ys, xs = np.nonzero(mask(img, sc.TEAL)) + np.array([[0.5], [0.5]])
    assert len(xs) > 100
    assert np.allclose(np.hypot(*((np.array([xs, ys]).T - to_px(CFG, 0, 0)).T)) / s, 0.1, atol=4 / s)
    assert rec.cart == [0.05, -0.10] and rec.mode == "axes"


def test_frames_are_paced_measured_and_recordable():
    records = []
    d = WristDisplay(SMALL, on_frame=records.append)
    d.trial_start(0.0, "noisy")
    for k in range(1000):  # the rig's 1 kHz loop for 1 s
        d.update(k * 1e-3, angle=0.0, target=0.0)
    assert len(records) == 60
    assert all(r.frame_time_s > 0 for r in records)
    assert records[0].frame_interval_s is None and all(r.frame_interval_s > 0 for r in records[1:])
    assert np.allclose(np.diff([r.t for r in records]), 1 / 60, atol=1e-3)
    line = json.dumps(records[5].to_json())
    assert json.loads(line)["dot_ids"] == records[5].dot_ids


def test_emulated_participant_hears_its_scenario_and_events_not_the_cloud():
    part = WristParticipant(seed=1)
    part.reset(0.0, 0.0)
    d = WristDisplay(CFG, participant=part)
    d.trial_start(0.0, "noisy", coupled=True, partner_scenario="clean")
    truth = part.ground_truth()
    assert truth["trial"] is True and truth["coupled"] is True and truth["sigma_v"] == pytest.approx(part.scenarios["noisy"])
    assert truth["sigma_h"] > 0
    d.trial_end(20.0, 0.01)
    assert part.ground_truth()["trial"] is False
    d.cue(20.0, "change")
    assert part.ground_truth()["cue"] == "change"


def test_bad_calls_are_refused_with_one_line():
    d = WristDisplay(CFG)
    with pytest.raises(ValueError, match="scenario must be one of"):
        d.trial_start(0.0, "foggy")
    with pytest.raises(ValueError, match="partner_scenario"):
        d.trial_start(0.0, "clean", coupled=True)
    d.trial_start(0.0, "clean")
    with pytest.raises(ValueError, match="needs the target"):
        d.draw(0.0, angle=0.0)
    with pytest.raises(ValueError, match="rmse_rad"):
        d.trial_end(1.0, float("nan"))


def test_display_table_in_a_rig_file():
    text = open("rigs/linear-axes.toml").read()
    rig = parse_rig(text + "\n[display]\nscreen_size_m = [0.6, 0.34]\npixels_per_m = 3200\nscreens = [1]\n")
    assert rig.display.screen_size_m == (0.6, 0.34) and rig.display.screens == (1,)
    with pytest.raises(ConfigError, match=r"display.arc_radius_m"):
        parse_rig(text + "\n[display]\narc_radius_m = -1\n")
    with pytest.raises(ConfigError, match="do not fit"):
        parse_rig(text + "\n[display]\narc_radius_m = 0.5\n")
    with pytest.raises(ConfigError, match="did you mean"):
        parse_rig(text + "\n[display]\npixel_per_m = 3000\n")


def test_the_window_renderer_draws_the_same_frame_in_gl():
    """The lab path (pyglet, OpenGL) on an off-screen EGL context: the same scene, the same places."""
    pytest.importorskip("pyglet", reason="the display extra (pyglet) is in the test extra; install hicdev[test]")
    from hicdev.display.window import WindowRenderer

    try:
        renderer = WindowRenderer(SMALL, headless=True)
    except Exception as exc:  # no EGL on this machine: say so rather than pass
        pytest.skip(f"no headless OpenGL (EGL) context here: {exc}")
    try:
        d = WristDisplay(SMALL, seed=3, renderer=renderer)
        d.trial_start(0.0, "clean")
        d.draw(0.5, angle=-0.12, target=0.21)
        gl = renderer.pixels()
        raster = WristDisplay(SMALL, seed=3)
        raster.trial_start(0.0, "clean")
        raster.draw(0.5, angle=-0.12, target=0.21)
        assert gl.shape == pixels(raster).shape
        red = blobs(gl, sc.RED)
        assert len(red) == 1 and math.dist(red[0], expected_px(SMALL, SMALL.arc_radius_m, 0.21)) < 1.5
        assert tuple(gl[0, 0]) == sc.BLACK and mask(gl, sc.BLACK).mean() > 0.95
        ys, xs = np.nonzero(mask(gl, sc.BLUE))
        cx, cy = to_px(SMALL, *sc.pivot(SMALL))
        assert len(xs) > 10 and np.allclose(np.arctan2(xs + 0.5 - cx, cy - ys - 0.5), -0.12, atol=0.05)
        # the arc: grey to the framebuffer's depth (Mesa's may be 16 bit: 128 -> 132, 130) on its radius
        ys, xs = np.nonzero(np.all(np.abs(gl.astype(int) - np.array(sc.GREY)) <= 6, axis=-1))
        assert len(xs) > 0.5 * mask(pixels(raster), sc.GREY).sum()
        assert np.allclose(np.hypot(xs + 0.5 - cx, cy - ys - 0.5) / SMALL.pixels_per_m, SMALL.arc_radius_m,
                           atol=3 / SMALL.pixels_per_m)
    finally:
        renderer.close()


def test_display_show_writes_headless_frames_with_the_rig_files_geometry(tmp_path):
    from click.testing import CliRunner

    from hicdev.cli import main

    rig = tmp_path / "wrist.toml"
    rig.write_text("[rig]\nname = 'any rig kind'\n\n[display]\nscreen_size_m = [0.4, 0.25]\npixels_per_m = 1000\n"
                   "frame_rate_hz = 20\n")
    out = tmp_path / "frames"
    result = CliRunner().invoke(main, ["display", "show", "--rig", str(rig), "--scene", "wrist-noisy",
                                       "--seconds", "1", "--png", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames"] == 20 and summary["frame_time_ms"]["median"] > 0
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 2
    from PIL import Image

    img = np.asarray(Image.open(pngs[0]).convert("RGB"))
    assert img.shape == (250, 400, 3) and mask(img, sc.RED).any() and mask(img, sc.BLUE).any()
    rig.write_text("[display]\ncloud_dots = 0\n")
    result = CliRunner().invoke(main, ["display", "show", "--rig", str(rig), "--png", str(out)])
    assert result.exit_code == 1 and "display: cloud_dots" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_record_only_frames_carry_the_same_contents():
    a, b = WristDisplay(SMALL, seed=9), WristDisplay(SMALL, seed=9, renderer=RecordOnlyRenderer())
    for d in (a, b):
        d.trial_start(0.0, "noisy")
    for k in range(30):
        ra, rb = a.draw(k / 60, 0.1, 0.2), b.draw(k / 60, 0.1, 0.2)
        assert ra.dots == rb.dots and ra.dot_ids == rb.dot_ids and ra.cursor_angle == rb.cursor_angle
