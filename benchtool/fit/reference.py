"""Self-calibration of the reference sensors (magnetometer and accelerometer) from the session itself.

The gyro fit compares each track's integrated rotation with the change of attitude between its two
rests, and those attitudes come from the accelerometer (gravity) and the magnetometer (the field):
their own errors are calibrated first, from the same session's data.

Magnetometer
    :func:`mag_ellipsoid_fit`: hard and soft iron from the session's field samples, a least-squares
    ellipsoid (the general quadric), ``ok=False`` and an identity calibration when the directions
    cover too little of the sphere or the result is implausible.

Accelerometer
    :func:`accel_bias_from_rests`: the bias alone, from |g| = 1 and a constant dip over rests in
    several orientations (a paper-style session); :func:`accel_calibration_from_rests`: bias,
    scale and symmetric misalignment (levels "full", "scale", "bias" by the number of distinct
    poses), jointly with the field's dip and rotation into the accelerometer frame when the dip is
    the same at every rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..so3 import _unit, exp_so3, log_so3, right_jacobian, skew


# --- self-calibration of the reference sensors from the session itself -----------------------------


@dataclass
class MagCalibration:
    """Magnetometer hard and soft iron from an ellipsoid fit: ``m_cal = soft_inv @ (m - hard_iron)``
    lies on a sphere of radius ``field_gauss``. ``soft_inv`` is symmetric (no rotation: the
    field's frame stays the sensor's)."""

    hard_iron_gauss: np.ndarray
    soft_inv: np.ndarray
    field_gauss: float
    rms_gauss: float  # residual of |m_cal| about field_gauss
    coverage: float  # smallest eigenvalue of the scatter of field directions (0 .. 1/3)
    n: int
    ok: bool
    reason: str = ""
    # 1-sigma of the hard iron and of soft_inv's entries (from the fit's residual scatter)
    hard_iron_sigma_gauss: np.ndarray | None = None
    soft_inv_sigma: np.ndarray | None = None

    def apply(self, m: np.ndarray) -> np.ndarray:
        return (np.asarray(m, float) - self.hard_iron_gauss) @ self.soft_inv.T

    def to_dict(self) -> dict:
        L = lambda x: None if x is None else np.asarray(x, float).tolist()  # noqa: E731
        return {"hard_iron_gauss": self.hard_iron_gauss.tolist(), "soft_inv": self.soft_inv.tolist(),
                "field_gauss": self.field_gauss, "rms_gauss": self.rms_gauss, "coverage": self.coverage,
                "n": self.n, "ok": self.ok, "reason": self.reason,
                "hard_iron_sigma_gauss": L(self.hard_iron_sigma_gauss), "soft_inv_sigma": L(self.soft_inv_sigma)}


def _quadric_cal(p: np.ndarray, c0: np.ndarray, sc: float):
    """(hard iron, soft_inv with unit determinant) of the normalised quadric parameters p, or None."""
    Q = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    try:
        h = -np.linalg.solve(Q, p[6:])
    except np.linalg.LinAlgError:
        return None
    k = 1.0 + h @ Q @ h
    if k <= 0:
        return None
    w, V = np.linalg.eigh(Q / k)
    if np.any(w <= 0):
        return None
    S = V @ np.diag(np.sqrt(w)) @ V.T
    return c0 + sc * h, S / np.cbrt(np.linalg.det(S))


def _quadric_fit(m: np.ndarray):
    """(p, design matrix, centre, scale) of the general quadric ``x^T Q x + 2 u^T x = 1`` through the
    samples, centred and scaled (``x = (m - c0) / sc``), by least squares; None when degenerate."""
    n = m.shape[0]
    c0 = m.mean(axis=0)
    x = m - c0
    sc = float(np.sqrt(np.mean(np.sum(x * x, axis=1))))
    x = x / sc
    X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
    Dm = np.empty((n, 9))
    np.multiply(X, X, out=Dm[:, 0])
    np.multiply(Y, Y, out=Dm[:, 1])
    np.multiply(Z, Z, out=Dm[:, 2])
    np.multiply(X, 2 * Y, out=Dm[:, 3])
    np.multiply(X, 2 * Z, out=Dm[:, 4])
    np.multiply(Y, 2 * Z, out=Dm[:, 5])
    np.multiply(x, 2.0, out=Dm[:, 6:])
    # normal equations (the columns are O(1) after centring and scaling: well conditioned)
    try:
        p = np.linalg.solve(Dm.T @ Dm, Dm.sum(axis=0))
    except np.linalg.LinAlgError:
        return None
    return p, Dm, c0, sc


def _quadric_sigmas(cal: MagCalibration, p: np.ndarray, Dm: np.ndarray, c0: np.ndarray, sc: float) -> None:
    """``cal``'s hard iron and soft_inv sigmas: the parameter covariance of the linear quadric fit
    from its residual scatter, propagated by central differences (left None when degenerate)."""
    n = Dm.shape[0]
    try:
        e = Dm @ p - 1.0
        s2 = float(e @ e) / max(1, n - 9)
        cp = s2 * np.linalg.inv(Dm.T @ Dm)
        Jc = np.empty((12, 9))
        for j in range(9):
            hj = 1e-6 * max(1e-3, abs(p[j]))
            dp = np.zeros(9)
            dp[j] = hj
            a1, a2 = _quadric_cal(p + dp, c0, sc), _quadric_cal(p - dp, c0, sc)
            if a1 is None or a2 is None:
                raise np.linalg.LinAlgError
            Jc[:, j] = (np.concatenate([a1[0], a1[1].ravel()]) - np.concatenate([a2[0], a2[1].ravel()])) / (2 * hj)
        sd = np.sqrt(np.maximum(np.diag(Jc @ cp @ Jc.T), 0.0))
        cal.hard_iron_sigma_gauss = sd[:3]
        cal.soft_inv_sigma = sd[3:].reshape(3, 3)
    except np.linalg.LinAlgError:
        pass


def mag_ellipsoid_fit(m: np.ndarray, *, min_coverage: float = 0.02, max_hard_gauss: float = 0.3,
                      max_soft: float = 0.15, sigmas: bool = True) -> MagCalibration:
    """Least-squares ellipsoid through field samples (N, 3): the general quadric
    ``x^T Q x + 2 u^T x = 1`` (9 linear unknowns), centre ``-Q^-1 u``, shape ``Q`` -> symmetric
    square root. Needs samples over a good part of the sphere of directions (``coverage``);
    returns ``ok=False`` (and an identity calibration) when the fit is not trustworthy."""
    m = np.asarray(m, float)
    n = m.shape[0]
    ident = MagCalibration(np.zeros(3), np.eye(3), float(np.median(np.linalg.norm(m, axis=1))) if n else float("nan"),
                           float("nan"), 0.0, n, False)
    if n < 50:
        ident.reason = "too few samples"
        return ident
    fit = _quadric_fit(m)
    if fit is None:
        ident.reason = "degenerate samples"
        return ident
    p, Dm, c0, sc = fit
    Q = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    u = p[6:]
    try:
        h = -np.linalg.solve(Q, u)
    except np.linalg.LinAlgError:
        ident.reason = "degenerate quadric"
        return ident
    k = 1.0 + h @ Q @ h
    w, V = np.linalg.eigh(Q / k)
    if k <= 0 or np.any(w <= 0):
        ident.reason = "not an ellipsoid"
        return ident
    S = V @ np.diag(np.sqrt(w)) @ V.T  # |S (x - h)| = 1 in normalised units
    hard = c0 + sc * h
    soft_inv = S / np.cbrt(np.linalg.det(S))  # unit determinant: keeps the field's size
    mc = (m - hard) @ soft_inv.T
    r = np.linalg.norm(mc, axis=1)
    B = float(np.mean(r))
    dirs = mc / r[:, None]
    dm = dirs.mean(axis=0)
    coverage = float(np.linalg.eigvalsh(dirs.T @ dirs / n - np.outer(dm, dm))[0])
    cal = MagCalibration(hard, soft_inv, B, float(np.std(r)), coverage, n, True)
    if sigmas:  # (not needed by a trial fit)
        _quadric_sigmas(cal, p, Dm, c0, sc)
    if coverage < min_coverage:
        cal.ok, cal.reason = False, f"field directions cover too little of the sphere (coverage {coverage:.3f})"
    elif np.linalg.norm(hard) > max_hard_gauss or np.abs(soft_inv - np.eye(3)).max() > max_soft:
        cal.ok, cal.reason = False, "implausibly large hard/soft iron"
    if not cal.ok:
        return MagCalibration(np.zeros(3), np.eye(3), cal.field_gauss, cal.rms_gauss, coverage, n, False, cal.reason)
    return cal


@dataclass
class AccelBias:
    """Accelerometer bias from still rests in several orientations: at rest ``|a - b| = 1 g`` and
    the angle between gravity and the (calibrated) field is the same everywhere (the dip)."""

    bias_g: np.ndarray
    sigma_g: np.ndarray
    dip_deg: float
    n_rests: int
    ok: bool
    reason: str = ""
    # the dip equations were used (False without a field, or when the dip was not constant)
    mag_used: bool = False
    dip_spread_deg: float = float("nan")  # largest |dip - common dip| over the rests of the dip equations
    note: str = ""  # why the field was left out (of some rests or all), when it was
    dip_resid_deg: np.ndarray | None = field(default=None, repr=False)  # per rest, dip - common dip
    dip_rests: np.ndarray | None = field(default=None, repr=False)  # the rests whose dip was used

    def to_dict(self) -> dict:
        return {"bias_g": self.bias_g.tolist(), "sigma_g": self.sigma_g.tolist(), "dip_deg": self.dip_deg,
                "n_rests": self.n_rests, "ok": self.ok, "reason": self.reason, "mag_used": self.mag_used,
                "dip_spread_deg": self.dip_spread_deg, "note": self.note,
                "dip_rests_left_out": ([int(i) for i in np.flatnonzero(~self.dip_rests)]
                                       if self.dip_rests is not None else [])}


def accel_bias_from_rests(accel: np.ndarray, mag: np.ndarray | None, accel_sigma_g: np.ndarray,
                          mag_sigma_gauss: np.ndarray | None = None, *, max_sigma_g: float = 0.005,
                          max_bias_g: float = 0.1, iterations: int = 8, dip_tol_deg: float = 0.5,
                          dip_rests=None) -> AccelBias:
    """Gauss-Newton for (bias, dip) from rest means (n, 3); the dip equations are used when ``mag``
    is given and the field's dip is the same at every rest (of the rests ``dip_rests``, a boolean
    mask, when given: those known to read the session's one field). ``ok=False`` (zero bias) when the
    orientations do not determine the bias to ``max_sigma_g``.

    The dip is a property of the field at the bench, not of the accelerometer: a magnet put near
    the bench during the session (that stays), or a hard iron the self-calibration did not remove,
    makes it differ between rests, and the joint fit would then bend the gravity reference (the
    bias) to make the dips agree (20 mg off and tracks refused with "|g| = 1.05 g" at a 60 mgauss
    magnet). So when the joint fit leaves any rest's dip more than ``dip_tol_deg`` from the common
    one, the field is left out and the bias comes from |g| = 1 alone (``mag_used`` False, ``note``
    says why); a constant magnetic offset cannot corrupt the gravity reference."""
    kw = dict(max_sigma_g=max_sigma_g, max_bias_g=max_bias_g, iterations=iterations)
    joint = _accel_bias_fit(accel, mag, accel_sigma_g, mag_sigma_gauss, dip_rests=dip_rests, **kw)
    if mag is None or not math.isfinite(joint.dip_spread_deg) or joint.dip_spread_deg <= dip_tol_deg:
        return joint
    first = joint.dip_spread_deg
    # a few rests disturbed (a magnet near one rest, a field that changed for a minority): leave
    # their dip out, one at a time, while a majority of at least 3 rests remains whose dips agree
    n = len(joint.dip_resid_deg)
    fit = joint
    while fit.dip_spread_deg > dip_tol_deg:
        keep = fit.dip_rests.copy()
        if keep.sum() - 1 < max(3, n // 2 + 1):
            break
        keep[np.flatnonzero(keep)[np.argmax(np.abs(fit.dip_resid_deg[keep]))]] = False
        fit = _accel_bias_fit(accel, mag, accel_sigma_g, mag_sigma_gauss, dip_rests=keep, **kw)
    if fit.dip_spread_deg <= dip_tol_deg and fit.ok:
        out = [int(i) for i in np.flatnonzero(~fit.dip_rests)]
        fit.note = (f"the field's dip at {len(out)} of the {n} rests differs from the others' by up to {first:.2f}° "
                    f"(a magnet near the bench?): their dip left out of the bias")
        return fit
    grav = _accel_bias_fit(accel, None, accel_sigma_g, None, **kw)
    grav.dip_spread_deg = first
    why = (f"the field's dip differs by up to {first:.2f}° between the rests (a magnet near the "
           f"bench, or iron on the mount)")
    if grav.ok:
        grav.note = f"{why}: bias from |g| = 1 alone, the magnetometer left out"
    else:
        grav.reason = f"{grav.reason}; {why}, so the field cannot help"
    return grav


def _accel_bias_fit(accel: np.ndarray, mag: np.ndarray | None, accel_sigma_g: np.ndarray,
                    mag_sigma_gauss: np.ndarray | None = None, *, max_sigma_g: float = 0.005,
                    max_bias_g: float = 0.1, iterations: int = 8, dip_rests=None) -> AccelBias:
    """:func:`accel_bias_from_rests`'s Gauss-Newton, with the dip equations whenever ``mag`` is given
    (of the rests ``dip_rests``, a boolean mask, all by default). ``dip_resid_deg``: each rest's dip
    minus the common one."""
    a = np.asarray(accel, float)
    n = a.shape[0]
    keep = np.ones(n, bool) if dip_rests is None else np.asarray(dip_rests, bool)
    sa = np.broadcast_to(np.asarray(accel_sigma_g, float), (n,))
    use_mag = mag is not None
    if use_mag:
        mu = _unit(np.asarray(mag, float))
        sm = np.broadcast_to(np.asarray(mag_sigma_gauss if mag_sigma_gauss is not None else 0.0, float), (n,))
        bn = np.linalg.norm(np.asarray(mag, float), axis=1)
    p = np.zeros(4)
    if use_mag:
        p[3] = float(np.median(np.arcsin(np.clip(-(mu * _unit(a)).sum(axis=1), -1, 1))[keep]))
    fail = AccelBias(np.zeros(3), np.full(3, np.inf), float("nan"), n, False)
    if n < 3:
        fail.reason = "fewer than 3 rests"
        return fail
    J = None
    for _ in range(iterations):
        v = a - p[:3]
        nv = np.linalg.norm(v, axis=1)
        u = v / nv[:, None]
        r1 = (nv - 1.0) / sa
        J1 = np.zeros((n, 4))
        J1[:, :3] = -u / sa[:, None]
        rs, Js = [r1], [J1]
        if use_mag:
            s = -(u * mu).sum(axis=1)
            sd = np.hypot(sa / nv, sm / bn)
            ang = np.arcsin(np.clip(s, -1, 1))
            cosang = np.sqrt(np.maximum(1e-12, 1 - s * s))
            # d s / d b = -(d u / d b)^T mu ... d u / d b = -(I - u u^T) / |v|
            du_db = ((mu - (u * mu).sum(axis=1)[:, None] * u) / nv[:, None])  # = -(d(-s)/db) sign below
            J2 = np.zeros((n, 4))
            J2[:, :3] = (du_db / cosang[:, None]) / sd[:, None]
            J2[:, 3] = -1.0 / sd
            rs.append(np.where(keep, (ang - p[3]) / sd, 0.0))
            Js.append(J2 * keep[:, None])
        r = np.concatenate(rs)
        J = np.concatenate(Js)
        if not use_mag:
            J = J[:, :3]
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        if use_mag:
            p += step
        else:
            p[:3] += step
        if np.max(np.abs(step[:3])) < 1e-8:
            break
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        fail.reason = "orientations do not determine the bias"
        return fail
    sig = np.sqrt(np.maximum(np.diag(cov)[:3], 0.0))
    res = AccelBias(p[:3].copy(), sig, math.degrees(p[3]) if use_mag else float("nan"), n, True, mag_used=use_mag)
    if use_mag:
        u = _unit(a - p[:3])
        res.dip_resid_deg = np.degrees(np.arcsin(np.clip(-(u * mu).sum(axis=1), -1, 1)) - p[3])
        res.dip_spread_deg = float(np.abs(res.dip_resid_deg[keep]).max())
        res.dip_rests = keep.copy()
    if not np.all(np.isfinite(sig)) or sig.max() > max_sigma_g:
        res.ok, res.reason = False, f"orientations do not determine the bias (sigma {sig.max() * 1e3:.1f} mg)"
    elif np.linalg.norm(res.bias_g) > max_bias_g:
        res.ok, res.reason = False, f"implausible bias {np.linalg.norm(res.bias_g) * 1e3:.0f} mg"
    if not res.ok:
        res.bias_g = np.zeros(3)
    return res


# --- accelerometer scale and misalignment from many rests (the constant-|g| constraint) ------------

ACCEL_LEVELS = ("bias", "scale", "full")
ACCEL_LEVEL_MIN_POSES = {"bias": 3, "scale": 6, "full": 9}
ACCEL_CROSS_IDX = ((0, 1), (0, 2), (1, 2))  # the symmetric off-diagonal pairs


@dataclass
class AccelCalibration:
    """Accelerometer bias, scale and (symmetric) misalignment from the rests.

    Measurement model (the gyro's convention): ``a_meas = M a_true + bias``, ``M = I + diag(scale)
    + cross`` with ``cross`` symmetric (zero diagonal); the correction is ``a_cal = M^-1 (a_meas -
    bias)``. The constant-|g| constraint determines M only up to a rotation; the symmetric choice
    keeps the calibrated frame closest to the accelerometer's own (polar decomposition: the frame
    is the raw accelerometer's, rotated by the antisymmetric part of its misalignment, which no
    static test can see). The gyro fit then gives the gyro's errors relative to this frame.

    With a magnetometer the constant dip (angle between gravity and the field) also enters, with
    the rotation ``mag_rotation`` that maps the (hard/soft-iron calibrated) field into this frame.
    ``level``: "full" (bias, scale, misalignment: 9 parameters), "scale" (bias and scale: 6) or
    "bias" (3). ``sys_sigma_g``: per-axis allowance for what remains at each rest (the scatter of
    |a_cal| about 1 g beyond the noise, ``excess_sigma_g``, and the parameters' own uncertainty,
    :meth:`rest_jacobians` and :attr:`cov` for that one in full)."""

    level: str
    bias_g: np.ndarray
    M: np.ndarray
    cov: np.ndarray  # over the fitted parameters (order of ``names``)
    names: list
    bias_sigma_g: np.ndarray
    scale_sigma: np.ndarray
    cross_sigma: np.ndarray  # (3, 3) symmetric, zero diagonal (NaN where not fitted)
    n_rests: int
    n_poses: int
    rms_g: float  # RMS of |a_cal| - 1 over the rests
    sys_sigma_g: float
    chi2: float
    dof: int
    dip_deg: float = float("nan")
    mag_rotation: np.ndarray | None = None
    mag_rotation_sigma_deg: np.ndarray | None = None
    ok: bool = True
    reason: str = ""
    notes: list = field(default_factory=list)
    excess_sigma_g: float = 0.0  # the part of sys_sigma_g beyond the parameters' own uncertainty

    @property
    def scale(self) -> np.ndarray:
        return np.diag(self.M) - 1.0

    @property
    def cross(self) -> np.ndarray:
        return self.M - np.diag(np.diag(self.M))

    def apply(self, a: np.ndarray) -> np.ndarray:
        """Calibrated specific force ``M^-1 (a - bias)`` of (..., 3) vectors."""
        return np.linalg.solve(self.M, (np.asarray(a, float) - self.bias_g).reshape(-1, 3).T).T.reshape(np.shape(a))

    def apply_mag(self, m: np.ndarray) -> np.ndarray:
        """Field vectors (already hard/soft-iron corrected) rotated into the calibrated accelerometer frame."""
        if self.mag_rotation is None:
            return np.asarray(m, float)
        return np.asarray(m, float) @ self.mag_rotation.T

    def rest_jacobians(self, accel_cal: np.ndarray, mag_cal: np.ndarray | None = None) -> tuple:
        """(Da, Dm), each (n, 3, len(names)): how an error of the parameters (their order in
        :attr:`names`, covariance :attr:`cov`) moves the calibrated accelerometer vectors
        ``accel_cal`` (n, 3: ``M^-1 (a - bias)``) and field vectors ``mag_cal`` (n, 3, rotated by
        :attr:`mag_rotation`; zeros when None). The parameters are estimated once for the session
        from its rests, so their errors move every rest alike: they do not average down with the
        rests' length or number."""
        v = np.asarray(accel_cal, float).reshape(-1, 3)
        n = v.shape[0]
        Mi = np.linalg.inv(self.M)
        D = np.zeros((n, 3, len(self.names)))
        Dm = np.zeros_like(D)
        col = {nm: j for j, nm in enumerate(self.names)}
        for ax in range(3):  # d(M^-1 (a - b)) = -M^-1 (db + dM v)
            D[:, :, col[f"bias_{'xyz'[ax]}"]] = -Mi[:, ax]
            if f"scale_{'xyz'[ax]}" in col:
                D[:, :, col[f"scale_{'xyz'[ax]}"]] = -Mi[:, ax][None] * v[:, ax:ax + 1]
        for i, j in ACCEL_CROSS_IDX:
            nm = f"cross_{'xyz'[i]}{'xyz'[j]}"
            if nm in col:  # the symmetric pair M[i, j] = M[j, i]
                D[:, :, col[nm]] = -(Mi[:, i][None] * v[:, j:j + 1] + Mi[:, j][None] * v[:, i:i + 1])
        if mag_cal is not None and self.mag_rotation is not None and "mag_rot_x" in col:
            # exp(p + d) = exp(Jl d) exp(p): the field turns by Jl d, d m = -[m]x Jl d
            Jl = right_jacobian(log_so3(self.mag_rotation)).T
            m = np.asarray(mag_cal, float).reshape(-1, 3)
            k = col["mag_rot_x"]
            Dm[:, :, k:k + 3] = -np.einsum("nij,jk->nik", skew(m), Jl)
        return D, Dm

    def to_dict(self) -> dict:
        L = lambda x: None if x is None else np.asarray(x, float).tolist()  # noqa: E731
        return {"level": self.level, "bias_g": L(self.bias_g), "bias_sigma_g": L(self.bias_sigma_g),
                "scale": L(self.scale), "scale_sigma": L(self.scale_sigma), "cross": L(self.cross),
                "cross_sigma": L(self.cross_sigma), "n_rests": self.n_rests, "n_poses": self.n_poses,
                "rms_g": self.rms_g, "sys_sigma_g": self.sys_sigma_g, "chi2": self.chi2, "dof": self.dof,
                "dip_deg": self.dip_deg, "mag_rotation": L(self.mag_rotation),
                "mag_rotation_sigma_deg": L(self.mag_rotation_sigma_deg), "ok": self.ok, "reason": self.reason,
                "parameters": list(self.names), "covariance": L(self.cov), "notes": list(self.notes)}


