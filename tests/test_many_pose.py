"""The general fit on many-pose sessions (dozens of short rests, as imu_tk's users record).

On the simulated ADIS16405 at 819.2 Hz with known truth (several seeds, with and without the
magnetometer): the 12 gyro parameters within 3 sigma of the reported sigma, the sigmas of unit
spread; the accelerometer (bias, scale, symmetric misalignment), the magnetometer (hard/soft iron,
its rotation into the accelerometer frame) within 3 sigma; fewer accelerometer parameters with
fewer poses; the g-sensitivity where excited; any sample rate (100 Hz to 2 kHz) without retuning;
gravity-only notes naming the prior-dominated parameters; the real imu_tk recording (if present).

The truth of the gyro's scale and cross-coupling is expressed in the calibrated accelerometer's
frame, the frame the fit sees: the accelerometer's symmetric calibration leaves it rotated by the
rotation ``U`` of the polar decomposition of its true matrix ``M = P U`` (the antisymmetric part of
its misalignment, which no static test can observe), so the gyro's ``K`` appears as ``K U^T``.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from benchtool import so3
from benchtool import segment, sensors
from benchtool.batch import SampleBatch
from benchtool.fit import threed
from benchtool.fit.common import CROSS_IDX, FitData
from benchtool.protocol import decode_bytes
from benchtool.replay import analyse

sim = pytest.importorskip("benchtool.sources.simulated")
SEEDS = (1, 2, 3)


def polar(M: np.ndarray):
    """(P symmetric, U rotation) with M = P U."""
    w, V = np.linalg.eigh(M @ M.T)
    P = V @ np.diag(np.sqrt(w)) @ V.T
    return P, np.linalg.solve(P, M)


def gyro_truth_theta(e) -> np.ndarray:
    """The 12 parameters of the simulated unit in the calibrated accelerometer's frame."""
    _, U = polar(e.accel_matrix)
    K = e.gyro_matrix @ U.T
    return np.concatenate([e.gyro_bias_dps, np.diag(K) - 1, [K[i, j] for i, j in CROSS_IDX]])


def without_mag(b):
    return SampleBatch.from_physical(b.t_s, b.gyro_dps, b.accel_g, None, b.temp_c)


def _run(seed: int, mag: bool, **fit_kw):
    ses = sim.simulate_many_pose(seed)
    b = decode_bytes(ses.data).batch
    if not mag:
        b = without_mag(b)
    data = FitData.from_batch(b, segment.from_steps(b, ses.steps))
    res = threed.fit(data, **fit_kw)
    z = (res.theta - gyro_truth_theta(ses.truth.errors)) / np.sqrt(np.diag(res.covariance))
    return {"ses": ses, "data": data, "res": res, "z": z}


@pytest.fixture(scope="module")
def runs():
    return {(s, m): _run(s, m) for s in SEEDS for m in (True, False)}


@pytest.mark.parametrize("mag", [True, False], ids=["magnetometer", "gravity-only"])
def test_gyro_parameters_within_three_sigma(runs, mag):
    Z = np.array([runs[(s, mag)]["z"] for s in SEEDS])
    # 36 values of unit spread: at most one beyond 3 sigma (0.3 % each), none beyond 4
    assert np.sum(np.abs(Z) >= 3.0) <= 1 and np.all(np.abs(Z) < 4.0), np.round(Z, 2)
    rms = float(np.sqrt(np.mean(Z ** 2)))
    assert 0.4 < rms < 1.6, rms
    for s in SEEDS:
        r = runs[(s, mag)]
        res, data = r["res"], r["data"]
        assert res.tracks_used == 30 and data.n_poses == 31
        assert data.accel_cal is not None and data.accel_cal.level == "full"
        # many poses determine the cross-coupling: no longer set by the datasheet prior
        assert not any("not determined" in n for n in res.notes), res.notes
        assert np.all(res.cross_sigma[~np.eye(3, dtype=bool)] < 4e-4) and np.all(res.scale_sigma < 4e-4)
        assert all(t.gravity_only for t in res.tracks) != mag
        assert 0.5 < res.reduced_chi2 < 1.5


