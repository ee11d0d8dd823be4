"""Thermal calibration: the bias(T) fit against the simulator's truth, the profile sections, and
their use in ``benchtool apply`` and ``benchtool thermal``.

The sweeps run at 10.24 Hz (the simulator keeps the datasheet's noise density at any rate, so a
block mean is as noisy as at 819.2 Hz); the bench (bench/bench_thermal.py) runs them at 819.2 Hz."""

from __future__ import annotations

import copy
import hashlib

import numpy as np
import pytest

from benchtool import BenchtoolError, thermal
from benchtool import profiles as pr
from benchtool.cli import main
from benchtool.fit import thermal as fth
from benchtool.sources.simulated import SimulatedADIS16405, simulate_session, write_simulated
from benchtool.sources.thermal_sessions import simulate_soak, simulate_sweep

FS = 10.24


def _truth(unit: SimulatedADIS16405, T, batch):
    f = batch.accel_g[: len(batch) // 10].mean(axis=0)  # the sweep's orientation: its G f is a constant
    return unit.errors.gyro_bias_dps + unit.thermal.curve_dps(T) + unit.errors.gyro_g_sensitivity_dps_per_g @ f


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fitted_bias_of_temperature_against_the_truth(seed):
    """Warm-ups from 5, 15 and 25 °C to 34 °C and a heater sweep to 45 °C: the truth inside the
    3σ band at >= 95 % of the temperatures in range, RMS error below the 0.007 °/s bias stability."""
    unit = SimulatedADIS16405(seed)
    for start, legs in ((5.0, [34.0]), (15.0, [34.0]), (25.0, [34.0]), (25.0, [45.0])):
        b = simulate_sweep(seed, start, legs, nominal_rate_hz=FS, session=50 + seed).decode().batch
        m = fth.fit_batch(b)
        assert m.t_min_c == pytest.approx(start, abs=0.3) and m.t_max_c == pytest.approx(legs[-1], abs=0.3)
        T = np.linspace(m.t_min_c, m.t_max_c, 100)
        err = m.bias(T) - _truth(unit, T, b)
        inside = (np.abs(err) <= 3 * m.sigma(T)).mean(axis=0)
        rms = np.sqrt((err ** 2).mean(axis=0))
        assert np.all(inside >= 0.95), (start, legs, inside)
        assert np.all(rms < 0.007), (start, legs, rms)
        assert 1 <= m.order <= 3 and m.order_reason
        # the band of the shape the correction uses (relative to 34 °C) is no blanket: 1σ within 3x
        # the bias stability (the absolute band also holds the wander's unknown level over the sweep)
        assert np.all(m.sigma_delta(T, 34.0).mean(axis=0) < 0.021)
        assert (m.span_c < fth.MIN_SPAN_C) == any("span" in w for w in m.warnings)


def test_the_fast_session_warm_up_gives_a_warned_short_model():
    """The guided session's own warm-up (ambient -> 34 °C, tau 25 s, 2 minutes) spans < 10 °C:
    a model with a warning, its order capped, the lagging reading accounted for."""
    ses = simulate_session(4, warmup_s=240.0, static_s=10.0, attitude_s=0.0, tracks=0, final_s=0.0,
                           nominal_rate_hz=51.2)
    b = ses.decode().batch
    m = fth.fit_batch(b)
    assert m.span_c < fth.MIN_SPAN_C and any("span" in w and "10 °C" in w for w in m.warnings)
    assert m.order <= 2
    unit = SimulatedADIS16405(4)
    T = np.linspace(m.t_min_c, m.t_max_c, 50)
    err = m.bias(T) - _truth(unit, T, b)
    assert np.all((np.abs(err) <= 3 * m.sigma(T)).mean(axis=0) >= 0.9)


def test_never_extrapolated():
    b = simulate_sweep(2, 20.0, [34.0], nominal_rate_hz=FS).decode().batch
    m = fth.fit_batch(b)
    lo, hi = m.bias([m.t_min_c]), m.bias([m.t_max_c])
    assert np.array_equal(m.bias([-10.0]), lo) and np.array_equal(m.bias([80.0]), hi)
    _, n = m.clamp([-10.0, 25.0, 80.0, np.nan])
    assert n == 2


def test_no_temperature_or_no_span_is_a_clear_error():
    b = simulate_soak(1, 34.0, sit_s=60.0, tracks=0, nominal_rate_hz=FS).decode().batch
    with pytest.raises(BenchtoolError, match="span only"):
        fth.fit_batch(b)


# --- profile sections ---------------------------------------------------------------------------

def _profile(serial="SIM-00007", temp=34.0):
    return {
        "device": {"model": "ADIS16405", "serial": serial},
        "conditions": {"temperature_c": temp},
        "gyro": {"bias_dps": [0.1, -0.2, 0.05], "bias_sigma_dps": [0.002] * 3, "scale": [0.001, -0.002, 0.0],
                 "scale_sigma": [1e-4] * 3, "cross": [[0.0, 1e-4, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                 "cross_sigma": [[1e-4] * 3] * 3},
        "fit": {"method": "3d", "tracks_used": 3, "residual_before_deg": 1.0, "residual_after_deg": 0.1},
        "capture": {"sha256": hashlib.sha256(b"t").hexdigest()},
    }


def _section():
    return {"reference_temp_c": 34.0, "t_min_c": 15.0, "t_max_c": 45.0, "order": 2,
            "coeffs_dps": [[0.0, 0.01, 1e-4], [0.0, -0.005, 0.0], [0.0, 0.002, -5e-5]],
            "cov": [(np.eye(3) * 1e-8).tolist()] * 3, "order_reason": "test"}


def test_section_round_trip_and_correction(tmp_path):
    p = _profile()
    p["gyro"]["thermal"] = _section()
    path = pr.save_profile(tmp_path, p)
    back = pr.load_profile(tmp_path, "SIM-00007")
    assert back["gyro"]["thermal"]["coeffs_dps"] == _section()["coeffs_dps"] and path.exists()
    T = np.array([20.0, 34.0, 40.0, 60.0])
    w = np.zeros((4, 3))
    got = pr.correct_rates(back, w, temp_c=T)
    K = pr.sensitivity_matrix(back)
    Tc = np.clip(T, 15.0, 45.0) - 34.0
    delta = np.column_stack([0.01 * Tc + 1e-4 * Tc ** 2, -0.005 * Tc, 0.002 * Tc - 5e-5 * Tc ** 2])
    want = (w - np.asarray(back["gyro"]["bias_dps"]) - delta) @ np.linalg.inv(K).T
    np.testing.assert_allclose(got, want, atol=1e-12)
    # without temperatures (or without a model) the plain 34 °C correction
    np.testing.assert_allclose(pr.correct_rates(back, w), (w - back["gyro"]["bias_dps"]) @ np.linalg.inv(K).T)
    assert "outside" in thermal.range_warning(back, T)
    assert "gyro thermal" in pr.format_profile(back)


@pytest.mark.parametrize("change, match", [
    (lambda s: s.update(order=4), "order must be 1, 2 or 3"),
    (lambda s: s.update(t_max_c=10.0), "t_max_c must be above"),
    (lambda s: s.update(coeffs_dps=[[0.0, 0.01]] * 3), "shape"),
    (lambda s: s.pop("cov"), "missing gyro.thermal.cov"),
    (lambda s: s.update(cov=[(-np.eye(3)).tolist()] * 3), "positive semi-definite"),
    (lambda s: s.update(coeffs_dps=[[0.0, 1.0, 0.0]] * 3), "more than 10"),
    (lambda s: s.update(t_min_c=float("nan")), "finite"),
])
def test_bad_sections_are_refused(tmp_path, change, match):
    p = _profile()
    s = copy.deepcopy(_section())
    change(s)
    p["gyro"]["thermal"] = s
    with pytest.raises(BenchtoolError, match=match):
        pr.save_profile(tmp_path, p)
    assert not (tmp_path / "SIM-00007").exists()


def test_a_model_needs_the_bias_temperature(tmp_path):
    p = _profile(temp=float("nan"))
    p["gyro"]["thermal"] = _section()
    with pytest.raises(BenchtoolError, match="conditions.temperature_c"):
        pr.save_profile(tmp_path, p)


# --- the command line ---------------------------------------------------------------------------

def test_cli_thermal_then_apply_follows_temperature(tmp_path, capsys):
    seed = 7
    sweep = simulate_sweep(seed, 18.0, [34.0], nominal_rate_hz=FS, session=70)
    write_simulated(sweep, tmp_path / "sweep.bin", seed)
    pdir = tmp_path / "profiles"
    # no profile yet: refused in one line, nothing written
    assert main(["thermal", str(tmp_path / "sweep.bin"), "--profiles", str(pdir)]) == 2
    assert "calibrate the unit first" in capsys.readouterr().err
    pr.save_profile(pdir, _profile(f"SIM-{seed:05d}"))
    assert main(["thermal", str(tmp_path / "sweep.bin"), "--profiles", str(pdir)]) == 0
    out = capsys.readouterr().out
    assert "gyro thermal model: order" in out and "thermal fit took" in out and "profile written" in out
    prof = pr.load_profile(pdir, f"SIM-{seed:05d}")
    m = thermal.model(prof)
    assert m is not None and m.t_min_c == pytest.approx(18.0, abs=0.3)
    assert len(pr.history(pdir, f"SIM-{seed:05d}")) == 2
    # held-out data at 12 °C: below the fitted range -> clamped, with a warning
    soak = simulate_soak(seed, 12.0, sit_s=20.0, tracks=1, nominal_rate_hz=FS, session=71)
    write_simulated(soak, tmp_path / "soak.bin", seed)
    assert main(["apply", str(tmp_path / "soak.bin"), "--profile", f"SIM-{seed:05d}", "--profiles", str(pdir),
                 "--out", str(tmp_path / "rates.csv")]) == 0
    err = capsys.readouterr().err
    assert "outside the gyro thermal model's fitted range" in err and "clamped" in err
    rows = np.loadtxt(tmp_path / "rates.csv", delimiter=",", skiprows=1)
    want = pr.correct_rates(prof, rows[:, 5:8], temp_c=rows[:, 14])
    np.testing.assert_allclose(rows[:, 2:5], want, atol=1e-6)
    d = m.delta(np.array([m.t_min_c]), 34.0)
    plain = pr.correct_rates({**prof, "gyro": {k: v for k, v in prof["gyro"].items() if k != "thermal"}}, rows[:, 5:8])
    np.testing.assert_allclose(plain - rows[:, 2:5], np.broadcast_to(d @ np.linalg.inv(pr.sensitivity_matrix(prof)).T,
                                                                     plain.shape), atol=2e-6)


def test_thermal_procedure_loads_and_drives_the_simulated_sweep():
    from pathlib import Path

    from benchtool.procedure.definition import load_procedure
    from benchtool.sources.thermal_sessions import sweep_plan

    path = Path(__file__).parent.parent / "procedures" / "adis16405-thermal.toml"
    p = load_procedure(path)
    th = p.extra["thermal"]
    assert p.warmup.target_temp_c == th["setpoints_c"][-1] and p.warmup.timeout_s >= 3600
    plan, heater = sweep_plan(th["start_c"], th["setpoints_c"], ramp_c_per_min=th["ramp_c_per_min"],
                              plateau_s=th["plateau_s"])
    ramp = sum(s["duration_s"] for s in plan if s["kind"] == "ramp")
    assert ramp == pytest.approx((34.0 - 5.0) / 0.5 * 60.0) and heater.points[-1][1] == 34.0


def test_replay_carries_a_wider_thermal_model_over(tmp_path):
    """A later session of the unit whose warm-up spans less than its earlier sweep keeps the sweep's
    model (anchored on the new bias); a capture with a wider span of its own replaces it."""
    from benchtool.thermal import for_profile

    wide = fth.fit_batch(simulate_sweep(3, 15.0, [34.0], nominal_rate_hz=FS, session=90).decode().batch)
    prev = _profile("SIM-00003")
    prev["gyro"]["thermal"] = wide.to_section()
    prev["created"] = "2026-12-01T00:00:00Z"
    short = simulate_sweep(3, 28.0, [34.0], nominal_rate_hz=FS, session=91).decode().batch
    new, notes = for_profile(_profile("SIM-00003", temp=30.0), short, None, prev)
    assert new["gyro"]["thermal"] == prev["gyro"]["thermal"] and "carried over" in notes[-1]
    new2, notes2 = for_profile(_profile("SIM-00003"), short, None, None)
    assert new2["gyro"]["thermal"]["t_min_c"] == pytest.approx(28.0, abs=0.3) and "from this capture" in notes2[0]


def test_warm_up_panel_data_grow_with_the_temperature():
    """The engine's slow decimator keeps each bin's mean rate against its temperature: the guided
    session's live bias-vs-temperature plot during the warm-up (mean, not the plot's peak rate)."""
    from benchtool.procedure.engine import _Decimator

    d = _Decimator(0.5, 2400)
    fs = 100.0
    t = np.arange(6000) / fs
    T = 25.0 + 0.1 * t
    g = np.column_stack([0.01 * (T - 34.0), np.zeros_like(t), np.full_like(t, 0.2)])
    g[::7, 1] += 5.0  # a spike the peak series keeps, the mean hardly
    for i in range(0, 6000, 333):
        d.feed(t[i:i + 333], g[i:i + 333], T[i:i + 333], fs)
    s = d.series_bias_temp()
    assert len(s) == 120 and np.all(np.diff(s.t_s) > 0)
    np.testing.assert_allclose(s.values[:, 0], 0.01 * (s.t_s - 34.0), atol=1e-9)
    assert np.all(np.abs(s.values[:, 1] - 5.0 / 7) < 0.1) and np.allclose(s.values[:, 2], 0.2)


def test_accel_thermal_without_an_accel_calibration_is_saved_and_applied(tmp_path, capsys):
    """[accel.thermal] joins a profile that has no [accel] calibration (an [accel] table holding
    the model alone), and apply corrects the accelerometer's bias at each sample's temperature."""
    seed = 7
    prof = _profile(f"SIM-{seed:05d}")
    prof.pop("accel", None)
    am = thermal.ThermalModel.from_section(
        {"reference_temp_c": 34.0, "t_min_c": 10.0, "t_max_c": 40.0, "order": 1,
         "coeffs_g": [[0.0, 1e-4], [0.0, -5e-5], [0.0, 2e-5]], "cov": [(np.eye(2) * 1e-12).tolist()] * 3}, "accel")
    p2 = thermal.attach(prof, None, am)
    pdir = tmp_path / "profiles"
    pr.save_profile(pdir, {k: v for k, v in p2.items() if k != "created"})
    back = pr.load_profile(pdir, f"SIM-{seed:05d}")
    assert set(back["accel"]) == {"thermal"} and "accel thermal" in pr.format_profile(back)
    soak = simulate_soak(seed, 20.0, sit_s=20.0, tracks=0, nominal_rate_hz=FS, session=72)
    write_simulated(soak, tmp_path / "soak.bin", seed)
    assert main(["apply", str(tmp_path / "soak.bin"), "--profile", f"SIM-{seed:05d}", "--profiles", str(pdir),
                 "--out", str(tmp_path / "rates.csv")]) == 0
    assert "accelerometer bias corrected with the unit's thermal model" in capsys.readouterr().out
    rows = np.loadtxt(tmp_path / "rates.csv", delimiter=",", skiprows=1)
    want = rows[:, 8:11] - (np.clip(rows[:, 14], 10.0, 40.0) - 34.0)[:, None] * np.array([1e-4, -5e-5, 2e-5])
    np.testing.assert_allclose(rows[:, 15:18], want, atol=2e-6)
    assert np.abs(rows[:, 15:18] - rows[:, 8:11]).max() > 1e-3  # 14 °C from the anchor: a visible change


def test_the_correction_uses_the_fitted_lag():
    """With ``lag_s`` the bias is taken at the die's temperature, reading + lag dT/dt (warming at
    0.6 °C/min with an 8 s lag: 0.08 °C ahead of the reading); at rest the reading itself."""
    t = np.arange(0.0, 600.0, 0.1)
    T_read = 20.0 + 0.01 * t
    np.testing.assert_allclose(thermal.die_temp_c(T_read, t, 8.0)[100:-100], T_read[100:-100] + 0.08, atol=1e-9)
    np.testing.assert_allclose(thermal.die_temp_c(np.full_like(t, 25.0), t, 8.0), 25.0, atol=1e-12)
    p = _profile()
    sec = _section()
    sec["lag_s"] = 8.0
    p["gyro"]["thermal"] = sec
    w = np.zeros((len(t), 3))
    with_lag = pr.correct_rates(p, w, temp_c=T_read, t_s=t)
    at_die = pr.correct_rates(p, w, temp_c=T_read + 0.08)
    np.testing.assert_allclose(with_lag[100:-100], at_die[100:-100], atol=1e-9)
    assert np.abs(with_lag - pr.correct_rates(p, w, temp_c=T_read)).max() > 5e-4  # 0.08 °C x 0.01 °/s/°C


def test_the_reports_bias_temperature_figure_draws_the_model_replay_saves(tmp_path):
    """A session's report fits bias(T) from the same still steps as replay's profile (the warm-up,
    static and rests), not from the whole capture: its figure is the saved model."""
    from benchtool import report_thermal, thermal
    from benchtool.capture import open_capture, steps_from_events
    from benchtool.replay import usable_steps

    ses = simulate_session(4, warmup_s=240.0, static_s=10.0, nominal_rate_hz=51.2)
    write_simulated(ses, tmp_path / "cap", 4)
    cap = open_capture(tmp_path / "cap")
    dc = cap.decoded
    steps = usable_steps(steps_from_events(cap.events), dc.stats.frames, cap.warnings)
    saved, _, _ = thermal.fit_own(dc.batch, steps)
    drawn, why = report_thermal.fit_for_report(dc.batch, steps)
    assert saved is not None and drawn is not None, why
    bias_part = lambda m: {k: v for k, v in m.to_section().items() if not k.startswith("scale")}  # noqa: E731
    assert bias_part(drawn) == bias_part(saved)  # the saved one also carries its scale(T) note
    whole = fth.fit_batch(dc.batch, steps=steps)  # every step's still blocks, the tracks' ends too
    assert bias_part(whole) != bias_part(saved)
