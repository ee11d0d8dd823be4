"""Fit tests: ideal synthetic tracks (exact recovery), Jacobian vs finite differences, the paper
method against plain brute force, and (when the simulator is present) honesty of the sigmas and
the held-out drift on simulated sessions with known truth.

``synth_session`` builds an ideal session without the simulator: smooth raised-cosine rates about
random axes, the true attitude integrated on a fine grid, measured rates ``K w + b`` plus optional
white noise, timestamps with jitter. It returns a duck-typed batch of float arrays (no
quantisation), the steps, and the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from benchtool import BenchtoolError
from benchtool import so3
from benchtool import segment
from benchtool.fit import paper, threed
from benchtool.fit.common import ACCEL_SYS_SIGMA_G, FitData, correct, k_matrix, pack

DIP = math.radians(64.0)
B_WORLD = 0.458 * np.array([math.cos(DIP), 0.0, -math.sin(DIP)])


@dataclass
class FakeBatch:
    """The SampleBatch attributes the segmenter and FitData read, as plain float arrays."""

    t_us: np.ndarray
    gyro_dps: np.ndarray
    accel_g: np.ndarray
    mag_gauss: np.ndarray
    temp_c: np.ndarray
    seq: np.ndarray
    gyro_range_dps: float = 300.0
    _cache: dict = field(default_factory=dict)

    @property
    def t_s(self):
        return self.t_us * 1e-6

    @property
    def saturated(self):
        return (np.abs(self.gyro_dps) >= self.gyro_range_dps).any(axis=1)

    def __len__(self):
        return len(self.t_us)

    def __getitem__(self, sl):
        return FakeBatch(self.t_us[sl], self.gyro_dps[sl], self.accel_g[sl], self.mag_gauss[sl], self.temp_c[sl],
                         self.seq[sl], self.gyro_range_dps)


def _bumps(rng, dur, n_bumps=4, axis=None):
    if axis is None:
        axes = rng.standard_normal((n_bumps, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    else:  # every bump about one body axis: a rotation about a fixed axis
        axes = np.tile(np.eye(3)[axis], (n_bumps, 1))
    theta = np.radians(rng.uniform(50, 110, n_bumps)) * rng.choice([-1, 1], n_bumps)
    d = rng.uniform(0.3, 0.45, n_bumps) * dur
    start = np.clip((np.arange(n_bumps) + 0.5) / n_bumps * dur - d / 2, 0, dur - d)
    return axes, theta, start, d


def _rate(t, bumps):
    axes, theta, start, d = bumps
    x = (t[:, None] - start) / d
    inside = (x >= 0) & (x <= 1)
    a = np.where(inside, theta / d * (1 - np.cos(2 * np.pi * x)), 0.0)
    return a @ axes  # rad/s


def synth_session(seed=0, *, n_tracks=3, fs=819.2, K=None, b_dps=None, gyro_noise=0.0, accel_noise=0.0,
                  mag_noise=0.0, static_s=20.0, rest_s=2.0, motion_s=8.0, jitter_us=2.0, clock_ppm=0.0,
                  single_axis=False):
    """Ideal session: static, then tracks (rest, motion, rest) sharing their rests' attitudes.
    ``single_axis``: track k turns about body axis k mod 3 only (one sign, so it adds up)."""
    rng = np.random.default_rng(seed)
    K = np.eye(3) if K is None else np.asarray(K, float)
    b = np.zeros(3) if b_dps is None else np.asarray(b_dps, float)
    R = so3.exp_so3(rng.standard_normal(3) * 0.05)
    pieces_w, pieces_R = [], []
    steps = []
    n0 = 0

    def hold(n, R):
        pieces_w.append(np.zeros((n, 3)))
        pieces_R.append(np.broadcast_to(R, (n, 3, 3)))

    dt = 1.0 / (fs * (1 + clock_ppm * 1e-6))
    ns = int(static_s * fs)
    hold(ns, R)
    steps.append({"step": "static", "kind": "static", "start": 0, "end": ns})
    n0 = ns
    truth_tracks = []
    for k in range(n_tracks):
        nr = int(rest_s * fs)
        nm = int(motion_s * fs)
        hold(nr, R)
        bumps = _bumps(rng, motion_s, axis=(k % 3) if single_axis else None)
        if single_axis:
            bumps = (bumps[0], np.abs(bumps[1]), bumps[2], bumps[3])
        # true attitude on a fine grid (exact composition of midpoint steps), sampled every sample
        sub = 16
        tf = (np.arange(nm * sub) + 0.5) * (dt / sub)
        phi = _rate(tf, bumps) * (dt / sub)
        Rs = np.empty((nm, 3, 3))
        Rc = R.copy()
        P = so3.exp_so3(phi).reshape(nm, sub, 3, 3)
        while P.shape[1] > 1:  # each sample interval's product of sub-steps
            P = np.matmul(P[:, 0::2], P[:, 1::2])
        P = P[:, 0]
        for i in range(nm):  # running product (nm ~ 6.5k, fine for tests)
            Rs[i] = Rc
            Rc = Rc @ P[i]
        R_start = R.copy()
        pieces_w.append(_rate(np.arange(nm) * dt, bumps))
        pieces_R.append(Rs)
        R = Rc
        hold(nr, R)
        steps.append({"step": f"track{k + 1}", "kind": "track", "start": n0, "end": n0 + 2 * nr + nm})
        truth_tracks.append({"R_start": R_start, "R_end": R.copy(), "motion": (n0 + nr, n0 + nr + nm), "bumps": bumps})
        n0 += 2 * nr + nm
    w = np.degrees(np.concatenate(pieces_w))
    Rall = np.concatenate([np.asarray(p) for p in pieces_R])
    n = w.shape[0]
    t = np.arange(n) * dt
    t_us = np.round(t * 1e6 + rng.standard_normal(n) * jitter_us + 1e6).astype(np.int64)
    gyro = w @ K.T + b + gyro_noise * rng.standard_normal((n, 3))
    f = np.einsum("nji,j->ni", Rall, [0.0, 0.0, 1.0])
    mg = np.einsum("nji,j->ni", Rall, B_WORLD)
    accel = f + accel_noise * rng.standard_normal((n, 3))
    mag = mg + mag_noise * rng.standard_normal((n, 3))
    batch = FakeBatch(t_us, gyro, accel, mag, np.full(n, 34.0), (np.arange(n) % 65536).astype(np.uint16))
    return batch, steps, {"K": K, "b": b, "tracks": truth_tracks}


def true_rate_dps(truth, k0, k1, dt):
    """|true rate| (deg/s) at samples k0..k1-1 of a synth_session (from its bumps)."""
    k = np.arange(k0, k1)
    out = np.zeros(k.size)
    for tt in truth["tracks"]:
        m0, m1 = tt["motion"]
        sel = (k >= m0) & (k < m1)
        if sel.any():
            out[sel] = np.degrees(np.linalg.norm(_rate((k[sel] - m0) * dt, tt["bumps"]), axis=1))
    return out


def fit_data(batch, steps, **kw):
    seg = segment.from_steps(batch, steps)
    return FitData.from_batch(batch, seg, **kw)


# --- ideal synthetic tracks ---------------------------------------------------------------------------

K_TRUE = k_matrix([0.012, -0.018, 0.007], [[0, 4e-4, -3e-4], [2e-4, 0, 6e-4], [-5e-4, 1e-4, 0]])
B_TRUE = np.array([0.21, -0.37, 0.15])
EXACT = dict(prior_scale_sigma=None, prior_cross_sigma=None, wander_dps=0.0, bias_instability_dps=0.0)


def test_exact_recovery_on_ideal_tracks():
    # (almost) no noise, no quantisation: the 12 parameters come back to the integration's accuracy
    batch, steps, truth = synth_session(1, n_tracks=4, K=K_TRUE, b_dps=B_TRUE, gyro_noise=1e-5, accel_noise=1e-7,
                                        mag_noise=1e-8, clock_ppm=300.0)
    data = fit_data(batch, steps, accel_sys_sigma_g=0.0)
    res = threed.fit(data, **EXACT)
    assert res.tracks_used == 4
    assert np.allclose(res.bias_dps, B_TRUE, atol=1e-6)
    assert np.allclose(res.scale, np.diag(K_TRUE) - 1, atol=2e-6)
    assert np.allclose(res.cross, K_TRUE - np.diag(np.diag(K_TRUE)), atol=2e-6)
    assert res.residual_after_deg < 1e-3 < 1.0 < res.residual_before_deg
    w = batch.gyro_dps[::5000]
    assert np.allclose(res.correct(w), np.linalg.solve(K_TRUE, (w - B_TRUE).T).T, atol=1e-4)


def test_noisy_ideal_tracks_within_sigma_and_result_is_plain():
    import json

    batch, steps, truth = synth_session(2, n_tracks=4, K=K_TRUE, b_dps=B_TRUE, gyro_noise=0.954, accel_noise=0.009,
                                        mag_noise=0.00125)
    res = threed.fit(fit_data(batch, steps, accel_sys_sigma_g=0.0))
    th = pack(B_TRUE, np.diag(K_TRUE) - 1, K_TRUE - np.diag(np.diag(K_TRUE)))
    z = (res.theta - th) / np.sqrt(np.diag(res.covariance))
    assert np.all(np.abs(z) < 3.5)
    assert np.all(res.scale_sigma < 0.003) and np.all(res.bias_sigma_dps < 0.02)
    d = res.to_dict()
    json.dumps(d)  # plain lists and floats only
    assert d["method"] == "3d" and len(d["covariance"]) == 12 and len(d["tracks"]) == 4
    for t in d["tracks"]:
        assert t["drift_after_dpm"] == pytest.approx(t["residual_after_deg"] / t["duration_s"] * 60)


def test_problem_jacobian_against_finite_differences():
    batch, steps, truth = synth_session(3, n_tracks=4, K=K_TRUE, b_dps=B_TRUE, gyro_noise=0.5, accel_noise=0.005,
                                        mag_noise=0.001)
    data = fit_data(batch, steps)
    data.tracks[2].gravity_only = True  # cover the gravity-only residual too
    prob = threed._Problem(data, 0.0035)
    prob.set_prior(np.array([np.inf] * 3 + [0.02] * 3 + [0.001] * 6))
    theta = pack(B_TRUE + 0.01, [0.01, -0.01, 0.005], np.full((3, 3), 3e-4))
    r, J = prob.evaluate(theta)
    for j in range(12):
        h = 1e-5 if j < 3 else 1e-7
        e = np.zeros(12)
        e[j] = h
        fd = (prob.evaluate(theta + e, False)[0] - prob.evaluate(theta - e, False)[0]) / (2 * h)
        assert np.allclose(fd, J[:, j], rtol=1e-5, atol=1e-6 * np.abs(J[:, j]).max())


def test_too_few_tracks_is_a_clear_error():
    batch, steps, _ = synth_session(4, n_tracks=2, K=K_TRUE, b_dps=B_TRUE, gyro_noise=0.9, accel_noise=0.009,
                                    mag_noise=0.00125)
    with pytest.raises(BenchtoolError, match="9 scale and cross-coupling"):
        threed.fit(fit_data(batch, steps))


def test_magnetic_disturbance_falls_back_to_gravity_only():
    batch, steps, truth = synth_session(5, n_tracks=4, K=K_TRUE, b_dps=B_TRUE, gyro_noise=0.9, accel_noise=0.009,
                                        mag_noise=0.00125)
    seg = segment.from_steps(batch, steps)
    r = seg.tracks[1].rest_after
    batch.mag_gauss[r] += np.array([0.03, -0.01, 0.0])  # a steel tool near the second track's end rest
    data = FitData.from_batch(batch, seg, calibrate_mag=False)
    tr = data.tracks[1]
    assert tr.used and tr.gravity_only and any("magnetic disturbance" in f for f in tr.flags)
    res = threed.fit(data)  # 3 full tracks + 1 gravity-only: 11 equations
    assert res.tracks_used == 4 and res.tracks[1].gravity_only
    assert np.all(np.abs(res.scale - (np.diag(K_TRUE) - 1)) < 4 * res.scale_sigma)


# --- the paper method ----------------------------------------------------------------------------------


def _paper_inputs(data):
    used = data.used_tracks
    I = np.zeros((len(used), 3))
    T = np.zeros(len(used))
    ref = np.zeros((len(used), 3))
    for n, tr in enumerate(used):
        I[n], T[n] = paper.simpson_integrals(tr.t_s, tr.gyro_dps)
        ref[n] = paper.unwrap_reference(np.degrees(so3.log_so3(tr.dR_ref)), I[n] - data.static.gyro_mean_dps * T[n])
    return used, I, T, ref


def test_paper_grid_search_equals_plain_brute_force():
    # short tracks keep the literal loops fast; the grid straddles the optimum
    batch, steps, _ = synth_session(6, K=K_TRUE, b_dps=B_TRUE, gyro_noise=0.9, accel_noise=0.005, mag_noise=0.001,
                                    motion_s=1.5, rest_s=1.0, static_s=5.0)
    data = fit_data(batch, steps)
    used, I, T, ref = _paper_inputs(data)
    for ax in range(3):
        g = paper.Grid(round(float(data.static.gyro_mean_dps[ax]), 3), 0.002, 2, 0.004, 3, 0.0002, 1)
        fast, v_fast = paper.search_axis(I, T, ref[:, ax], ax, g, chunk=2)
        slow, v_slow = paper.brute_force([(t.t_s, t.gyro_dps) for t in used], ref[:, ax], ax, g)
        assert fast == slow
        assert v_fast == pytest.approx(v_slow, rel=1e-12)


def test_simpson_integrals_are_eq7():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(1.1e-3, 1.3e-3, 1000))
    w = rng.standard_normal((1000, 3)) * 50
    I, T = paper.simpson_integrals(t, w)
    for ax in range(3):
        assert I[ax] == pytest.approx(paper.simpson6_loop(t, w[:, ax]), rel=1e-12)
    assert T == pytest.approx(paper.simpson6_loop(t, np.ones(1000)), rel=1e-12)


def test_paper_table_maps_onto_the_profile_convention():
    rng = np.random.default_rng(1)
    B, S = rng.uniform(-0.4, 0.4, 3), rng.uniform(-0.05, 0.05, 3)
    M1, M2 = rng.uniform(-9e-4, 9e-4, 3), rng.uniform(-9e-4, 9e-4, 3)
    K, b = paper.correction_from_table(B, S, M1, M2)
    w = rng.standard_normal((50, 3)) * 100
    per_axis = np.column_stack([(w[:, i] - B[i] - M1[i] * w[:, j] - M2[i] * w[:, k]) / (1 + S[i])
                                for i, (j, k) in enumerate(paper.OTHERS)])
    assert np.allclose(correct(w, b, np.diag(K) - 1, K - np.diag(np.diag(K))), per_axis, atol=1e-10)
    # to first order the table is the error model itself
    assert np.allclose(np.diag(K) - 1, S, atol=1e-3) and np.allclose(b, B, atol=2e-3)


def test_paper_method_works_where_its_assumption_holds_single_axis_tracks():
    K = k_matrix([0.012, -0.02, 0.008], np.zeros((3, 3)))
    batch, steps, _ = synth_session(3, K=K, b_dps=[0.03, -0.1, 0.07], gyro_noise=0.95, accel_noise=0.009,
                                    mag_noise=0.00125, single_axis=True)
    res = paper.fit(fit_data(batch, steps, accel_sys_sigma_g=0.0))
    assert np.allclose(res.scale, np.diag(K) - 1, atol=0.0025)
    assert np.all(np.isnan(res.scale_sigma)) and any("no uncertainty" in n for n in res.notes)
    assert res.extra["paper_table"]["x"]["M1_axis"] == "y"


# --- on the simulated ADIS16405 (known truth) -----------------------------------------------------------

sim = pytest.importorskip("benchtool.sources.simulated")
SEEDS = (1, 2, 3, 4, 5)


def _z(res, gy):
    return np.concatenate([(res.bias_dps - gy["bias_dps"]) / res.bias_sigma_dps, (res.scale - gy["scale"]) / res.scale_sigma,
                           [(res.cross[i, j] - gy["cross"][i][j]) / res.cross_sigma[i, j]
                            for i in range(3) for j in range(3) if i != j]])


def _held_out_drift_dpm(ses, batch, res, name):
    """(raw, calibrated) drift in deg/min on a track the fit did not use, against the true rotation."""
    step = next(s for s in ses.steps if s["step"] == name)
    tr = segment.from_steps(batch, [step], min_tracks=0).tracks[0]
    k = next(t for t in ses.truth.to_dict()["tracks"] if t["step"] == name)
    w0, w1 = tr.rest_before.stop - 1, tr.rest_after.start + 1
    t, g = batch.t_s[w0:w1], batch.gyro_dps[w0:w1]
    Rt = np.array(k["R_start"]).T @ np.array(k["R_end"])
    dur = t[-1] - t[0]
    return (so3.angle_deg(Rt.T @ so3.integrate(t, g)) / dur * 60,
            so3.angle_deg(Rt.T @ so3.integrate(t, res.correct(g))) / dur * 60)


def _run(seed, errors=None, data_kw=None):
    """(z of the datasheet-prior fit, held-out drift (raw, calibrated) of that fit, the fit, and the
    held-out drift of a fit whose cross-coupling prior is the paper's +-0.0009 (0.001): a prior
    that the simulator's default unit honours)."""
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(seed, tracks=4, errors=errors)
    batch = decode_bytes(ses.data).batch
    seg = segment.from_steps(batch, [s for s in ses.steps if s["step"] != "track4"], min_tracks=3)
    data = FitData.from_batch(batch, seg, **(data_kw or {}))
    res = threed.fit(data)
    tight = threed.fit(data, prior_cross_sigma=0.001)
    return (_z(res, ses.truth.to_dict()["gyro"]), _held_out_drift_dpm(ses, batch, res, "track4"), res,
            _held_out_drift_dpm(ses, batch, tight, "track4"))


@pytest.fixture(scope="module")
def sim_default():
    """The simulator's default error sets (accelerometer and magnetometer errors, g-sensitivity and
    bias wander included): the references are self-calibrated and the rest is in the allowances."""
    return [_run(s) for s in SEEDS]


@pytest.fixture(scope="module")
def sim_large_ideal_refs():
    """Larger gyro errors (bias to 1 deg/s, scale to 3 %), ideal accelerometer and magnetometer."""
    z3, Z = np.zeros(3), np.zeros((3, 3))
    out = []
    for s in (21, 22, 23):
        e = sim.SimErrors.random(s, bias_max_dps=1.0, scale_max=0.03).replace(
            accel_bias_g=z3, accel_scale=z3, accel_cross=Z, mag_hard_iron_gauss=z3, mag_soft_iron=np.eye(3))
        out.append(_run(s, e, {"accel_sys_sigma_g": 0.0}))
    return out


@pytest.mark.parametrize("which", ["sim_default", "sim_large_ideal_refs"])
def test_simulated_errors_lie_within_three_sigma(which, request):
    runs = request.getfixturevalue(which)
    Z = np.array([r[0] for r in runs])
    assert np.all(np.abs(Z) < 3.0), np.round(Z, 2)
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    # honest sigmas: unit spread for bias and scale; the cross-coupling is mostly set by its prior
    # (3 tracks give 9 equations for 9 parameters), whose width exceeds the simulator's +-0.0009
    assert 0.4 < rms(Z[:, :3]) < 1.6
    # (the scale factors of 3 seeds with ideal references: 9 values, RMS 0.385 under the alignment
    # prior, whose wider cross-coupling shares the tracks' information with them; still no σ too small)
    assert (0.3 if which == "sim_large_ideal_refs" else 0.4) < rms(Z[:, 3:6]) < 1.6
    assert 0.2 < rms(Z[:, 6:]) < 1.6


@pytest.mark.parametrize("which", ["sim_default", "sim_large_ideal_refs"])
def test_calibrated_drift_on_held_out_track_is_ten_times_smaller(which, request):
    runs = request.getfixturevalue(which)
    raw = np.array([r[3][0] for r in runs])
    cal = np.array([r[3][1] for r in runs])
    # with a cross-coupling prior the unit honours (the paper's +-0.0009): over the seeds >= 10x
    # (RMS); every seed at least 3x (the calibrated floor is the angle random walk, ~0.6 deg/min
    # over a 10 s track, and a seed with a small bias has a small raw drift)
    assert np.sqrt(np.mean(raw ** 2)) >= 10 * np.sqrt(np.mean(cal ** 2)), (raw, cal)
    assert np.all(raw >= 3 * cal), (raw, cal)
    # with the datasheet's (the gyro-to-accelerometer alignment, 1 deg): three tracks leave the
    # cross-coupling to +-0.003 or so, a few deg/min on a new track, still well below the raw drift
    raw = np.array([r[1][0] for r in runs])
    cal = np.array([r[1][1] for r in runs])
    assert np.sqrt(np.mean(raw ** 2)) >= 3 * np.sqrt(np.mean(cal ** 2)), (raw, cal)
    assert np.all(raw >= 1.5 * cal), (raw, cal)


def test_simulated_bad_tracks_are_rejected_or_flagged():
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(7, tracks=5, saturating=(2,), returns_to_start=(3,))
    batch = decode_bytes(ses.data).batch
    data = FitData.from_batch(batch, segment.from_steps(batch, ses.steps))
    by = {t.name: t for t in data.tracks}
    assert not by["track2"].used and by["track2"].reason.startswith("saturation: gyro reached ±300 °/s (")
    assert by["track3"].used and any(f.startswith("too small a rotation") for f in by["track3"].flags)
    res = threed.fit(data)
    assert res.tracks_used == 4
    assert [t.name for t in res.tracks if not t.used] == ["track2"]


def test_simulated_dropped_samples_reject_the_track():
    from benchtool.batch import SampleBatch
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(8, tracks=3)
    b = decode_bytes(ses.data).batch
    t2 = next(s for s in ses.steps if s["step"] == "track2")
    mid = (t2["start"] + t2["end"]) // 2
    keep = np.ones(len(b), bool)
    keep[mid:mid + 5] = False
    nb = SampleBatch(b.seq[keep], b.t_us[keep], b.words[keep], b.gyro_dps_per_lsb, b.gyro_range_dps)
    steps = [dict(s, start=s["start"] - 5 * (s["start"] > mid), end=s["end"] - 5 * (s["end"] > mid)) for s in ses.steps]
    data = FitData.from_batch(nb, segment.from_steps(nb, steps))
    by = {t.name: t for t in data.tracks}
    assert not by["track2"].used and by["track2"].reason == "dropped samples: 5 in the track"
    with pytest.raises(BenchtoolError, match="at least 3 usable tracks"):
        threed.fit(data)


def test_paper_method_on_simulated_hand_tracks(sim_default):
    # the paper's per-axis integration cannot follow 3-D hand motion; the default fit can
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(1, tracks=3)
    batch = decode_bytes(ses.data).batch
    data = FitData.from_batch(batch, segment.from_steps(batch, ses.steps))
    rp = paper.fit(data)
    r3 = threed.fit(data)
    assert rp.method == "paper" and np.all(np.isnan(rp.covariance))
    assert r3.residual_after_deg < rp.residual_after_deg
    assert r3.elapsed_s < rp.elapsed_s


def test_a_magnet_that_stays_does_not_bend_the_gravity_reference():
    """A simulated 4-track session with a 70 mgauss magnet put near the bench at the second track,
    left there: the accelerometer bias (from the rests' |g| = 1 and the dip of the rests in the one
    field) stays within the reference allowance of the truth and no track is refused for "|g| =
    1.05 g" (before: 20 mg off on seed 3, track4 refused on seed 5); the tracks of the other field
    go gravity only, as they must (here track1: the magnet's part is the longer), and a note says
    where the field changed."""
    from benchtool.protocol import decode_bytes
    from benchtool.sources import simulated as sim

    for seed in (3, 5):
        ses = sim.simulate_session(seed, tracks=4, warmup_s=0.0, static_s=20.0, attitude_s=3.0, final_s=3.0,
                                   start_temp_c=34.0, magnets=[("track2", [0.06, 0.03, -0.02], None)])
        b = decode_bytes(ses.data).batch
        data = FitData.from_batch(b, segment.from_steps(b, ses.steps))
        ab = data.calibration["accel_bias"]
        assert ab["ok"], ab
        # within the bias-only model's reference allowance (the unmodelled scale and misalignment
        # lean on the bias: 1.5 mg on seed 5), not the magnet's 20 mg
        err = np.abs(np.array(ab["bias_g"]) - ses.truth.errors.accel_bias_g).max()
        assert err < 1.5 * ACCEL_SYS_SIGMA_G, (seed, err, ab)
        assert not [t.reason for t in data.tracks if t.reason], [t.reason for t in data.tracks]
        assert [t.name for t in data.tracks if t.gravity_only] == ["track1"]
        assert any(n.startswith("the field changed at track2.start and stayed") for n in data.notes), data.notes


def _magnet_session(seed: int, tracks: int, magnets=()):
    """A short simulated session (no warm-up, 20 s static, 15 s tracks) with ``magnets`` near the
    bench (see :func:`benchtool.sources.simulated.simulate_session`), and its decoded batch."""
    from benchtool.protocol import decode_bytes
    from benchtool.sources import simulated as sim

    ses = sim.simulate_session(seed, tracks=tracks, warmup_s=0.0, static_s=20.0, attitude_s=3.0, final_s=3.0,
                               start_temp_c=34.0, magnets=list(magnets))
    return ses, decode_bytes(ses.data).batch


def _theta_sigma(res):
    off = ~np.eye(3, dtype=bool)
    return (np.concatenate([res.bias_dps, res.scale, res.cross[off]]),
            np.concatenate([res.bias_sigma_dps, res.scale_sigma, res.cross_sigma[off]]))


def test_a_magnet_during_one_track_stays_out_of_the_magnetometer_calibration():
    """A magnet near the bench for the second half of track 2 (seed 2, 4 tracks): track 2 goes
    gravity only, and its field samples (the Earth's field plus the magnet's) no longer enter the
    magnetometer's ellipsoid, which was fitted through both fields and bent every other track's
    heading. Against the magnet-free session of the same seed (track 2 gravity only there too):
    hard iron within 0.15 mgauss (measured 0.06; before 2.3), soft iron within 0.001 (3e-4; before
    0.0045), every gyro parameter within 0.35 σ (0.23 σ; before 2.5 σ)."""
    track_s = 15.0
    t2_s = 20.0 + 3.0 + track_s  # track 2's start, true time
    ses0, b0 = _magnet_session(2, 4)
    ses1, b1 = _magnet_session(2, 4, [(t2_s + track_s / 2, [0.05, -0.05, 0.04], track_s / 2)])
    d0 = FitData.from_batch(b0, segment.from_steps(b0, ses0.steps))
    d1 = FitData.from_batch(b1, segment.from_steps(b1, ses1.steps))
    assert [t.name for t in d1.tracks if t.gravity_only] == ["track2"]
    assert [t.name for t in d1.tracks if t.magnetic] == ["track2"] and "|B|" in d1.tracks[1].magnetic
    assert not [t for t in d0.tracks if t.gravity_only]
    dh = np.abs(d1.mag_cal.hard_iron_gauss - d0.mag_cal.hard_iron_gauss)
    assert np.all(dh < 0.15e-3), dh * 1e3
    assert np.abs(d1.mag_cal.soft_inv - d0.mag_cal.soft_inv).max() < 1e-3
    d0.tracks[1].gravity_only = True  # what the magnet costs either way: track 2's heading
    (t0, s0), (t1, _) = _theta_sigma(threed.fit(d0)), _theta_sigma(threed.fit(d1))
    assert np.all(np.abs(t1 - t0) / s0 < 0.35), np.round((t1 - t0) / s0, 3)
    note = next(n for n in d1.notes if n.startswith("the field differed at some rests"))
    assert "track2 gravity only" in note and "calibrated on the other 3 tracks" in note and "\n" not in note
    assert d1.calibration["mag_calibration"]["tracks_left_out"] == ["track2"]


@pytest.mark.parametrize("seed", [1, 4])
def test_a_magnet_left_near_the_bench_replays_within_three_sigma(tmp_path, seed):
    """A magnet put near the bench during track 2's motion and left there (4 tracks), the bare
    dump replayed (no events: the segmenter and the fit decide alone): the field is one field
    only from track 2's end on, so the magnetometer is calibrated on tracks 3 and 4, tracks 1 and
    2 go gravity only, a note says so, and every gyro parameter of the profile lies within 3 σ of
    the truth (measured 1.61 σ on seed 1, 0.82 σ on seed 4; before: 3.39 σ, and on seed 4 every
    track gravity only, the fit refused)."""
    from benchtool.replay import format_result, replay_capture

    ses, _ = _magnet_session(seed, 4, [(20.0 + 3.0 + 1.5 * 15.0, [0.05, -0.05, 0.04], None)])
    dump = tmp_path / "raw.bin"
    dump.write_bytes(ses.data)
    rep = replay_capture(dump, save=False)
    g, gy = rep.profile["gyro"], ses.truth.to_dict()["gyro"]
    off = ~np.eye(3, dtype=bool)
    z = np.concatenate([(np.array(g["bias_dps"]) - gy["bias_dps"]) / np.array(g["bias_sigma_dps"]),
                        (np.array(g["scale"]) - gy["scale"]) / np.array(g["scale_sigma"]),
                        (np.array(g["cross"]) - np.array(gy["cross"]))[off] / np.array(g["cross_sigma"])[off]])
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)
    assert [t.name for t in rep.analysis.fit.tracks if t.gravity_only] == ["track1", "track2"]
    text = format_result(rep.analysis)
    line = next(ln for ln in text.splitlines() if ln.startswith("note: the field changed at track2.end and stayed"))
    assert "calibrated on the 2 tracks after it; track1, track2 gravity only" in line, line


