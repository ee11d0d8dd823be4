"""The default fit: bias, scale and cross-coupling (12 parameters) by Gauss-Newton on SO(3).

Residuals (whitened by their predicted covariance)
    * bias: for the static capture and every rest, ``(mean gyro - b) / sigma`` per axis, sigma the
      noise of the mean (noise density of the static capture / sqrt(duration)) and the in-session
      bias wander allowance (default half the datasheet's in-run bias instability), in quadrature;
    * tracks: ``log(dR_ref^T dR_gyro(theta))`` (3 components, body frame at the end of the track),
      ``dR_ref`` the relative rotation between the Wahba attitudes of the track's two rests and
      ``dR_gyro`` the corrected rates ``K^-1 (w - b)`` integrated on SO(3) with the timestamps;
      for a gravity-only track (magnetic disturbance) the two components of the mismatch between
      the gravity direction measured at the end and the one predicted from the start;
    * a weak datasheet prior on scale (2 %) and cross-coupling (0.0101: the gyro-to-accelerometer
      alignment, :data:`PRIOR_CROSS_SIGMA`), see :func:`fit` (for other IMUs, e.g. imported
      recordings, a wide one: 10 % and 0.1, :data:`PRIOR_WIDE_SCALE_SIGMA`).

Optional g-sensitivity (``fit(g_sensitivity=True)``): 9 more parameters ``G`` in
``w_meas = K w + b + G a`` (a the calibrated specific force), fitted only where the data excite it
(rests in at least six orientations spanning the three axes, or tracks reaching 4 g); a
many-pose session does, a paper-style one does not.

Covariance of the track residuals (joint, not per track)
    angle random walk ``N^2 T`` per track (N the static capture's noise density, T the integration
    time) plus the wander allowance ``(sigma_w T)^2``; plus the reference errors, propagated
    linearly from each rest's mean vectors through its Wahba attitude: accelerometer and
    magnetometer noise (independent per rest), the accelerometer calibration's parameter
    covariance when the session calibrated its scale (bias, scale, misalignment and the field's
    rotation into its frame: one error for the session, moving every rest's vectors together,
    :meth:`benchtool.fit.reference.AccelCalibration.rest_jacobians`: with 1 s rests, left out,
    the RMS |err|/sigma of the 12 parameters was 1.185 on seeds 5-14 of the short-rests variant,
    1.121 with it; 1.027 and 1.011 with 2.5 s rests) and the
    accelerometer's systematic allowance (:data:`benchtool.fit.common.ACCEL_SYS_SIGMA_G`, or what
    the calibration's parameters do not explain), which is shared by the rests taken in the
    same orientation (the end of one track and the start of the next): consecutive tracks'
    residuals are correlated and the whitening uses the full covariance.

Integration
    Each track's samples are pre-integrated once in blocks of ~20 ms with a second-order
    multi-sample coning correction (:class:`benchtool.so3.Preintegrated`); an evaluation for
    new parameters is then exact in the parameters, costs a few thousand 3x3 products and gives
    the analytic Jacobian through the (R, S) tree (:func:`benchtool.so3.compose_increments`).

Parameter covariance and its honesty
    ``(J^T J)^-1`` of the whitened problem at the solution, every noise level from the static
    capture and the datasheet allowances: nothing is fitted to the residuals. The bias's sigma also
    adds the in-run bias instability (the session's bias is the long-term bias plus a wander common
    to the session; the profile's bias is for later use). Checked by Monte Carlo on the simulated
    ADIS16405 (tests/test_fit.py): error/sigma has about unit spread for bias and scale, and less
    for the cross-coupling, which three tracks barely determine (its prior is wider than the
    simulator's spread). The reduced chi-square is reported; the covariance is scaled by it only
    when it is above its 99.9 % point (the data then disagree with the noise model: a note says
    so), because with ~20 degrees of freedom a chi-square near 1 fluctuates by +-30 % and scaling
    by it would only add noise to honest sigmas. See :func:`fit` ``scale_covariance``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .. import BenchtoolError
from .. import so3
from .. import sensors
from .common import (KCOLS, NO_ONE_FIELD, PARAM_NAMES, WIDE_SOURCE, FitData, FitResult, first_names,
                     g_sensitivity_excitation, pack, rotations, sigmas_from_cov, theta_to_k, track_results, unpack)

RAD = math.pi / 180.0


class _Problem:
    """The whitened residual function of the used tracks and the bias groups.

    ``g_sensitivity``: 21 parameters instead of 12, the last nine the gyro's g-sensitivity
    ``G`` (°/s/g, row-major: ``G[i][j]`` the reading of axis i per g of specific force along j) in
    ``w_meas = K w + b + G a``: each pre-integration block's bias becomes ``b + G a_block`` (its
    mean specific force) and each rest's ``b + G a_rest``."""

    def __init__(self, data: FitData, wander_dps: float, g_sensitivity: bool = False) -> None:
        self.data = data
        tracks = data.used_tracks
        self.tracks = tracks
        blk = data.block
        pres = [tr.pre(blk) for tr in tracks]
        self.L = L = max(p.n_blocks for p in pres)
        nt = len(tracks)
        self._layout_blocks(pres, nt, L)
        self.nt = nt
        self.last_R = None
        self.last_theta = None
        self._track_covariance(data, tracks, wander_dps)
        groups = self._bias_residuals(data, wander_dps)
        self.gsens = bool(g_sensitivity)
        self.n_par = 21 if self.gsens else 12
        if self.gsens:
            F = np.zeros((nt, L, 3))
            for k, tr in enumerate(tracks):
                f = tr.specific_force_blocks(blk, data.accel_cal)
                F[k, :f.shape[0]] = f
            F3 = F.reshape(-1, 3).T
            self.Fbar = F3 / np.where(self.T > 0, self.T, 1.0)  # (3, M) mean specific force per block, g
            self.bias_accel = np.array([_group_accel(data, name, sl) for name, sl, _ in groups])

    def _layout_blocks(self, pres: list, nt: int, L: int) -> None:
        """The tracks' pre-integrated blocks in one array each (``A3``, ``C3``, ``D3``, ``T``)."""
        # component-first, track-major layout (3, nt * L) for block_rotvecs_soa; zero blocks pad
        A = np.zeros((nt, L, 3))
        T = np.zeros((nt, L))
        C = np.zeros((nt, L, 3))
        D = np.zeros((nt, L, 3))
        for k, p in enumerate(pres):
            nb = p.n_blocks
            A[k, :nb], T[k, :nb], C[k, :nb], D[k, :nb] = p.A, p.T, p.C, p.D
        self.A3 = np.ascontiguousarray(A.reshape(-1, 3).T)
        self.C3 = np.ascontiguousarray(C.reshape(-1, 3).T)
        self.D3 = np.ascontiguousarray(D.reshape(-1, 3).T)
        self.T = T.reshape(-1)

    def _track_covariance(self, data: FitData, tracks: list, wander_dps: float) -> None:
        """The track residuals' kinds (full attitude or gravity only), their joint covariance and
        its whitening ``W``."""
        dens = float(np.sqrt(np.mean(data.noise.gyro_density_dps_rthz ** 2))) * RAD  # rad/sqrt(s)
        w = wander_dps * RAD
        # Track residuals and their joint covariance: gyro noise (angle random walk, wander) per track,
        # plus the reference errors as linear maps of each rest's mean-vector errors: accel noise
        # (per rest), accel systematic error (shared by the rests of one orientation), field noise.
        self.kind = []
        dims = [2 if tr.gravity_only else 3 for tr in tracks]
        off = np.concatenate([[0], np.cumsum(dims)]).astype(int)
        nr = int(off[-1])
        rest_ids = {}
        for tr in tracks:
            for r in (tr.rest_before, tr.rest_after):
                rest_ids.setdefault(r.name, (len(rest_ids), r))
        nrest = len(rest_ids)
        La = np.zeros((nr, 3 * nrest))
        Lm = np.zeros((nr, 3 * nrest))
        cov = np.zeros((nr, nr))
        for k, tr in enumerate(tracks):
            i0, i1 = off[k], off[k + 1]
            Tt = tr.duration_s
            base = (dens * dens * Tt + (w * Tt) ** 2) * np.eye(3)
            ia = rest_ids[tr.rest_before.name][0]
            ib = rest_ids[tr.rest_after.name][0]
            Ja, Jb = tr.rest_before.attitude.jac, tr.rest_after.attitude.jac
            if tr.gravity_only:
                ga = tr.rest_before.attitude.gravity_body
                gb = tr.rest_after.attitude.gravity_body
                U = _perp_basis(gb)
                self.kind.append(("g", ga, gb, U))
                cov[i0:i1, i0:i1] = U.T @ base @ U
                # direction errors of the gravity vectors: (I - g g^T) da / |a|
                Pa = (np.eye(3) - np.outer(ga, ga)) / tr.rest_before.attitude.g_norm_g
                Pb = (np.eye(3) - np.outer(gb, gb)) / tr.rest_after.attitude.g_norm_g
                La[i0:i1, 3 * ia:3 * ia + 3] += U.T @ so3.skew(gb) @ tr.dR_ref.T @ Pa
                La[i0:i1, 3 * ib:3 * ib + 3] -= U.T @ so3.skew(gb) @ Pb
            else:
                self.kind.append(("R", tr.dR_ref))
                cov[i0:i1, i0:i1] = base
                dRt = tr.dR_ref.T
                La[i0:i1, 3 * ia:3 * ia + 3] -= dRt @ Ja[:, :3]
                La[i0:i1, 3 * ib:3 * ib + 3] += Jb[:, :3]
                Lm[i0:i1, 3 * ia:3 * ia + 3] -= dRt @ Ja[:, 3:]
                Lm[i0:i1, 3 * ib:3 * ib + 3] += Jb[:, 3:]
        sa_n = np.zeros(3 * nrest)
        sm_n = np.zeros(3 * nrest)
        grp = {}
        for name, (i, r) in rest_ids.items():
            sa_n[3 * i:3 * i + 3] = r.accel_noise_sigma_g
            sm_n[3 * i:3 * i + 3] = r.mag_sigma_mean_gauss
            grp.setdefault(r.orientation, []).append(i)
        cov += (La * sa_n ** 2) @ La.T + (Lm * sm_n ** 2) @ Lm.T
        sys_a = data.accel_sys_sigma_g
        ac = data.accel_cal
        if ac is not None and nr and ac.cov.size and np.all(np.isfinite(ac.cov)):
            # the accelerometer's calibration (with the field's rotation into its frame) is one for
            # the session, from its rests: its parameters' errors move every rest's vectors together
            # and do not average down with the rests' length or number
            rs = [r for _, r in sorted(rest_ids.values(), key=lambda x: x[0])]
            Da, Dm = ac.rest_jacobians(np.array([r.accel_mean_g for r in rs]),
                                       np.array([r.mag_mean_gauss for r in rs]))
            Lc = La @ Da.reshape(3 * nrest, -1) + Lm @ Dm.reshape(3 * nrest, -1)
            cov += Lc @ ac.cov @ Lc.T
            if data.accel_shared_sigma_g is not None:  # the rest of the allowance, by orientation
                sys_a = data.accel_shared_sigma_g
        if sys_a > 0:
            for ids in grp.values():
                Lg = sum(La[:, 3 * i:3 * i + 3] for i in ids)
                cov += sys_a ** 2 * (Lg @ Lg.T)
        self.track_cov = cov
        self.W = np.linalg.inv(np.linalg.cholesky(cov)) if nr else np.zeros((0, 0))
        self.n_track_res = nr
        self.n_res = nr

    def _bias_residuals(self, data: FitData, wander_dps: float) -> list:
        """The bias residuals: per bias group (the static capture and the rests, merged where they
        overlap) its gyro mean and sigma (with the wander allowance); returns the groups."""
        groups = data.bias_groups()
        means, sig = [], []
        for name, sl, dur in groups:
            if name == "static":
                means.append(data.static.gyro_mean_dps)
                s_mean = data.static.gyro_sigma_mean_dps
            else:
                r = next((r for r in data.rests if r.sl == sl), None)
                if r is None:  # merged group: recompute from its members (weighted by duration)
                    mem = [x for x in data.rests if x.sl.start >= sl.start and x.sl.stop <= sl.stop]
                    wts = np.array([x.duration_s for x in mem])
                    means.append(np.average([x.gyro_mean_dps for x in mem], axis=0, weights=wts))
                    s_mean = data.noise.gyro_density_dps_rthz / math.sqrt(wts.sum())
                else:
                    means.append(r.gyro_mean_dps)
                    s_mean = r.gyro_sigma_mean_dps
            sig.append(np.sqrt(s_mean ** 2 + wander_dps ** 2))
        self.bias_means = np.array(means)
        self.bias_sig = np.array(sig)
        self.bias_names = [x[0] for x in groups]
        self.n_res += 3 * len(groups)
        return groups

    def set_prior(self, sigma: np.ndarray) -> None:
        """Zero-mean Gaussian prior (pseudo-residuals theta_i / sigma_i) where sigma is finite."""
        self.prior_idx = np.flatnonzero(np.isfinite(sigma))
        self.prior_sig = sigma[self.prior_idx]
        self.n_data_res = self.n_res
        self.n_res = self.n_data_res + len(self.prior_idx)

    def rotations(self, theta: np.ndarray, jacobian: bool = True):
        """Track rotations (nt, 3, 3) and their sensitivities (nt, 3, n_par) to the parameters."""
        if self.gsens:
            return self._rotations_g(theta, jacobian)
        K, b = theta_to_k(theta)
        nt, L = self.nt, self.L
        out = so3.block_rotvecs_soa(self.A3, self.T, self.C3, self.D3, K, b * RAD, jacobian=jacobian)
        if not jacobian:
            return so3.compose_increments(out.T.reshape(nt, L, 3)), None
        phi, dphi = out
        dphi = dphi[:, KCOLS]
        dphi[:, :3] *= RAD  # d/d(b in deg/s)
        return so3.compose_increments(phi.T.reshape(nt, L, 3), np.moveaxis(dphi, 2, 0).reshape(nt, L, 3, 12))

    def _rotations_g(self, theta: np.ndarray, jacobian: bool):
        K, b = theta_to_k(theta[:12])
        Gm = np.asarray(theta[12:21], float).reshape(3, 3)
        nt, L = self.nt, self.L
        b3 = (b[:, None] + Gm @ self.Fbar) * RAD
        out = so3.block_rotvecs_soa_varbias(self.A3, self.T, self.C3, self.D3, K, b3, jacobian=jacobian)
        if not jacobian:
            return so3.compose_increments(out.T.reshape(nt, L, 3)), None
        phi, dphi = out
        M = phi.shape[1]
        full = np.empty((3, 21, M))
        full[:, :12] = dphi[:, KCOLS]
        full[:, :3] *= RAD
        for i in range(3):
            for j in range(3):
                full[:, 12 + 3 * i + j] = full[:, i] * self.Fbar[j]
        return so3.compose_increments(phi.T.reshape(nt, L, 3), np.moveaxis(full, 2, 0).reshape(nt, L, 3, 21))

    def evaluate(self, theta: np.ndarray, jacobian: bool = True):
        R, S = self.rotations(theta, jacobian)
        self.last_R = R
        self.last_theta = np.array(theta, float)
        r = np.empty(self.n_res)
        J = np.zeros((self.n_res, self.n_par)) if jacobian else None
        i = 0
        for k, kd in enumerate(self.kind):
            if kd[0] == "R":
                e = so3.log_so3(kd[1].T @ R[k])
                r[i:i + 3] = e
                if jacobian:
                    J[i:i + 3] = so3.right_jacobian_inv(e) @ S[k]
                i += 3
            else:
                _, ga, gb, U = kd
                p = R[k].T @ ga
                r[i:i + 2] = U.T @ np.cross(gb, p)
                if jacobian:
                    J[i:i + 2] = U.T @ (so3.skew(gb) @ so3.skew(p) @ S[k])
                i += 2
        nt = self.n_track_res
        r[:nt] = self.W @ r[:nt]
        if jacobian:
            J[:nt] = self.W @ J[:nt]
        pred = theta[:3] + (self.bias_accel @ np.asarray(theta[12:21]).reshape(3, 3).T if self.gsens else 0.0)
        bm = ((self.bias_means - pred) / self.bias_sig).ravel()
        nb = bm.shape[0]
        r[i:i + nb] = bm
        if jacobian:
            for gidx in range(len(self.bias_names)):
                for ax in range(3):
                    J[i + 3 * gidx + ax, ax] = -1.0 / self.bias_sig[gidx, ax]
                    if self.gsens:
                        J[i + 3 * gidx + ax, 12 + 3 * ax:15 + 3 * ax] = -self.bias_accel[gidx] / self.bias_sig[gidx, ax]
        i += nb
        if getattr(self, "prior_idx", None) is not None and len(self.prior_idx):
            r[i:] = theta[self.prior_idx] / self.prior_sig
            if jacobian:
                J[i + np.arange(len(self.prior_idx)), self.prior_idx] = 1.0 / self.prior_sig
        return r, J


