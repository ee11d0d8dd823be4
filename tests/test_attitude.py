"""SO(3) helpers, integration from timestamps, block pre-integration, Wahba and reference self-calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchtool import attitude as att
from benchtool import so3
from benchtool.fit import reference as refcal

RNG = np.random.default_rng(12345)


def rand_rotvecs(n, max_angle=math.pi):
    v = RNG.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * RNG.uniform(0, max_angle, (n, 1))


# --- exp / log / Jacobians -------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7])
def test_exp_log_roundtrip_all_angles(angle):
    v = np.array([0.3, -0.5, 0.8])
    v = v / np.linalg.norm(v) * angle
    R = so3.exp_so3(v)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    assert np.allclose(so3.log_so3(R), v, atol=1e-9 if angle > 3 else 1e-14)


def test_exp_matches_series_and_log_is_inverse_vectorised():
    phi = rand_rotvecs(2000, math.pi - 1e-4)
    R = so3.exp_so3(phi)
    assert np.allclose(so3.log_so3(R), phi, atol=1e-9)
    # exp of a skew matrix by a long Taylor series
    K = so3.skew(phi[:5])
    E = np.broadcast_to(np.eye(3), K.shape).copy()
    term = E.copy()
    for k in range(1, 40):
        term = term @ K / k
        E = E + term
    assert np.allclose(R[:5], E, atol=1e-12)


def test_log_at_pi_picks_a_valid_axis():
    for axis in np.eye(3):
        R = so3.exp_so3(axis * math.pi)
        v = so3.log_so3(R)
        assert np.linalg.norm(v) == pytest.approx(math.pi)
        assert np.allclose(so3.exp_so3(v), R, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 5e-3, 0.5, 2.5])
def test_right_jacobian_against_finite_differences(angle):
    v = np.array([0.2, 0.9, -0.4])
    v = v / np.linalg.norm(v) * angle
    J = so3.right_jacobian(v)
    h = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        fd = (so3.log_so3(so3.exp_so3(v).T @ so3.exp_so3(v + d)) - so3.log_so3(so3.exp_so3(v).T @ so3.exp_so3(v - d))) / (2 * h)
        assert np.allclose(fd, J[:, k], atol=1e-8)
    assert np.allclose(so3.right_jacobian_inv(v) @ J, np.eye(3), atol=1e-13)


# --- composition and integration -------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 31, 32, 33, 64, 1000, 1025])
def test_tree_composition_equals_sequential_product(n):
    phi = rand_rotvecs(n, 0.3)
    R = so3.compose_increments(phi)
    Rs = np.eye(3)
    for p in phi:
        Rs = Rs @ so3.exp_so3(p)
    assert np.allclose(R, Rs, atol=1e-12)


def test_sensitivity_of_composition_against_finite_differences():
    n, p = 777, 4
    phi = rand_rotvecs(n, 0.05)
    dphi = RNG.standard_normal((n, 3, p)) * 1e-2
    R, S = so3.compose_increments(phi, dphi)
    h = 1e-6
    for q in range(p):
        Rp = so3.compose_increments(phi + h * dphi[:, :, q])
        Rm = so3.compose_increments(phi - h * dphi[:, :, q])
        fd = (so3.log_so3(R.T @ Rp) - so3.log_so3(R.T @ Rm)) / (2 * h)
        assert np.allclose(fd, S[:, q], rtol=1e-6, atol=1e-10)


def test_batched_tracks_compose_independently():
    phi = rand_rotvecs(3 * 200, 0.1).reshape(3, 200, 3)
    R = so3.compose_increments(phi)
    for k in range(3):
        assert np.allclose(R[k], so3.compose_increments(phi[k]), atol=1e-13)


def test_integrate_uses_timestamps_not_the_nominal_rate():
    # constant 90 deg/s about z with irregular steps: exactly 90 deg per second of timestamps
    t = np.cumsum(RNG.uniform(0.5e-3, 2.0e-3, 1200))
    t -= t[0]
    w = np.tile([0.0, 0.0, 90.0], (t.size, 1))
    R = so3.integrate(t, w)
    assert t[-1] * 90.0 < 180.0
    assert np.allclose(so3.log_so3(R), [0.0, 0.0, math.radians(90.0 * t[-1])], atol=1e-12)
    assert np.allclose(R, so3.integrate_sequential(t, w), atol=1e-12)


def test_integration_accuracy_on_smooth_3d_motion_with_coning_correction():
    # a smooth non-commuting motion sampled at 819.2 Hz; truth from a 64x finer composition
    fs = 819.2
    T = 4.0
    axes = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.3], [0.3, 0.0, 1.0]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)

    def rate(t):
        return (np.sin(2 * np.pi * t / T)[:, None] * axes[0] * 3.0 + np.sin(2 * np.pi * 2 * t / T)[:, None] * axes[1] * 2.0
                + np.cos(2 * np.pi * 3 * t / T)[:, None] * axes[2] * 1.5)

    n = int(T * fs)
    t = np.arange(n + 1) / fs
    sub = 64
    tf = (np.arange(n * sub) + 0.5) / (fs * sub)
    truth = so3.compose_increments(rate(tf) / (fs * sub))
    w = np.degrees(rate(t))
    e_con = so3.angle_deg(truth.T @ so3.integrate(t, w, coning=True))
    e_trap = so3.angle_deg(truth.T @ so3.integrate(t, w, coning=False))
    assert e_con < 1e-3  # deg over 4 s of up to ~300 deg/s motion (angle random walk: ~0.07 deg)
    assert e_con < 0.7 * e_trap


def test_block_preintegration_matches_per_sample_integration_and_its_jacobian():
    fs = 819.2
    n = 6000
    t = np.arange(n) / fs + RNG.standard_normal(n) * 2e-6
    tt = np.linspace(0, 1, n)
    w = np.column_stack([150 * np.sin(7 * tt), 120 * np.cos(5 * tt), 90 * np.sin(11 * tt + 1)]) + RNG.standard_normal((n, 3))
    K = np.eye(3) + np.diag([0.01, -0.013, 0.007]) + np.array([[0, 4e-4, -2e-4], [3e-4, 0, 6e-4], [-5e-4, 1e-4, 0]])
    b = np.array([0.3, -0.2, 0.1])
    wc = np.linalg.solve(K, (w - b).T).T
    Rex = so3.integrate(t, wc)
    p1 = so3.preintegrate(t, w, 1)
    R1 = so3.compose_increments(so3.block_rotvecs(p1.A, p1.T, p1.C, p1.D, K, np.radians(b)))
    assert np.linalg.norm(so3.log_so3(Rex.T @ R1)) < 1e-12  # block of 1 = the per-sample rule exactly
    p16 = so3.preintegrate(t, w, 16)
    phi, dphi = so3.block_rotvecs(p16.A, p16.T, p16.C, p16.D, K, np.radians(b), jacobian=True)
    assert np.linalg.norm(so3.log_so3(Rex.T @ so3.compose_increments(phi))) < 1e-6
    th = np.concatenate([np.radians(b), K.ravel()])

    def f(th):
        return so3.block_rotvecs(p16.A, p16.T, p16.C, p16.D, th[3:].reshape(3, 3), th[:3])

    for j in range(12):
        h = 1e-7 if j < 3 else 1e-6
        e = np.zeros(12)
        e[j] = h
        fd = (f(th + e) - f(th - e)) / (2 * h)
        assert np.allclose(fd, dphi[..., j], rtol=1e-5, atol=1e-7 * np.abs(dphi[..., j]).max())


# --- Wahba -----------------------------------------------------------------------------------------

DIP = math.radians(64.0)
BW = 0.458 * np.array([math.cos(DIP), 0.0, -math.sin(DIP)])


def test_wahba_recovers_attitude_and_triad_equals_svd():
    for R in so3.exp_so3(rand_rotvecs(20)):
        a, m = R.T @ att.UP, R.T @ BW
        assert np.allclose(att.attitude_from_vectors(a, m), R, atol=1e-12)
        # with noise: closed form = SVD Wahba with the measured dip, any weights
        an = a + RNG.standard_normal(3) * 1e-3
        mn = m + RNG.standard_normal(3) * 1e-4
        g, u = an / np.linalg.norm(an), mn / np.linalg.norm(mn)
        sd = -g @ u
        world = np.array([att.UP, [math.sqrt(1 - sd * sd), 0, -sd]])
        assert np.allclose(att.attitude_from_vectors(an, mn), att.wahba(np.array([g, u]), world, np.array([1.0, 7.0])),
                           atol=1e-12)


def test_level_sensor_reads_plus_one_g_up():
    ra = att.rest_attitude(np.array([0, 0, 1.0]), BW, 1e-4, 1e-5)
    assert np.allclose(ra.R, np.eye(3), atol=1e-12)
    assert ra.g_norm_g == pytest.approx(1.0)
    assert ra.dip_deg == pytest.approx(64.0)
    assert ra.b_norm_gauss == pytest.approx(0.458)


def test_rest_attitude_covariance_matches_monte_carlo():
    R = so3.exp_so3(np.array([0.4, -1.1, 0.7]))
    a0, m0 = R.T @ att.UP, R.T @ BW
    sa, sm = 3e-4, 4e-5
    ra = att.rest_attitude(a0, m0, sa, sm)
    n = 4000
    A = a0 + RNG.standard_normal((n, 3)) * sa
    M = m0 + RNG.standard_normal((n, 3)) * sm
    E = so3.log_so3(np.swapaxes(R, -1, -2)[None] @ att.attitude_from_vectors(A, M))
    C = np.cov(E.T)
    sd_pred = np.sqrt(np.diag(ra.cov))
    assert np.allclose(np.sqrt(np.diag(C)), sd_pred, rtol=0.08)
    assert np.abs(C - ra.cov).max() < 0.15 * ra.cov.diagonal().max()


def test_magnetic_consistency_flags_a_disturbance():
    R1, R2 = so3.exp_so3(np.array([0.0, 0.0, 0.2])), so3.exp_so3(np.array([1.2, 0.3, -0.5]))
    a1, m1 = R1.T @ att.UP, R1.T @ BW
    a2, m2 = R2.T @ att.UP, R2.T @ BW
    r1 = att.rest_attitude(a1, m1, 2e-4, 3e-5)
    assert att.magnetic_consistency(r1, att.rest_attitude(a2, m2, 2e-4, 3e-5)) is None
    bad = att.rest_attitude(a2, m2 + np.array([0.02, 0.0, 0.0]), 2e-4, 3e-5)  # a steel tool nearby
    assert "B|" in att.magnetic_consistency(r1, bad) or "dip" in att.magnetic_consistency(r1, bad)


# --- reference self-calibration ----------------------------------------------------------------------


def test_mag_ellipsoid_fit_recovers_hard_and_soft_iron():
    Rs = so3.exp_so3(rand_rotvecs(5000))
    soft = np.eye(3) + np.array([[0.015, -0.005, 0.008], [-0.005, -0.01, 0.004], [0.008, 0.004, 0.02]])
    hard = np.array([0.012, -0.025, 0.03])
    m = np.einsum("nji,j->ni", Rs, BW) @ soft.T + hard + RNG.standard_normal((5000, 3)) * 1.25e-3
    cal = refcal.mag_ellipsoid_fit(m)
    assert cal.ok
    assert np.allclose(cal.hard_iron_gauss, hard, atol=2e-4)
    inv = np.linalg.inv(soft)
    assert np.allclose(cal.soft_inv, inv / np.cbrt(np.linalg.det(inv)), atol=2e-3)
    # a single orientation cannot be calibrated
    assert not refcal.mag_ellipsoid_fit(np.tile(BW, (500, 1)) + RNG.standard_normal((500, 3)) * 1e-3).ok


def test_accel_bias_from_rests_in_several_orientations():
    b = np.array([0.015, -0.012, 0.008])
    Rs = so3.exp_so3(rand_rotvecs(6))
    acc = np.einsum("nji,j->ni", Rs, att.UP) + b + RNG.standard_normal((6, 3)) * 1e-4
    mag = np.einsum("nji,j->ni", Rs, BW) + RNG.standard_normal((6, 3)) * 2e-5
    est = refcal.accel_bias_from_rests(acc, mag, 1e-4, 2e-5)
    assert est.ok
    assert np.all(np.abs(est.bias_g - b) < 4 * est.sigma_g + 1e-5)
    assert est.dip_deg == pytest.approx(64.0, abs=0.05)


# --- the gravity reference does not lean on the magnetic field ---------------------------------------


def _rests(n, bias_g, seed, magnet_gauss=None, hard_iron_gauss=None, scale=None):
    """Rest means in n random orientations: gravity (1 g up) and a 0.46 gauss field at a 64° dip,
    world frame x north, z up; ``magnet_gauss``: a magnet put near the bench before the second half
    of the rests, that stays (world frame); ``hard_iron_gauss``: an offset fixed to the sensor."""
    rng = np.random.default_rng(seed)
    R = so3.exp_so3(rng.normal(0, 1.2, (n, 3)))
    dip = math.radians(64.0)
    B = 0.46 * np.array([math.cos(dip), 0.0, -math.sin(dip)])
    Bw = np.tile(B, (n, 1))
    if magnet_gauss is not None:
        Bw[n // 2:] += magnet_gauss
    a = np.einsum("nji,j->ni", R, [0.0, 0.0, 1.0])
    if scale is not None:
        a = a * (1.0 + np.asarray(scale))
    a = a + bias_g + rng.normal(0, 1e-4, (n, 3))
    m = np.einsum("nji,nj->ni", R, Bw) + rng.normal(0, 2e-4, (n, 3))
    if hard_iron_gauss is not None:
        m = m + hard_iron_gauss
    return a, m


@pytest.mark.parametrize("case", ["magnet that stays", "uncorrected hard iron"])
def test_accel_bias_is_not_bent_by_a_magnetic_offset(case):
    """The dip is the field's, not the accelerometer's: with the field changed half way (a magnet
    near the bench that stays) or a hard iron left in, the joint (bias, dip) fit used to bend the
    bias by tens of mg to make the dips agree; now the field is left out and |g| = 1 alone gives
    the bias, to its own sigma."""
    bias = np.array([0.012, -0.018, 0.009])
    kw = {"magnet_gauss": np.array([0.06, 0.03, -0.02])} if case == "magnet that stays" else \
        {"hard_iron_gauss": np.array([0.05, -0.08, 0.03])}
    a, m = _rests(10, bias, 3, **kw)
    sa, sm = np.full(10, 1e-4), np.full(10, 2e-4)
    bent = refcal._accel_bias_fit(a, m, sa, sm)  # what the joint fit alone gives
    r = refcal.accel_bias_from_rests(a, m, sa, sm)
    assert bent.dip_spread_deg > 1.0 and np.abs(bent.bias_g - bias).max() > 10 * r.sigma_g.max()
    assert r.ok and not r.mag_used and "dip differs" in r.note and "magnetometer left out" in r.note
    assert np.all(np.abs(r.bias_g - bias) < 4 * r.sigma_g + 1e-5), (r.bias_g - bias, r.sigma_g)
    # the same rests with a constant field keep the dip equations
    a0, m0 = _rests(10, bias, 3)
    r0 = refcal.accel_bias_from_rests(a0, m0, sa, sm)
    assert r0.ok and r0.mag_used and r0.dip_spread_deg < 0.05 and np.abs(r0.bias_g - bias).max() < 5e-4


def test_accel_calibration_from_many_poses_leaves_a_changed_field_out():
    """Many poses, a magnet put near the bench half way: the scale/misalignment calibration comes
    from |g| alone (a note says so) and keeps its bias and scale; with a constant field the dip
    and the field's rotation stay in."""
    bias, scale = np.array([0.012, -0.018, 0.009]), np.array([0.004, -0.003, 0.002])
    a, m = _rests(16, bias, 5, magnet_gauss=np.array([0.06, 0.03, -0.02]), scale=scale)
    cal = refcal.accel_calibration_from_rests(a, np.full(16, 1e-4), m, np.full(16, 2e-4))
    assert cal.ok and cal.level == "full" and cal.mag_rotation is None
    assert any("magnetometer left out" in n for n in cal.notes)
    assert np.abs(cal.bias_g - bias).max() < 5e-4 and np.abs(cal.scale - scale).max() < 5e-4
    a0, m0 = _rests(16, bias, 5, scale=scale)
    cal0 = refcal.accel_calibration_from_rests(a0, np.full(16, 1e-4), m0, np.full(16, 2e-4))
    assert cal0.ok and cal0.mag_rotation is not None and not any("left out" in n for n in cal0.notes)