def _accel_unpack(p: np.ndarray, level: str):
    b = p[:3]
    M = np.eye(3)
    k = 3
    if level in ("scale", "full"):
        M = M + np.diag(p[3:6])
        k = 6
    if level == "full":
        for (i, j), v in zip(ACCEL_CROSS_IDX, p[6:9]):
            M[i, j] = M[j, i] = v
        k = 9
    return b, M, k


def _accel_residuals(p, level, a, sa, mu, sd, use_mag):
    b, M, k = _accel_unpack(p, level)
    v = np.linalg.solve(M, (a - b).T).T
    nv = np.linalg.norm(v, axis=1)
    r = [(nv - 1.0) / sa]
    if use_mag:
        dip = p[k]
        P = exp_so3(p[k + 1:k + 4])
        w = mu @ P.T
        s = np.clip(-(v / nv[:, None] * w).sum(axis=1), -1.0, 1.0)
        d = (np.arcsin(s) - dip) / sd
        r.append(d[np.isfinite(sd)])  # NaN: a rest whose dip is left out
    return np.concatenate(r)


def accel_calibration_from_rests(accel: np.ndarray, accel_sigma_g, mag: np.ndarray | None = None,
                                 mag_sigma_gauss=None, *, n_poses: int | None = None, level: str = "auto",
                                 max_param_sigma: float = 0.003, max_bias_sigma_g: float = 0.005,
                                 max_bias_g: float = 0.5, max_error: float = 0.2,
                                 iterations: int = 30, dip_tol_deg: float = 0.5,
                                 dip_rests=None) -> AccelCalibration:
    """:func:`_accel_calibration` (see there), jointly with the field's constant dip (of the rests
    ``dip_rests``, a boolean mask, when given: those known to read the session's one field) only
    when the dip is constant: when the joint calibration leaves any rest's dip more than ``dip_tol_deg``
    from the common one, or fails where |g| alone succeeds, the field is not the same at every
    rest (a magnet near the bench that stays, iron on the mount) and the calibration is the one
    from |g| alone, with a note: a magnetic offset cannot bend the gravity reference (as in
    :func:`accel_bias_from_rests`)."""
    kw = dict(n_poses=n_poses, level=level, max_param_sigma=max_param_sigma, max_bias_sigma_g=max_bias_sigma_g,
              max_bias_g=max_bias_g, max_error=max_error, iterations=iterations)
    joint = _accel_calibration(accel, accel_sigma_g, mag, mag_sigma_gauss, dip_rests=dip_rests, **kw)
    if mag is None:
        return joint
    dm = slice(None) if dip_rests is None else np.asarray(dip_rests, bool)
    spread = float("nan")
    if joint.ok and joint.mag_rotation is not None and math.isfinite(joint.dip_deg):
        u = _unit(joint.apply(np.asarray(accel, float)))
        w = _unit(joint.apply_mag(np.asarray(mag, float)))
        ang = np.degrees(np.arcsin(np.clip(-(u * w).sum(axis=1), -1.0, 1.0)))
        spread = float(np.abs(ang - joint.dip_deg)[dm].max())
        if spread <= dip_tol_deg:
            return joint
    grav = _accel_calibration(accel, accel_sigma_g, None, None, **kw)
    rank = {"none": 0, "bias": 1, "scale": 2, "full": 3}
    if not grav.ok or (not math.isfinite(spread) and rank.get(grav.level, 0) <= rank.get(joint.level, 0)):
        return joint
    why = (f"the field's dip differs by up to {spread:.2f}° between the rests" if math.isfinite(spread)
           else f"with the field's dip the calibration failed ({joint.reason or joint.level})")
    grav.notes.append(f"{why} (a magnet near the bench, or iron on the mount): calibrated from |g| = 1 alone, "
                      f"the magnetometer left out")
    return grav