def test_reference_calibration_within_three_sigma(runs):
    for s in SEEDS:
        r = runs[(s, True)]
        e, ac, mc = r["ses"].truth.errors, r["data"].accel_cal, r["data"].mag_cal
        P, U = polar(e.accel_matrix)
        assert np.all(np.abs(ac.bias_g - e.accel_bias_g) < 3 * ac.bias_sigma_g)
        assert np.all(np.abs(ac.scale - (np.diag(P) - 1)) < 3 * ac.scale_sigma)
        off = ~np.eye(3, dtype=bool)
        assert np.all(np.abs(ac.cross - P)[off] < 3 * ac.cross_sigma[off])
        assert np.allclose(ac.cross, ac.cross.T)
        assert ac.rms_g < 1e-3
        # the field's rotation into the accelerometer frame is U (the simulated soft iron is symmetric)
        rot = np.degrees(so3.log_so3(ac.mag_rotation @ U.T))
        assert np.all(np.abs(rot) < 3 * ac.mag_rotation_sigma_deg + 1e-3), (rot, ac.mag_rotation_sigma_deg)
        assert np.all(np.abs(mc.hard_iron_gauss - e.mag_hard_iron_gauss) < 3 * mc.hard_iron_sigma_gauss)
        S = np.linalg.inv(e.mag_soft_iron)
        S /= np.cbrt(np.linalg.det(S))
        assert np.all(np.abs(mc.soft_inv - S) < 3 * mc.soft_inv_sigma + 1e-6)
        # gravity only: the same accelerometer calibration without the dip
        ac0 = runs[(s, False)]["data"].accel_cal
        assert ac0.mag_rotation is None
        assert np.all(np.abs(ac0.scale - (np.diag(P) - 1)) < 3 * ac0.scale_sigma)


def test_calibrated_references_lower_the_residuals(runs):
    """With the accelerometer's scale and misalignment calibrated the references are better: the
    track residuals drop several-fold (they were amplified by tan(dip) in the heading)."""
    for s in SEEDS:
        for mag in (True, False):
            r = runs[(s, mag)]
            b = decode_bytes(r["ses"].data).batch
            if not mag:
                b = without_mag(b)
            old = threed.fit(FitData.from_batch(b, segment.from_steps(b, r["ses"].steps), accel_model="bias"))
            assert r["res"].residual_after_deg < 0.5 * old.residual_after_deg, (s, mag, r["res"].residual_after_deg,
                                                                                 old.residual_after_deg)


def test_accelerometer_parameters_follow_the_number_of_poses():
    levels = {}
    for tracks in (3, 5, 8):
        ses = sim.simulate_many_pose(4, tracks=tracks)
        b = decode_bytes(ses.data).batch
        data = FitData.from_batch(b, segment.from_steps(b, ses.steps))
        levels[data.n_poses] = data.accel_cal.level if data.accel_cal is not None else "bias"
        if data.accel_cal is None:
            assert data.calibration["accel_bias"]["ok"]
    assert levels == {4: "bias", 6: "scale", 9: "full"}


def test_g_sensitivity_where_excited():
    e = sim.SimErrors.random(2, g_sensitivity_max_dps_per_g=0.05)
    ses = sim.simulate_many_pose(2, errors=e)
    b = decode_bytes(ses.data).batch
    data = FitData.from_batch(b, segment.from_steps(b, ses.steps))
    plain = threed.fit(data)
    res = threed.fit(data, g_sensitivity=True)
    gs = res.extra["g_sensitivity"]
    assert gs is not None and res.extra["g_sensitivity_excitation"]["static"]
    _, U = polar(e.accel_matrix)
    zg = (np.array(gs["G_dps_per_g"]) - e.gyro_g_sensitivity_dps_per_g @ U.T) / np.array(gs["sigma_dps_per_g"])
    assert np.all(np.abs(zg) < 3.0), np.round(zg, 2)
    assert np.all(np.array(gs["sigma_dps_per_g"]) < 0.012)
    z = (res.theta - gyro_truth_theta(e)) / np.sqrt(np.diag(res.covariance))
    assert np.all(np.abs(z) < 3.0)
    assert res.reduced_chi2 < plain.reduced_chi2 and res.extra["covariance_full"].shape == (21, 21)
    assert res.covariance.shape == (12, 12)
    # a paper-style session (4 poses, hand motion ~1 g) does not excite it: not fitted, and said so
    ses3 = sim.simulate_session(1, tracks=3)
    b3 = decode_bytes(ses3.data).batch
    r3 = threed.fit(FitData.from_batch(b3, segment.from_steps(b3, ses3.steps)), g_sensitivity=True)
    assert r3.extra["g_sensitivity"] is None
    assert any(n.startswith("g-sensitivity not fitted: the data do not excite it") for n in r3.notes)