def _group_accel(data: FitData, name: str, sl: slice) -> np.ndarray:
    """Mean (calibrated) specific force of a bias group (g): the static capture's, a rest's, or
    the duration-weighted mean of the rests merged into it."""
    if name == "static" and data.static.attitude is not None:
        return np.asarray(data.static.attitude.accel_mean_g, float)
    r = next((r for r in data.rests if r.sl == sl), None)
    if r is not None:
        return np.asarray(r.accel_mean_g, float)
    mem = [x for x in data.rests if x.sl.start >= sl.start and x.sl.stop <= sl.stop]
    if not mem:
        return np.asarray(data.static.attitude.accel_mean_g, float)
    return np.average([x.accel_mean_g for x in mem], axis=0, weights=[x.duration_s for x in mem])


def chi2_quantile(p: float, dof: int) -> float:
    """Chi-square quantile by the Wilson-Hilferty cube (within ~1 % for dof >= 3; no scipy.stats
    import, which costs most of a second)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(p)
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


def _perp_basis(g: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to the unit vector g."""
    a = np.array([1.0, 0.0, 0.0]) if abs(g[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u1 = np.cross(g, a)
    u1 /= np.linalg.norm(u1)
    u2 = np.cross(g, u1)
    return np.column_stack([u1, u2])


def _track_report(data: FitData, prob: _Problem, theta: np.ndarray) -> list:
    """Per track: rotation angle (calibrated gyro), residual angle before (raw rates) and after."""
    K, b = theta_to_k(theta)
    R_used = prob.last_R if prob.last_theta is not None and np.array_equal(prob.last_theta, theta) \
        else prob.rotations(theta, False)[0]
    Rc = dict(zip((t.name for t in prob.tracks), R_used))
    others = [t for t in data.tracks if t.t_s is not None and t.dR_ref is not None and t.name not in Rc]
    if others:
        Rc.update(zip((t.name for t in others), rotations(data, others, K, b)))
    withdata = [t for t in data.tracks if t.name in Rc]
    Rraw = dict(zip((t.name for t in withdata), rotations(data, withdata, np.eye(3), np.zeros(3))))
    return track_results(data, Rc, Rraw, lambda tr: tr.used, lambda tr: tr.reason)


PRIOR_SCALE_SIGMA = sensors.default().prior_scale_sigma  # 0.02; another model's: its SensorModel's
# The fitted cross-coupling is the gyro relative to the accelerometer frame (the references come
# from gravity): it carries both triads' axis-to-frame alignment (+-0.5 deg each on the ADIS16405),
# not only the gyro's axis-to-axis +-0.05 deg. Each term is bounded by their sum, 1 deg (0.0175);
# the prior's sigma is that of a uniform spread over the bound, bound / sqrt(3) = 0.0101, so that a
# unit anywhere inside the specification is at most sqrt(3) prior sigmas out and a parameter the
# prior sets is never pulled more than ~1.7 of its own sigma.
PRIOR_CROSS_SIGMA_ALIGNMENT = sensors.default().prior_cross_sigma_alignment
# The default: what the fitted quantity's datasheet bound is. A session that is to set the cross
# terms by its data needs enough tracks for it (procedures/adis16405-simulated-identification.toml).
PRIOR_CROSS_SIGMA = PRIOR_CROSS_SIGMA_ALIGNMENT
# the gyro's own axis-to-axis misalignment (+-0.05 deg): the narrow prior of the gyro alone
# (`--prior datasheet`), too narrow for the gyro relative to the accelerometer frame, which is what
# the fit estimates: kept to reproduce earlier profiles, never the default
PRIOR_CROSS_SIGMA_AXIS_TO_AXIS = sensors.default().prior_cross_sigma_axis_to_axis  # 0.001
# for IMUs other than the ADIS16405 (imported recordings), whose datasheet the prior above is not:
# wide enough to leave every determined parameter to the data, and to keep an undetermined one finite
PRIOR_WIDE_SCALE_SIGMA = 0.1
PRIOR_WIDE_CROSS_SIGMA = 0.1
# on the g-sensitivity when it is fitted: ten times the model's datasheet figure (the ADIS16405's
# 0.05 °/s/g: 0.5), for an imported IMU (no datasheet here) a wider 1 °/s/g (consumer MEMS gyros
# give 0.01-0.1): either leaves a determined G to the data
PRIOR_G_SIGMA = sensors.default().prior_g_sigma_dps_per_g  # °/s/g
PRIOR_WIDE_G_SIGMA = 1.0  # °/s/g


def prior_g_sigma_for(sensor) -> tuple[float, str]:
    """(σ °/s/g, where it comes from) of the g-sensitivity prior for a batch's sensor model (None:
    an imported recording's other IMU: the wide one)."""
    if sensor is None:
        return PRIOR_WIDE_G_SIGMA, WIDE_SOURCE
    return float(sensor.prior_g_sigma_dps_per_g), f"10x the {sensor.name}'s datasheet figure"
FULL_PARAM_NAMES = PARAM_NAMES + tuple(f"g_sens_{a}{b}" for a in "xyz" for b in "xyz")


def sensor_priors(sensor=None) -> dict:
    """The named priors of a sensor model (None: the default model, the ADIS16405):
    {"alignment": (scale sigma, cross sigma), "datasheet": (...)}, from its description."""
    s = sensor or sensors.default()
    return {"alignment": (s.prior_scale_sigma, s.prior_cross_sigma_alignment),
            "datasheet": (s.prior_scale_sigma, s.prior_cross_sigma_axis_to_axis)}


def named_prior(name: str, sensor=None) -> tuple:
    """(scale sigma, cross sigma) of the prior replay's ``--prior`` names for a sensor model:
    "auto" the model's alignment prior, the wide one for data with no sensor model (an imported
    recording's other IMU: no datasheet figures here); "alignment" and "datasheet" the model's
    figures (:func:`sensor_priors`); "wide"; "none" (None, None)."""
    if name == "auto":
        name = "wide" if sensor is None else "alignment"
    if name in ("alignment", "datasheet"):
        return sensor_priors(sensor)[name]
    if name == "wide":
        return PRIOR_WIDE_SCALE_SIGMA, PRIOR_WIDE_CROSS_SIGMA
    if name == "none":
        return None, None
    raise ValueError(f"unknown prior {name!r}")


def default_priors(sensor, prior_scale_sigma="auto", prior_cross_sigma="auto") -> tuple:
    """(scale sigma, cross sigma) with each "auto" resolved for the data's ``sensor`` model
    (:func:`named_prior` "auto"); numbers and None as given."""
    auto = named_prior("auto", sensor)
    out = []
    for v, a, what in ((prior_scale_sigma, auto[0], "prior_scale_sigma"), (prior_cross_sigma, auto[1], "prior_cross_sigma")):
        if isinstance(v, str):
            if v != "auto":
                raise ValueError(f"{what} must be a number, None or 'auto', not {v!r}")
            v = a
        out.append(v)
    return tuple(out)


def prior_name(prior_scale_sigma: float | None, prior_cross_sigma: float | None, sensor=None) -> str:
    """The name of a prior (replay's ``--prior`` keyword where it is one of them): "alignment" (the
    default: 2 % scale, 0.0101 cross on the ADIS16405), "datasheet" (2 %, 0.001: the gyro's
    axis-to-axis figure), "wide", "none", else "custom"; ``sensor``: whose datasheet figures
    (None: the ADIS16405's)."""
    pair = (prior_scale_sigma or None, prior_cross_sigma or None)
    named = sensor_priors(sensor)
    if pair == named["alignment"]:
        return "alignment"
    if pair == named["datasheet"]:
        return "datasheet"
    if pair == (PRIOR_WIDE_SCALE_SIGMA, PRIOR_WIDE_CROSS_SIGMA):
        return "wide"
    if pair == (None, None):
        return "none"
    return "custom"


def prior_note(prior_scale_sigma: float | None, prior_cross_sigma: float | None, sensor=None) -> str:
    """One line for the notes (and so the profile): which prior the fit used, with its figures."""
    name = prior_name(prior_scale_sigma, prior_cross_sigma, sensor)
    s = sensor or sensors.default()
    why = {"alignment": f"the {s.name}'s: scale {s.prior_scale_sigma * 100:g} %; cross-coupling the gyro relative to "
                        f"the accelerometer frame, both triads' axis-to-frame alignment",
           "datasheet": f"the {s.name} gyro's axis-to-axis misalignment only (narrower than the gyro-to-accelerometer "
                        f"alignment the fit estimates)",
           "wide": ("imported IMU, no datasheet: " if sensor is None else "")
                   + "wide enough to leave every determined parameter to the data",
           "none": "no prior", "custom": "set by the caller"}[name]
    if name == "none":
        return "prior: none (every parameter from the data alone)"
    fig = ", ".join(f"{what} ±{sig:.3g}" for what, sig in (("scale", prior_scale_sigma), ("cross", prior_cross_sigma))
                    if sig)
    return f"prior: {name} ({fig} 1σ; {why})"


def _sigma_data(H: np.ndarray, prob: _Problem, cov_scale: float = 1.0) -> np.ndarray:
    """Per parameter the sigma of the data alone: the marginal of ``(H - prior information)^-1``;
    infinite for a parameter that loads on a direction the data do not determine (relative
    eigenvalue of the normalised information below 1e-9)."""
    Hd = np.array(H, float)
    idx = getattr(prob, "prior_idx", np.zeros(0, int))
    if len(idx):
        Hd[idx, idx] -= 1.0 / prob.prior_sig ** 2
    d = np.sqrt(np.maximum(np.diag(Hd), 0.0))
    out = np.full(Hd.shape[0], np.inf)
    ok = d > 0
    if not ok.any():
        return out
    Dn = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0)
    Hn = (Dn[:, None] * Hd * Dn[None, :])[np.ix_(ok, ok)]
    w, V = np.linalg.eigh(0.5 * (Hn + Hn.T))
    good = w > 1e-9 * max(float(w.max()), 1e-300)
    cov_n = (V[:, good] / w[good]) @ V[:, good].T
    sd = np.sqrt(np.maximum(np.diag(cov_n), 0.0)) * Dn[ok] * math.sqrt(cov_scale)
    null = (V[:, ~good] ** 2).sum(axis=1) > 1e-6 if (~good).any() else np.zeros(ok.sum(), bool)
    sd[null] = np.inf
    out[ok] = sd
    return out


def _require_equations(data: FitData, min_tracks: int) -> None:
    """A clear BenchtoolError when the used tracks are too few or give fewer than the 9 equations
    the 9 scale and cross-coupling parameters need (a gravity-only track gives 2, else 3)."""
    used = data.used_tracks
    n_eq = sum(2 if t.gravity_only else 3 for t in used)
    if len(used) < min_tracks or n_eq < 9:
        why = [f"{t.name}: {t.reason}" for t in data.tracks if not t.used]
        go = [t.name for t in used if t.gravity_only]
        moved = [k for k in go if k in data.mag_disturbed]  # their rests not in the session's one field
        if moved:
            what = NO_ONE_FIELD if data.mag_cal is None else f"the field changed at the rests of {first_names(moved)}"
            why.append(f"{len(moved)} gravity-only: {what} (a magnet near the bench? move it away and redo them)")
        if len(go) > len(moved):
            why.append(f"{len(go) - len(moved)} gravity-only (magnetic disturbance or no magnetometer)")
        raise BenchtoolError(
            f"the 3d fit needs at least {max(min_tracks, 3)} usable tracks (each full-attitude track gives 3 "
            f"equations, a gravity-only one 2; the 9 scale and cross-coupling parameters need 9); got "
            f"{len(used)} track(s), {n_eq} equations" + (f" ({'; '.join(why)})" if why else ""))


def _set_priors(prob: _Problem, use_g: bool, prior_scale_sigma: float | None, prior_cross_sigma: float | None,
                prior_g_sigma: float | None) -> None:
    """The zero-mean priors' sigmas on the scale factors, the cross-coupling and (fitted) the g-sensitivity."""
    npar = prob.n_par
    psig = np.full(npar, np.inf)
    if prior_scale_sigma:
        psig[3:6] = prior_scale_sigma
    if prior_cross_sigma:
        psig[6:12] = prior_cross_sigma
    if use_g and prior_g_sigma:
        psig[12:] = prior_g_sigma
    prob.set_prior(psig)


def _gauss_newton(prob: _Problem, theta: np.ndarray, max_iter: int) -> tuple:
    """(theta, Jacobian, iterations, converged): Gauss-Newton (Levenberg-damped after a step that
    raised the cost) until a step is below 1 % of every parameter's sigma."""
    r, J = prob.evaluate(theta)
    cost = float(r @ r)
    lam = 0.0
    it = 0
    converged = False
    for it in range(1, max_iter + 1):
        H = J.T @ J
        gvec = J.T @ r
        Hd = H + lam * np.diag(np.diag(H))
        try:
            step = -np.linalg.solve(Hd, gvec)
        except np.linalg.LinAlgError:
            raise BenchtoolError("the tracks do not determine all 12 parameters (singular normal equations): "
                                 "use tracks that turn about all three axes") from None
        sd = np.sqrt(np.maximum(np.diag(np.linalg.inv(H)), 1e-300))
        if lam == 0.0 and np.all(np.abs(step) <= 1e-2 * sd):
            # converged: the remaining error after this step is ~(1e-2)^2 sigma; its Jacobian is
            # that of the previous point (relative change ~1e-2 sigma / scale: immaterial)
            theta = theta + step
            converged = True
            break
        cand = theta + step
        r2, J2 = prob.evaluate(cand)
        c2 = float(r2 @ r2)
        if c2 <= cost * (1 + 1e-12):
            theta, r, J, cost = cand, r2, J2, c2
            lam = lam / 10.0 if lam > 1e-9 else 0.0
        else:
            lam = max(1e-6, lam * 10.0)
    return theta, J, it, converged


def _covariance(prob: _Problem, theta: np.ndarray, J: np.ndarray, scale_covariance: str, notes: list) -> tuple:
    """(H, covariance, chi2, dof, reduced chi2, scaled) at ``theta``; the covariance scaled by the
    reduced chi-square per ``scale_covariance`` (see :func:`fit`). Appends to ``notes``."""
    npar = prob.n_par
    r, _ = prob.evaluate(theta, jacobian=False)
    cost = float(r @ r)
    H = J.T @ J
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(H)
        notes.append("normal equations singular: some parameters are not determined by these tracks")
    npri = len(prob.prior_idx)
    dof = prob.n_data_res - npar + npri  # prior pseudo-observations count as data
    chi2 = cost
    red = chi2 / dof if dof > 0 else float("nan")
    scaled = False
    if dof > 0:
        limit = chi2_quantile(0.999, dof) / dof
        if scale_covariance == "always" or (scale_covariance == "auto" and red > limit):
            cov = cov * max(1.0, red)
            scaled = red > 1.0
        if red > limit:
            notes.append(f"reduced chi-square {red:.2f} (dof {dof}) is improbably large for the noise model "
                         f"(99.9 % point {limit:.2f}): the data do not fit the 12-parameter model as well as the noise "
                         f"allows" + ("; sigmas scaled by sqrt of it" if scaled else ""))
    return H, cov, chi2, dof, red, scaled


def _prior_share(prob: _Problem, cov: np.ndarray, names, prior_scale_sigma: float | None,
                 prior_cross_sigma: float | None, notes: list, sensor=None) -> dict:
    """Per parameter with a prior the share of its information that comes from the prior,
    ``(sigma / sigma_prior)^2``; notes name the parameters the prior sets or partly sets."""
    npri = len(prob.prior_idx)
    prior_fraction = {}
    if npri:
        post = np.sqrt(np.maximum(np.diag(cov), 0.0))
        prior_fraction = {names[i]: float(min(1.0, (post[i] / prob.prior_sig[k]) ** 2))
                          for k, i in enumerate(prob.prior_idx)}
        dom = [names[i] for k, i in enumerate(prob.prior_idx) if post[i] > 0.7 * prob.prior_sig[k]]
        if dom:
            wide = prior_scale_sigma is not None and prior_scale_sigma >= PRIOR_WIDE_SCALE_SIGMA
            which = "the wide prior" if wide else f"the {prior_name(prior_scale_sigma, prior_cross_sigma, sensor)} prior"
            notes.append(f"not determined by these tracks ({which} sets them, sigma near the prior's): "
                         + ", ".join(dom))
        # sigma from the data alone: 1/sigma^2 = 1/sigma_post^2 - 1/sigma_prior^2 (per parameter)
        part = [f"{names[i]} (data alone ±{post[i] / math.sqrt(1.0 - prior_fraction[names[i]]):.2g})"
                for k, i in enumerate(prob.prior_idx)
                if 0.25 < prior_fraction[names[i]] and post[i] <= 0.7 * prob.prior_sig[k]]
        if part:
            notes.append("partly set by the prior (25-49 % of their information): " + ", ".join(part))
    return prior_fraction


def _sigmas_of_data(prob: _Problem, H: np.ndarray, cov: np.ndarray, red: float, scaled: bool, inst: float) -> tuple:
    """(marginal sigma of the data alone, sigma of the data alone per parameter), the bias's with
    the in-run instability ``inst`` (see :func:`fit`: ``sigma_data_marginal``, ``sigma_data``)."""
    sig_marg = _sigma_data(H, prob, cov_scale=max(1.0, red) if scaled else 1.0)
    sig_marg[:3] = np.sqrt(sig_marg[:3] ** 2 + inst ** 2)
    # per parameter, the information the data give it once the prior's own on it is removed:
    # 1/sigma_data^2 = 1/sigma^2 - 1/sigma_prior^2 (the meaning of prior_fraction)
    post_sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sig_data = post_sd.copy()
    for k, i in enumerate(getattr(prob, "prior_idx", [])):
        f = min(1.0, (post_sd[i] / prob.prior_sig[k]) ** 2)
        sig_data[i] = post_sd[i] / math.sqrt(1.0 - f) if f < 0.999 else math.inf
    sig_data[:3] = np.sqrt(sig_data[:3] ** 2 + inst ** 2)
    return sig_marg, sig_data


def _instability_note(notes: list, data: FitData, inst: float, stat_cov: np.ndarray,
                      bias_instability_dps: float | None) -> None:
    """The note that the bias sigma includes the in-run instability (and where the figure is from)."""
    if inst > 0:
        src = getattr(data, "bias_instability_source", "") if bias_instability_dps is None else "given"
        notes.append(f"bias sigma includes the in-run bias instability {inst:.4g} °/s"
                     + (f" ({src.split(':')[0].split(' (')[0]})" if src else "") + " (the bias wanders between "
                     f"sessions); statistical only: {', '.join(f'{x:.4f}' for x in np.sqrt(np.diag(stat_cov)[:3]))} °/s")


def _g_sensitivity_report(extra: dict, notes: list, theta: np.ndarray, full_cov: np.ndarray, names, use_g: bool,
                          exc: dict | None) -> None:
    """``extra["g_sensitivity"]`` (G and its sigmas, or None when not fitted) and the excitation figures."""
    gs = None
    if use_g:
        gsd = np.sqrt(np.maximum(np.diag(full_cov)[12:], 0.0)).reshape(3, 3)
        gs = {"G_dps_per_g": theta[12:].reshape(3, 3).tolist(), "sigma_dps_per_g": gsd.tolist()}
        extra["covariance_full"] = full_cov
        extra["parameters_full"] = list(names)
        notes.append("g-sensitivity fitted (°/s/g): " + "; ".join(
            "[" + ", ".join(f"{v:+.4f}±{e:.4f}" for v, e in zip(row, erow)) + "]"
            for row, erow in zip(theta[12:].reshape(3, 3), gsd)))
    extra["g_sensitivity"] = gs
    extra["g_sensitivity_excitation"] = exc


def fit(data: FitData, *, min_tracks: int = 3, max_iter: int = 20, wander_dps: float | None = None,
        bias_instability_dps: float | None = None, scale_covariance: str = "auto",
        prior_scale_sigma: float | None | str = "auto",
        prior_cross_sigma: float | None | str = "auto", g_sensitivity: bool = False,
        prior_g_sigma: float | None | str = "auto") -> FitResult:
    """Fit bias, scale and cross-coupling to the used tracks and the rests (Gauss-Newton, analytic
    Jacobian). ``wander_dps``: in-session bias wander allowance (default half the in-run bias
    instability); ``bias_instability_dps``: added to the bias's sigma (default ``data``'s: the
    ADIS16405's datasheet figure for its captures, an imported IMU's own measured one; 0 for the
    statistical sigma only). ``scale_covariance``: "auto" (scale by the
    reduced chi-square only when it is above its 99.9 % point), "always", or "never".

    ``prior_scale_sigma`` / ``prior_cross_sigma``: a weak zero-mean Gaussian prior on the scale
    factors and the cross-coupling; "auto" (the default): the data's sensor model's alignment prior
    (:func:`sensor_priors`; the ADIS16405: 2 % and :data:`PRIOR_CROSS_SIGMA`, 0.0101: the gyro
    relative to the accelerometer frame, both triads' axis-to-frame alignment), and for data with no
    sensor model (an imported IMU) the wide one (:data:`PRIOR_WIDE_SCALE_SIGMA`,
    :data:`PRIOR_WIDE_CROSS_SIGMA`), never another device's figures; the paper bounds the same
    parameters by its grid limits. Three tracks give exactly the 9 equations
    the 9 parameters need, and for some track geometries a combination of them is nearly
    undetermined; the prior keeps such a direction at its datasheet spread instead of letting noise
    set it (a note names the parameters the prior dominates, and ``extra["prior_fraction"]`` gives
    for each parameter with a prior the share of its information that comes from the prior,
    ``(sigma / sigma_prior)^2``; :func:`benchtool.fit.common.prior_set_names` the ones above one
    half). ``extra["sigma_data"]``: each parameter's sigma from the data alone, the prior's own
    information on it removed (``1/s_data^2 = 1/s^2 - 1/s_prior^2``, infinite when the prior set it
    all; the bias's with the in-run instability): acceptance limits judge this, never the prior's
    width. ``extra["sigma_data_marginal"]``: the stricter marginal of the inverse of the data's
    own information (no prior on any parameter; infinite for a direction the data leave
    undetermined). None disables the prior.

    ``g_sensitivity``: also fit the gyro's g-sensitivity ``G`` (9 parameters, °/s/g, ``w_meas = K w +
    b + G a``; off by default), only when the data excite it (:func:`benchtool.fit.common.g_sensitivity_excitation`:
    rests in at least 6 orientations whose gravity directions span all three axes, or tracks
    reaching 4 g, the paper's condition); otherwise a note says why it was not fitted. The result's
    ``extra["g_sensitivity"]`` holds ``G_dps_per_g`` and ``sigma_dps_per_g`` (3x3) and the
    excitation figures; ``extra["covariance_full"]`` the 21x21 covariance (``covariance`` stays the
    12x12 block of bias, scale and cross). ``prior_g_sigma``: a wide zero-mean prior on G ("auto":
    :func:`prior_g_sigma_for` the data's sensor, ten times its datasheet figure, 0.5 °/s/g on the
    ADIS16405; 1 °/s/g for an imported IMU, said in the notes)."""
    t0 = time.perf_counter()
    inst = data.bias_instability_dps if bias_instability_dps is None else float(bias_instability_dps)
    wander = 0.5 * data.bias_instability_dps if wander_dps is None else float(wander_dps)
    _require_equations(data, min_tracks)
    sensor = getattr(data, "sensor", None)  # whose datasheet the named priors are (None: an imported IMU)
    prior_scale_sigma, prior_cross_sigma = default_priors(sensor, prior_scale_sigma, prior_cross_sigma)
    notes = []
    exc = None
    if g_sensitivity:
        exc = g_sensitivity_excitation(data)
        if not exc["excited"]:
            notes.append(f"g-sensitivity not fitted: {exc['reason']}")
    use_g = bool(g_sensitivity and exc["excited"])
    if isinstance(prior_g_sigma, str):
        if prior_g_sigma != "auto":
            raise ValueError(f"prior_g_sigma must be a number, None or 'auto', not {prior_g_sigma!r}")
        prior_g_sigma, g_source = prior_g_sigma_for(sensor)
        if use_g and sensor is None:  # the wide one: no datasheet to name
            notes.append(f"g-sensitivity prior ±{prior_g_sigma:g} °/s/g 1σ ({g_source})")
    prob = _Problem(data, wander, g_sensitivity=use_g)
    npar = prob.n_par
    _set_priors(prob, use_g, prior_scale_sigma, prior_cross_sigma, prior_g_sigma)
    theta = pack(data.static.gyro_mean_dps, np.zeros(3), np.zeros((3, 3)))
    if use_g:
        theta = np.concatenate([theta, np.zeros(9)])
    theta, J, it, converged = _gauss_newton(prob, theta, max_iter)
    if not converged:
        notes.append(f"Gauss-Newton stopped after {it} iterations without full convergence")
    H, cov, chi2, dof, red, scaled = _covariance(prob, theta, J, scale_covariance, notes)
    names = FULL_PARAM_NAMES[:npar]
    notes.append(prior_note(prior_scale_sigma, prior_cross_sigma, sensor))
    prior_fraction = _prior_share(prob, cov, names, prior_scale_sigma, prior_cross_sigma, notes, sensor)
    sig_marg, sig_data = _sigmas_of_data(prob, H, cov, red, scaled, inst)
    full_cov = cov.copy()
    full_cov[:3, :3] += inst ** 2 * np.eye(3)
    stat_cov = cov[:12, :12].copy()
    cov = full_cov[:12, :12].copy()
    b, s, c = unpack(theta[:12])
    bs, ss, cs = sigmas_from_cov(cov)
    trs = _track_report(data, prob, theta)
    _instability_note(notes, data, inst, stat_cov, bias_instability_dps)
    extra = {"statistical_covariance": stat_cov, "wander_allowance_dps": wander,
             "bias_groups": prob.bias_names, "covariance_scaled": scaled, "prior_fraction": prior_fraction,
             "sigma_data": {n: float(v) for n, v in zip(names, sig_data)},
             "sigma_data_marginal": {n: float(v) for n, v in zip(names, sig_marg)},
             "prior_sigma": {names[i]: float(prob.prior_sig[k]) for k, i in enumerate(prob.prior_idx)},
             "prior": prior_name(prior_scale_sigma, prior_cross_sigma, sensor)}
    if g_sensitivity:
        _g_sensitivity_report(extra, notes, theta, full_cov, names, use_g, exc)
    return FitResult("3d", b, bs, s, ss, c, cs, cov, trs, data.temperature_c, chi2, dof,
                     time.perf_counter() - t0, list(data.notes) + notes, it, extra)