def _accel_calibration(accel: np.ndarray, accel_sigma_g, mag: np.ndarray | None = None,
                       mag_sigma_gauss=None, *, n_poses: int | None = None, level: str = "auto",
                       max_param_sigma: float = 0.003, max_bias_sigma_g: float = 0.005,
                       max_bias_g: float = 0.5, max_error: float = 0.2,
                       iterations: int = 30, dip_rests=None) -> AccelCalibration:
    """Fit the accelerometer's bias, scale and symmetric misalignment to rest means (n, 3) by the
    constant-|g| constraint (and, with ``mag`` (n, 3), calibrated field means, the constant dip
    and the field's rotation into the accelerometer frame). Levels (``level="auto"``): "full"
    with at least 9 distinct poses (``n_poses``), "scale" with at least 6, else "bias"; a level
    whose parameters come out poorly determined (sigma above ``max_param_sigma`` for scale and
    misalignment, ``max_bias_sigma_g`` for the bias) or implausible falls back to the next lower
    one. Levenberg-Marquardt on whitened residuals, numerical Jacobian; the covariance is scaled
    by the reduced chi-square when that exceeds 1 (real accelerometers are not exactly linear).
    ``dip_rests``: the rests whose dip enters (a boolean mask; all by default)."""
    a = np.asarray(accel, float)
    n = a.shape[0]
    sa = np.broadcast_to(np.asarray(accel_sigma_g, float), (n,)).copy()
    npose = n if n_poses is None else int(n_poses)
    use_mag = mag is not None
    if use_mag:
        mraw = np.asarray(mag, float)
        bn = np.linalg.norm(mraw, axis=1)
        mu = mraw / bn[:, None]
        sm = np.broadcast_to(np.asarray(mag_sigma_gauss if mag_sigma_gauss is not None else 0.0, float), (n,))
        sd = np.hypot(sa / np.linalg.norm(a, axis=1), sm / bn)
        if dip_rests is not None:  # the dip equations of those rests alone
            dm = np.asarray(dip_rests, bool)
            mu = np.where(dm[:, None], mu, np.nan)
            sd = np.where(dm, sd, np.nan)
    else:
        mu = sd = None
    if level == "auto":
        cands = [lv for lv in ("full", "scale", "bias") if npose >= ACCEL_LEVEL_MIN_POSES[lv]]
    else:
        if level not in ACCEL_LEVELS:
            raise ValueError(f"level must be auto or one of {ACCEL_LEVELS}")
        cands = [level]
    why = []
    for lv in cands:
        cal = _accel_fit_level(lv, a, sa, mu, sd, use_mag, iterations)
        cal.n_poses = npose
        prob = _accel_check(cal, max_param_sigma, max_bias_sigma_g, max_bias_g, max_error)
        if prob is None:
            if why:
                cal.notes.append("; ".join(why))
            return cal
        why.append(f"{lv}: {prob}")
    out = AccelCalibration("none", np.zeros(3), np.eye(3), np.zeros((0, 0)), [], np.full(3, np.inf),
                           np.full(3, np.nan), np.full((3, 3), np.nan), n, npose, float("nan"), 0.0, float("nan"), 0,
                           ok=False, reason="; ".join(why) if why else f"too few distinct poses ({npose})")
    return out