@pytest.mark.parametrize("rate_hz,seed", [(102.4, 2), (2000.0, 2)])
def test_any_sample_rate_without_retuning(rate_hz, seed):
    """The bare dump (no events) segmented automatically at 102.4 Hz and at 2 kHz: every short
    rest found, every track used, the parameters within 3 sigma."""
    ses = sim.simulate_many_pose(seed, nominal_rate_hz=rate_hz)
    b = decode_bytes(ses.data).batch
    a = analyse(b, None)
    assert abs(a.segments.sample_rate_hz / rate_hz - 1) < 0.01
    assert a.fit.tracks_used == 30 and a.data.n_poses == 31
    z = (a.fit.theta - gyro_truth_theta(ses.truth.errors)) / np.sqrt(np.diag(a.fit.covariance))
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)
    w = [(t.rest_before.stop - t.rest_before.start) / rate_hz for t in a.segments.tracks]
    assert min(w) > 0.3  # half of a 2 x 1 s still pose, less a window


def test_gravity_only_notes_say_which_parameters_the_prior_sets():
    # 5 gravity-only tracks (10 equations for 9 parameters) under a prior narrower than the data's
    # own sigma (0.001, the gyro's axis-to-axis figure): the prior sets some of them, and says so
    ses = sim.simulate_session(3, tracks=5)
    b = without_mag(decode_bytes(ses.data).batch)
    # the data are the simulated ADIS16405's: its accelerometer allowance, as --accel-allowance gives
    # it (a bare physical batch would get an unknown IMU's wide one)
    adis_g = sensors.default().accel_sys_sigma_g
    r = threed.fit(FitData.from_batch(b, segment.from_steps(b, ses.steps), accel_sys_sigma_g=adis_g),
                   prior_cross_sigma=0.001)
    assert all(t.gravity_only for t in r.tracks)
    dom = next(n for n in r.notes if n.startswith("not determined by these tracks (the "))
    frac = r.extra["prior_fraction"]
    named = [k for k, v in frac.items() if v > 0.49]
    assert named and all(k in dom for k in named)
    partly = [k for k, v in frac.items() if 0.25 < v <= 0.49]
    if partly:
        note = next(n for n in r.notes if n.startswith("partly set by the prior"))
        assert all(k in note for k in partly)
    from benchtool.fit.common import prior_set_names

    assert prior_set_names(r) == [k for k, v in frac.items() if v > 0.5]
    # the data-alone sigma of a prior-set parameter is well above the prior's (0.001)
    assert all(r.extra["sigma_data"][k] > 0.001 for k in prior_set_names(r))
    # the wide prior leaves the sigma to the data: larger, and no parameter prior-dominated
    w = analyse(b, ses.steps, prior="wide", accel_allowance_g=adis_g).fit
    assert np.all(w.cross_sigma[~np.eye(3, dtype=bool)] > r.cross_sigma[~np.eye(3, dtype=bool)])
    assert max(w.extra["prior_fraction"].values()) < 0.01