def test_a_magnet_that_leaves_no_one_field_says_so(tmp_path):
    """Three tracks, a magnet left near the bench from track 2's motion on: the Earth's field holds
    track 1 alone, the magnet's track 3 alone, neither calibrates the magnetometer: every track is
    gravity only and the refusal says why (one line), not only "gravity-only (magnetic disturbance
    or no magnetometer)"."""
    from benchtool.replay import replay_capture

    ses, _ = _magnet_session(1, 3, [(20.0 + 3.0 + 1.5 * 15.0, [0.05, -0.05, 0.04], None)])
    dump = tmp_path / "raw.bin"
    dump.write_bytes(ses.data)
    with pytest.raises(BenchtoolError, match=r"3 gravity-only: the field changed and no one field holds enough "
                                             r"tracks to calibrate the magnetometer") as e:
        replay_capture(dump, save=False)
    assert "\n" not in str(e.value)


def test_a_track_the_session_kept_gravity_only_is_gravity_only_in_the_fit():
    """The operator kept track 2 gravity-only at a magnetic disturbance (its step says so, as its
    ``step_end`` event does): the fit takes it so, and leaves it out of the magnetometer's
    self-calibration, although its own field check finds nothing (no magnet here); its flag and
    the notes (so the profile's) say whose choice it was. The same steps without the choice: four
    full-attitude tracks (before: the choice was not read)."""
    ses, b = _magnet_session(2, 4)
    steps = [dict(s, gravity_only=True, kept_by="operator") if s["step"] == "track2" else s for s in ses.steps]
    plain = FitData.from_batch(b, segment.from_steps(b, ses.steps))
    assert not [t.name for t in plain.tracks if t.gravity_only]
    data = FitData.from_batch(b, segment.from_steps(b, steps))
    assert [t.name for t in data.tracks if t.gravity_only] == ["track2"]
    assert data.tracks[1].magnetic == "kept gravity-only by the operator in the session"
    assert not [t for t in plain.tracks if t.magnetic]
    assert "magnetic disturbance: kept gravity-only by the operator in the session (the fit's own check found " \
           "none)" in data.tracks[1].flags, data.tracks[1].flags
    res = threed.fit(data)
    assert [t.name for t in res.tracks if t.gravity_only] == ["track2"]
    assert "track2 kept gravity-only by the operator at a magnetic disturbance: gravity only in the fit and out " \
           "of the magnetometer's self-calibration, whatever its own field check says" in res.notes, res.notes
    assert data.calibration["mag_calibration"]["tracks_left_out"] == ["track2"]