def _accel_check(cal: AccelCalibration, max_param_sigma, max_bias_sigma_g, max_bias_g, max_error) -> str | None:
    if not np.all(np.isfinite(cal.cov)):
        return "the poses do not determine the parameters"
    if cal.bias_sigma_g.max() > max_bias_sigma_g:
        return f"bias poorly determined (sigma {cal.bias_sigma_g.max() * 1e3:.1f} mg)"
    ps = np.concatenate([cal.scale_sigma[np.isfinite(cal.scale_sigma)],
                         cal.cross_sigma[np.isfinite(cal.cross_sigma) & ~np.eye(3, dtype=bool)]])
    if ps.size and ps.max() > max_param_sigma:
        return f"scale/misalignment poorly determined (sigma {ps.max():.4f})"
    if np.linalg.norm(cal.bias_g) > max_bias_g:
        return f"implausible bias {np.linalg.norm(cal.bias_g) * 1e3:.0f} mg"
    if np.abs(cal.M - np.eye(3)).max() > max_error:
        return "implausible scale or misalignment"
    return None


def _accel_start(k: int, a, mu, use_mag: bool) -> tuple[np.ndarray, list]:
    """(starting parameters, their names) for ``k`` accelerometer parameters (and the field's dip
    and rotation with ``use_mag``): the bias from a sphere through the means (linear), robust to
    large offsets; the dip the median over the rests."""
    n = a.shape[0]
    names = ["bias_x", "bias_y", "bias_z"] + (["scale_x", "scale_y", "scale_z"] if k >= 6 else []) \
        + (["cross_xy", "cross_xz", "cross_yz"] if k == 9 else [])
    p = np.zeros(k + (4 if use_mag else 0))
    # start: the bias from a sphere through the means (linear), robust to large offsets
    if n >= 4:
        A = np.column_stack([2 * a, np.ones(n)])
        sol, *_ = np.linalg.lstsq(A, (a * a).sum(axis=1), rcond=None)
        if np.all(np.isfinite(sol[:3])) and np.linalg.norm(sol[:3]) < 1.0:
            p[:3] = sol[:3]
    if use_mag:
        names += ["dip", "mag_rot_x", "mag_rot_y", "mag_rot_z"]
        v = a - p[:3]
        p[k] = float(np.nanmedian(np.arcsin(np.clip(-(_unit(v) * mu).sum(axis=1), -1, 1))))
    return p, names