def _check_imu_tk():
    path = Path(__file__).resolve().parents[1] / "bench" / "check_imu_tk.py"
    spec = importlib.util.spec_from_file_location("check_imu_tk", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_imu_tk_gravity_prediction(capsys):
    mod = _check_imu_tk()
    if not (mod.DEFAULT_DATA / "xsens_acc.mat.gz").is_file():
        pytest.skip("../shared/realdata/imu_tk_xsens not present")
    assert mod.main(["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rotations_total"] == 37 and out["rotations_predicted"] == 18 and out["rotations_fitted"] == 19
    ours, raw = out["benchtool"], out["uncalibrated_nominal"]
    assert ours["median_deg"] < 1.0 and ours["max_deg"] < 1.5
    assert ours["median_deg"] < 0.3 * raw["median_deg"]
    g = out["benchtool_g_sensitivity"]
    assert g["median_deg"] < ours["median_deg"] and g["max_deg"] < 0.6
    assert math.isfinite(out["fit"]["reduced_chi2"])


def test_a_poses_step_makes_a_track_of_every_motion():
    """A guided many-pose step (one ``poses`` step spanning all the rests and motions) gives one
    track per motion, like the automatic segmentation of a bare dump."""
    ses = sim.simulate_many_pose(3, tracks=12)
    b = decode_bytes(ses.data).batch
    tr = [s for s in ses.steps if s["kind"] == "track"]
    steps = [s for s in ses.steps if s["kind"] == "static"] + [
        {"step": "poses", "kind": "poses", "start": tr[0]["start"], "end": tr[-1]["end"]}]
    seg = segment.from_steps(b, steps)
    assert [t.name for t in seg.tracks] == [f"poses.{i}" for i in range(1, 13)]
    assert all(t.usable for t in seg.tracks)
    for t0, t1 in zip(seg.tracks, seg.tracks[1:]):  # a shared rest split in halves
        assert t0.rest_after.stop <= t1.rest_before.start
        assert t1.rest_before.start - t0.rest_after.stop <= 1
    res = threed.fit(FitData.from_batch(b, seg))
    z = (res.theta - gyro_truth_theta(ses.truth.errors)) / np.sqrt(np.diag(res.covariance))
    assert res.tracks_used == 12 and np.all(np.abs(z) < 3.0), np.round(z, 2)


def test_profile_carries_accel_mag_and_g_sensitivity(tmp_path):
    import copy

    from benchtool import BenchtoolError, profiles
    from benchtool.replay import build_profile

    ses = sim.simulate_many_pose(1, errors=sim.SimErrors.random(1, g_sensitivity_max_dps_per_g=0.05))
    b = decode_bytes(ses.data).batch
    a = analyse(b, ses.steps, g_sensitivity=True)
    prof = build_profile(a, "SIM-MP1", "0" * 64, None)
    path = profiles.save_profile(tmp_path, prof)
    back = profiles.load_profile(tmp_path, "SIM-MP1")
    assert path.is_file() and back["accel"]["level"] == "full" and back["accel"]["poses"] == 31
    assert np.allclose(back["accel"]["cross"], np.array(back["accel"]["cross"]).T)
    assert len(back["mag"]["hard_iron_sigma_gauss"]) == 3 and np.shape(back["mag"]["rotation"]) == (3, 3)
    assert np.shape(back["gyro"]["g_sensitivity_dps_per_g"]) == (3, 3)
    assert np.shape(back["gyro"]["g_sensitivity_sigma_dps_per_g"]) == (3, 3)
    # the paper-style profile keeps its required keys and gains the bias-only [accel]
    ses3 = sim.simulate_session(1, tracks=3)
    b3 = decode_bytes(ses3.data).batch
    p3 = profiles.validate_profile(build_profile(analyse(b3, ses3.steps), "SIM-3", "0" * 64, None))
    assert p3["accel"]["level"] == "bias" and "scale" not in p3["accel"] and "g_sensitivity_dps_per_g" not in p3["gyro"]
    # shapes and plausibility are checked
    bad = []
    for edit in (lambda p: p["accel"].__setitem__("cross", [[0, 1e-3, 0], [0, 0, 0], [0, 0, 0]]),
                 lambda p: p["accel"].__setitem__("level", "most"),
                 lambda p: p["accel"].__setitem__("scale", [0.0, 0.0]),
                 lambda p: p["mag"].__setitem__("rotation", np.diag([1.0, 1.0, 2.0]).tolist()),
                 lambda p: p["mag"].__setitem__("soft_iron", np.zeros((3, 3)).tolist()),
                 lambda p: p["gyro"].__setitem__("g_sensitivity_dps_per_g", [0.0, 0.0, 0.0])):
        q = copy.deepcopy(prof)
        edit(q)
        with pytest.raises(BenchtoolError) as ei:
            profiles.validate_profile(q)
        bad.append(str(ei.value))
    assert len(set(bad)) == len(bad)
    # a recording without a temperature: nan (not measured), never infinite
    q = copy.deepcopy(prof)
    q["conditions"]["temperature_c"] = float("nan")
    assert math.isnan(profiles.validate_profile(q)["conditions"]["temperature_c"])
    q["conditions"]["temperature_c"] = float("inf")
    with pytest.raises(BenchtoolError):
        profiles.validate_profile(q)


def test_profile_correction_applies_the_g_sensitivity():
    from benchtool import profiles

    rng = np.random.default_rng(0)
    G = rng.normal(0, 0.05, (3, 3))
    M = np.eye(3) + np.diag([0.002, -0.003, 0.001]) + np.array([[0, 1e-3, 2e-3], [1e-3, 0, 0], [2e-3, 0, 0]])
    prof = {"gyro": {"bias_dps": [0.1, -0.2, 0.3], "scale": [0.01, 0.0, -0.01], "cross": np.zeros((3, 3)).tolist(),
                     "g_sensitivity_dps_per_g": G.tolist()},
            "accel": {"level": "full", "bias_g": [0.01, 0.0, -0.02], "scale": np.diag(M - np.eye(3)).tolist(),
                      "cross": (M - np.diag(np.diag(M))).tolist()}}
    a_true = rng.normal(0, 1, (20, 3))
    w_true = rng.normal(0, 50, (20, 3))
    K = profiles.sensitivity_matrix(prof)
    w_meas = w_true @ K.T + prof["gyro"]["bias_dps"] + a_true @ G.T
    a_meas = a_true @ M.T + prof["accel"]["bias_g"]
    assert np.allclose(profiles.correct_accel(prof, a_meas), a_true)
    assert np.allclose(profiles.correct_rates(prof, w_meas, a_meas), w_true)
    assert not np.allclose(profiles.correct_rates(prof, w_meas), w_true)  # without the accelerometer: no G term