def test_the_refusal_reads_the_disturbed_tracks_not_the_notes():
    """Three tracks, a magnet left near the bench from track 2's motion on (the session's steps):
    tracks 2 and 3 go gravity only, 7 of the 9 equations, and the refusal names them and the magnet
    from the reference calibration's facts (``FitData.mag_disturbed``), whatever its notes say:
    with the notes reworded, or gone, the refusal is the same (before: it matched the note's first
    words and, without them, said only "gravity-only (magnetic disturbance or no magnetometer)")."""
    ses, b = _magnet_session(1, 3, [(20.0 + 3.0 + 1.5 * 15.0, [0.05, -0.05, 0.04], None)])
    data = FitData.from_batch(b, segment.from_steps(b, ses.steps))
    assert list(data.mag_disturbed) == ["track2", "track3"] and data.mag_cal is not None

    def refusal(notes):
        data.notes = notes
        with pytest.raises(BenchtoolError) as e:
            threed.fit(data)
        return str(e.value)

    said = refusal(list(data.notes))
    assert "2 gravity-only: the field changed at the rests of track2, track3 (a magnet near the bench? move it " \
           "away and redo them)" in said and "\n" not in said, said
    assert refusal([n.replace("the field", "the magnetic field") for n in data.notes]) == said
    assert refusal([]) == said