def test_accel_calibration_error_is_shared_by_the_rests_as_its_covariance_says():
    """The accelerometer's calibration from the rests (bias, scale, misalignment and the field's
    rotation into its frame) is one error for the session: every rest's vectors move with it, and
    it does not cancel in the relative rotation between two rests (a track's reference). Monte
    Carlo over the rests' noise (ADIS16405-like 1 s rests: the field's noise a quarter of the
    accelerometer's in angle): the rests' noise alone predicts a third of that error's variance;
    with the calibration's covariance through :meth:`AccelCalibration.rest_jacobians` (what the 3d
    fit's track covariance now adds) it is covered (a little over: the calibration follows the
    rests' own noise in part)."""
    n, sa, sm = 16, 3e-4, 5e-5
    rng = np.random.default_rng(7)
    R = so3.exp_so3(rng.normal(0, 1.2, (n, 3)))
    dip = math.radians(64.0)
    B = 0.46 * np.array([math.cos(dip), 0.0, -math.sin(dip)])
    a0 = np.einsum("nji,j->ni", R, [0.0, 0.0, 1.0]) * (1.0 + np.array([0.004, -0.003, 0.002])) \
        + np.array([0.012, -0.018, 0.009])
    m0 = np.einsum("nji,j->ni", R, B)
    full, noise = [], []
    for _ in range(40):
        a, m = a0 + rng.normal(0, sa, (n, 3)), m0 + rng.normal(0, sm, (n, 3))
        cal = refcal.accel_calibration_from_rests(a, np.full(n, sa), m, np.full(n, sm))
        assert cal.ok and cal.level == "full" and cal.mag_rotation is not None
        v, w = cal.apply(a), cal.apply_mag(m)
        rs = att.rest_attitudes(v, w, np.full(n, sa), np.full(n, sm))
        Da, Dm = cal.rest_jacobians(v, w)
        for i in range(n - 1):
            j = i + 1
            dR = rs[i].R.T @ rs[j].R
            e = so3.log_so3(dR.T @ R[i].T @ R[j])  # the truth's frame is the calibrated one (M symmetric)
            Cn = rs[j].cov + dR.T @ rs[i].cov @ dR
            Lc = rs[j].jac @ np.vstack([Da[j], Dm[j]]) - dR.T @ rs[i].jac @ np.vstack([Da[i], Dm[i]])
            full.append(e @ np.linalg.solve(Cn + Lc @ cal.cov @ Lc.T, e) / 3)
            noise.append(e @ np.linalg.solve(Cn, e) / 3)
    assert np.mean(noise) > 2.0, np.mean(noise)
    assert 0.6 < np.mean(full) < 1.15, np.mean(full)