def _levenberg_marquardt(f, p: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(p, residuals, Jacobian, cost) after Levenberg-Marquardt on the whitened residuals ``f(p)``,
    numerical (central-difference) Jacobian (steps relative to the first three parameters, the
    bias, and absolute for the others)."""

    def jac(q):
        r0 = f(q)
        J = np.empty((r0.size, q.size))
        for j in range(q.size):
            h = 1e-7 if j >= 3 else 1e-7 * max(1.0, abs(q[j]))
            e = np.zeros(q.size)
            e[j] = h
            J[:, j] = (f(q + e) - f(q - e)) / (2 * h)
        return r0, J

    r, J = jac(p)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iterations):
        H = J.T @ J
        g = J.T @ r
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        except np.linalg.LinAlgError:
            break
        cand = p + step
        rc = f(cand)
        cc = float(rc @ rc)
        if cc <= cost:
            p, cost = cand, cc
            r, J = jac(p)
            lam = max(lam / 10.0, 1e-12)
            if np.max(np.abs(step)) < 1e-10:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return p, r, J, cost


def _accel_param_allowance(p: np.ndarray, cov: np.ndarray, level: str, k: int, a, v) -> float:
    """The parameters' own uncertainty, as a per-axis error of each calibrated rest vector ``v``
    (RMS over the rests; 0 without a finite covariance)."""
    n = a.shape[0]
    par = 0.0
    if np.all(np.isfinite(cov)):
        # per-rest covariance trace of the calibrated vector from the parameter covariance
        Dm = np.empty((n, 3, k))
        for j in range(k):
            e = np.zeros(p.size)
            e[j] = 1e-6
            bp, Mp, _ = _accel_unpack(p + e, level)
            Dm[:, :, j] = (np.linalg.solve(Mp, (a - bp).T).T - v) / 1e-6
        C = cov[:k, :k]
        tr = np.einsum("nij,jk,nik->n", Dm, C, Dm)
        par = math.sqrt(max(0.0, float(np.mean(tr)) / 3.0))
    return par


def _accel_fit_level(level: str, a, sa, mu, sd, use_mag: bool, iterations: int) -> AccelCalibration:
    """One level's calibration: start, Levenberg-Marquardt, the covariance (scaled by the reduced
    chi-square when above 1), the sigmas and the per-rest allowance for what remains."""
    n = a.shape[0]
    k = {"bias": 3, "scale": 6, "full": 9}[level]
    p, names = _accel_start(k, a, mu, use_mag)
    f = lambda q: _accel_residuals(q, level, a, sa, mu, sd, use_mag)  # noqa: E731
    p, r, J, cost = _levenberg_marquardt(f, p, iterations)
    H = J.T @ J
    try:
        cov = np.linalg.inv(H)
        if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = np.full((p.size, p.size), np.inf)
    dof = r.size - p.size
    red = cost / dof if dof > 0 else float("nan")
    if np.isfinite(red) and red > 1.0:
        cov = cov * red
    sd_p = np.sqrt(np.maximum(np.diag(cov), 0.0)) if np.all(np.isfinite(cov)) else np.full(p.size, np.inf)
    b, M, _ = _accel_unpack(p, level)
    scale_sig = sd_p[3:6] if k >= 6 else np.full(3, np.nan)
    cross_sig = np.full((3, 3), np.nan)
    np.fill_diagonal(cross_sig, 0.0)
    if k == 9:
        for (i, j), v in zip(ACCEL_CROSS_IDX, sd_p[6:9]):
            cross_sig[i, j] = cross_sig[j, i] = v
    v = np.linalg.solve(M, (a - b).T).T
    nv = np.linalg.norm(v, axis=1)
    rms = float(np.sqrt(np.mean((nv - 1.0) ** 2)))
    excess = math.sqrt(max(0.0, float(np.mean((nv - 1.0) ** 2 - sa ** 2))))
    par = _accel_param_allowance(p, cov, level, k, a, v)
    cal = AccelCalibration(level, b.copy(), M, cov, names, sd_p[:3].copy(), scale_sig, cross_sig, n, n, rms,
                           math.hypot(excess, par), cost, int(dof), excess_sigma_g=excess)
    if use_mag:
        cal.dip_deg = math.degrees(p[k])
        cal.mag_rotation = exp_so3(p[k + 1:k + 4])
        cal.mag_rotation_sigma_deg = np.degrees(sd_p[k + 1:k + 4])
    return cal