def test_a_direct_fit_takes_its_default_prior_from_the_datas_own_sensor():
    """``threed.fit(data)`` with no prior given: the ADIS16405's alignment prior for its own capture,
    the wide one for data with no sensor model (an imported IMU), never the ADIS16405's figures
    for another IMU; an unknown word is refused."""
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(3, tracks=3)
    batch = decode_bytes(ses.data).batch
    data = FitData.from_batch(batch, segment.from_steps(batch, ses.steps))
    assert data.sensor is not None
    own = threed.fit(data)
    assert own.extra["prior"] == "alignment"
    assert any("ADIS16405" in n and "prior" in n for n in own.notes)
    data.sensor = None  # the same samples as another IMU's: no datasheet figures here
    other = threed.fit(data)
    assert other.extra["prior"] == "wide"
    prior_notes = [n for n in other.notes if "prior" in n]
    assert prior_notes and not any("ADIS16405" in n for n in prior_notes), prior_notes
    named = threed.fit(data, prior_scale_sigma=threed.PRIOR_WIDE_SCALE_SIGMA, prior_cross_sigma=threed.PRIOR_WIDE_CROSS_SIGMA)
    assert np.allclose(named.theta, other.theta)
    with pytest.raises(ValueError, match="prior_cross_sigma"):
        threed.fit(data, prior_cross_sigma="narrow")
