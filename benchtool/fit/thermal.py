"""Thermal calibration: a per-axis bias polynomial of temperature, from the still parts of a capture.

PX4 (``TC_G0_X{0..3}``, ``TC_G0_TREF``/``TMIN``/``TMAX``) and ArduPilot (``INS_TCAL1_*``) fit a
polynomial of each axis's bias against the temperature reading from a board left still while it
warms. We do the same from any capture whose still parts span a temperature range (a guided
session's warm-up, a heater sweep, a bare or imported recording) and say how well it is known.

Model (per axis ``i``, ``dT = T - reference_temp_c``, ``T`` clamped to ``[t_min_c, t_max_c]``)::

    bias_i(T) = sum_k coeffs[i][k] dT^k,   k = 0..order

What the fit is honest about
    * Still data only: 1 s blocks whose gyro and accelerometer scatter is at the noise floor and
      whose accelerometer mean does not move (a hand on the bench), away from motion by a block.
    * The bias wander (a correlated process, ~0.007 °/s over ~100 s on the ADIS16405): block means
      of ``block_s`` (the capture cut into at most ``MAX_BLOCKS``) are fitted by generalised least
      squares with the covariance ``sigma_w^2 k(t_i, t_j; tau) + diag(white_i)``: ``k`` the exact
      covariance of block means of a first-order Gauss-Markov process, ``white_i`` each block's
      white-noise variance (from its own scatter), ``sigma_w`` and ``tau`` estimated by restricted
      maximum likelihood (REML) from the residuals of the highest allowed order (never a datasheet prior). The coefficient covariance is that
      of the GLS under the widest noise model the data do not reject (REML likelihood ratio at
      95 %: one sweep tells the wander's correlation time poorly), so a 30-minute warm-up counts as a handful of independent wander samples, not as
      a million samples; the ±σ band at any temperature is ``sqrt(x(T)^T C x(T))``.
    * The 0.14 °C steps: block means of the reading (noise 0.07 °C dithers the steps); a span of
      fewer than ``MIN_DISTINCT_STEPS`` distinct steps limits the order.
    * Self-heating lag: while the unit warms, the die (whose temperature the bias follows) is
      warmer than the reading. The fit uses ``T_read + lag_s dT_read/dt`` with ``lag_s`` chosen by
      the data (least squares over a grid, 0..``MAX_LAG_S``); at rest the two agree.
    * The order (1 to 3): the one whose correction ``bias(T) - bias(reference)`` (what a profile
      applies) has the least expected squared error over the range, all axes together (variance
      plus squared bias against the highest order: :func:`_focused_order`); at most 1 below 5 °C
      of span and 2 below 10 °C; the reason is stated. (A 3σ significance test dropped a
      curvature of the datasheet's size on 19 °C warm-ups; Akaike's criterion kept noisy ones.)
    * The wander's correlation time: at most a third of the sweep (a slower one is an offset of
      the whole curve, and over a monotone warm-up would swallow the curve's shape).
    * Span < 10 °C: a warning. Evaluation outside the fitted range clamps to its ends and counts
      the clamped samples (callers warn); the polynomial is never extrapolated.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .. import BenchtoolError

MIN_SPAN_C = 10.0  # below this: a warning (common pitfall, PX4/ArduPilot users)
MIN_FIT_SPAN_C = 1.0  # below this there is no thermal model at all
MAX_BLOCKS = 120
BASE_BLOCK_S = 1.0
MAX_LAG_S = 40.0
LAG_GRID_S = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0, 40.0)
MIN_DISTINCT_STEPS = 8
SIGNIFICANCE = 3.0
LR95 = 3.84  # chi-square(1) 95 % quantile
X_SCALE_C = 10.0  # the design matrix uses dT / 10 °C (conditioning)
AXES = ("x", "y", "z")


@dataclass
class StillBlocks:
    """1 s blocks of the still parts: per-block means and white-noise variances of the means."""

    t_s: np.ndarray  # (m,) block centre times
    len_s: np.ndarray  # (m,) block lengths
    temp_c: np.ndarray  # (m,) mean reading
    dtemp_c_per_s: np.ndarray  # (m,) the reading's slope (smoothed)
    y: np.ndarray  # (m, 3) mean of the fitted quantity
    white_var: np.ndarray  # (m, 3) variance of each block mean from the white noise
    n: np.ndarray  # (m,) samples per block
    run: np.ndarray  # (m,) index of the still run the block belongs to (same orientation)


def _block_stats(x, bsz):
    """(mean, variance with ddof 1) of each block of ``bsz`` rows of ``x``: the one block sum serves
    both (the arithmetic of ``mean`` and ``var``, one pass fewer)."""
    nb = len(x) // bsz
    xb = x[: nb * bsz].reshape(nb, bsz, -1)
    mean = xb.sum(axis=1, keepdims=True) / bsz
    d = xb - mean
    return mean[:, 0], (d * d).sum(axis=1) / (bsz - 1)


def still_blocks(t_s: np.ndarray, gyro: np.ndarray, accel: np.ndarray, temp_c: np.ndarray, *,
                 quantity: np.ndarray | None = None, fs: float | None = None, mask: np.ndarray | None = None,
                 block_s: float = BASE_BLOCK_S, k: float = 5.0) -> StillBlocks:
    """Still 1 s blocks of a capture. ``quantity``: what is fitted (default the gyro); ``mask``:
    samples allowed (e.g. not saturated, inside the steps that are meant to be still)."""
    t_s = np.asarray(t_s, float)
    n = len(t_s)
    if fs is None:
        fs = (n - 1) / (t_s[-1] - t_s[0]) if n > 1 and t_s[-1] > t_s[0] else 1.0
    bsz = max(4, int(round(block_s * fs)))
    nb = n // bsz
    if nb < 3:
        raise BenchtoolError(f"only {n} samples: too short for a thermal fit")
    q = gyro if quantity is None else quantity
    ok_T = np.isfinite(temp_c)
    gm, gv = _block_stats(gyro, bsz)
    am, av = _block_stats(accel, bsz)
    qm, qv = (gm, gv) if q is gyro else (am, av) if q is accel else _block_stats(q, bsz)
    tm = t_s[: nb * bsz].reshape(nb, bsz).mean(axis=1)
    Tm = np.where(ok_T, temp_c, np.nan)[: nb * bsz].reshape(nb, bsz)
    Tmean = Tm.mean(axis=1)
    good = np.isfinite(Tmean)
    if mask is not None:
        good &= np.asarray(mask, bool)[: nb * bsz].reshape(nb, bsz).all(axis=1)
    dof = bsz - 1
    lim = 1.0 + k * math.sqrt(2.0 / dof)
    gs, as_ = gv.sum(axis=1), av.sum(axis=1)
    floor_g = np.quantile(gs[good], 0.1) if good.any() else np.inf
    floor_a = np.quantile(as_[good], 0.1) if good.any() else np.inf
    still = good & (gs <= floor_g * lim * 1.25) & (as_ <= floor_a * lim * 1.25)
    # the accelerometer mean does not jump between neighbouring blocks (not picked up and put down)
    sig_am = np.sqrt(np.maximum(floor_a / 3.0, 1e-12) / bsz)
    da = np.zeros(nb)
    da[1:] = np.abs(np.diff(am, axis=0)).max(axis=1)
    jump = da > k * math.sqrt(2.0) * sig_am
    still &= ~jump
    # a block next to a moving one is not trusted (a rest's edges)
    s2 = still.copy()
    s2[1:] &= still[:-1]
    s2[:-1] &= still[1:]
    still = s2
    # runs of consecutive still blocks with one orientation
    run = np.cumsum(np.concatenate([[1], (~still[:-1] | jump[1:]).astype(int)]))
    # the reading's slope: a linear fit over +-15 s of block means (through the 0.14 °C steps)
    W = max(2, int(round(15.0 / block_s)))
    Tf = np.where(np.isfinite(Tmean), Tmean, np.interp(tm, tm[np.isfinite(Tmean)], Tmean[np.isfinite(Tmean)])
                  if np.isfinite(Tmean).any() else 0.0)
    dT = _local_slope(tm, Tf, W)
    idx = np.flatnonzero(still)
    return StillBlocks(tm[idx], np.full(len(idx), bsz / fs), Tmean[idx], dT[idx], qm[idx],
                       qv[idx] / bsz, np.full(len(idx), bsz), run[idx])


def _local_slope(t: np.ndarray, y: np.ndarray, W: int) -> np.ndarray:
    """Least-squares slope of ``y(t)`` over a centred window of ``2W+1`` points (cumulative sums)."""
    n = len(t)
    t0 = t - t.mean()
    c = lambda a: np.concatenate([[0.0], np.cumsum(a)])  # noqa: E731
    S1, St, Sy, Stt, Sty = c(np.ones(n)), c(t0), c(y), c(t0 * t0), c(t0 * y)
    i = np.arange(n)
    lo, hi = np.clip(i - W, 0, n), np.clip(i + W + 1, 0, n)
    m = S1[hi] - S1[lo]
    st, sy, stt, sty = St[hi] - St[lo], Sy[hi] - Sy[lo], Stt[hi] - Stt[lo], Sty[hi] - Sty[lo]
    den = m * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (m * sty - st * sy) / den
    return np.where(den > 1e-12, s, 0.0)


def merge_blocks(b: StillBlocks, max_blocks: int = MAX_BLOCKS) -> StillBlocks:
    """Merge consecutive blocks of a run into at most about ``max_blocks`` (equal counts)."""
    m = len(b.t_s)
    g = max(1, int(math.ceil(m / max_blocks)))
    if g == 1:
        return b
    # group ids: within each run, consecutive groups of g
    key = np.zeros(m, np.int64)
    start = 0
    gid = 0
    for r in np.unique(b.run):
        idx = np.flatnonzero(b.run == r)
        k = np.arange(len(idx)) // g
        key[idx] = gid + k
        gid += int(k[-1]) + 1
        start += len(idx)
    w = b.n.astype(float)
    cnt = np.bincount(key, weights=w)

    def avg(x):
        x = np.asarray(x, float)
        if x.ndim == 1:
            return np.bincount(key, weights=w * x) / cnt
        return np.column_stack([np.bincount(key, weights=w * x[:, j]) / cnt for j in range(x.shape[1])])

    t0 = np.bincount(key, weights=b.t_s - b.len_s / 2, minlength=gid) * 0
    tmin = np.full(gid, np.inf)
    tmax = np.full(gid, -np.inf)
    np.minimum.at(tmin, key, b.t_s - b.len_s / 2)
    np.maximum.at(tmax, key, b.t_s + b.len_s / 2)
    del t0
    wv = np.column_stack([np.bincount(key, weights=w * w * b.white_var[:, j]) / cnt ** 2 for j in range(3)])
    run = np.zeros(gid, np.int64)
    run[key] = b.run
    return StillBlocks((tmin + tmax) / 2, tmax - tmin, avg(b.temp_c), avg(b.dtemp_c_per_s), avg(b.y), wv,
                       cnt.astype(np.int64), run)


def _gm_block_cov(tc: np.ndarray, L: np.ndarray, tau: float) -> np.ndarray:
    """Covariance (per unit variance) of the means over blocks [tc -+ L/2] of a stationary
    first-order Gauss-Markov process of correlation time ``tau`` (exact for non-overlapping blocks)."""
    a = L / (2.0 * tau)
    # mean over a block: integral of e^{-|s|/tau}; cross term for separated blocks:
    #   e^{-D/tau} sinh(a_i) sinh(a_j) / (a_i a_j)
    with np.errstate(over="ignore"):
        sh = np.where(a < 1e-6, 1.0, np.sinh(np.minimum(a, 300.0)) / np.maximum(a, 1e-300))
    D = np.abs(tc[:, None] - tc[None, :])
    # e^{-D/tau} sinh(a_i) sinh(a_j)/(a_i a_j), computed as exp(-D/tau + log sh_i + log sh_j)
    lsh = np.log(sh)
    K = np.exp(-D / tau + lsh[:, None] + lsh[None, :])
    x = L / tau
    diag = np.where(x < 1e-6, 1.0 - x / 3.0, 2.0 * (x - 1.0 + np.exp(-x)) / np.maximum(x * x, 1e-300))
    K[np.diag_indices_from(K)] = diag
    return K


def _gls(y, X, S):
    """(beta, cov, logdet, r^T S^-1 r) of the generalised least squares with covariance S."""
    Lc = np.linalg.cholesky(S)
    Xw = np.linalg.solve(Lc, X)
    yw = np.linalg.solve(Lc, y)
    A = Xw.T @ Xw
    cov = np.linalg.inv(A)
    beta = cov @ (Xw.T @ yw)
    r = yw - Xw @ beta
    return beta, cov, 2.0 * np.log(np.diag(Lc)).sum(), float(r @ r)


@dataclass
class NoiseModel:
    wander_sigma: float
    wander_tau_s: float
    loglik: float
    # the (sigma, tau) pairs the data do not reject (REML likelihood ratio, 95 %): the band uses
    # the widest of them, as the correlation time is poorly known from a single sweep
    plausible: list = field(default_factory=list)


def _tau_grid(L: np.ndarray, duration_s: float) -> np.ndarray:
    lo = max(float(np.median(L)) / 2.0, 1.0)
    hi = max(4.0 * duration_s, 8.0 * lo)
    return np.geomspace(lo, hi, 11)


class BlockCov:
    """The wander's block covariances (:func:`_gm_block_cov`) of one set of blocks, per tau, and
    their eigendecompositions, each computed once: the noise fits, the lag, the orders and the band
    of one thermal fit all ask for the same few taus of :func:`_tau_grid`."""

    def __init__(self, tc: np.ndarray, L: np.ndarray):
        self.tc, self.L = tc, L
        self._k: dict[float, np.ndarray] = {}
        self._eig: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def k(self, tau: float) -> np.ndarray:
        """The covariance per unit variance (shared: callers do not modify it)."""
        tau = float(tau)
        if tau not in self._k:
            self._k[tau] = _gm_block_cov(self.tc, self.L, tau)
        return self._k[tau]

    def eig(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """(eigenvalues floored at 0, eigenvectors) of :meth:`k`."""
        tau = float(tau)
        if tau not in self._eig:
            lam, Q = np.linalg.eigh(self.k(tau))
            self._eig[tau] = np.maximum(lam, 0.0), Q
        return self._eig[tau]

    def s(self, sigma: float, tau: float, white: np.ndarray) -> np.ndarray:
        """The block means' covariance: wander ``sigma``, ``tau`` and each block's white variance."""
        S = sigma ** 2 * self.k(tau)
        S[np.diag_indices_from(S)] += white
        return S


def fit_noise(Y: np.ndarray, X: np.ndarray, bc: BlockCov, white: np.ndarray,
              duration_s: float) -> list[NoiseModel]:
    """Restricted maximum-likelihood (REML) wander sigma and tau per column of ``Y`` (the polynomial ``X`` profiled
    out; the white noise of each column taken as its blocks' mean white variance, measured).
    The wander's covariance depends on tau only, so one eigendecomposition per tau of a grid
    (``bc``'s, shared by every call on the same blocks) serves every axis and every sigma (then a
    1-D search over sigma)."""
    from scipy.optimize import minimize_scalar

    m, na = Y.shape
    v = white.mean(axis=0)  # (na,)
    grid = [[] for _ in range(na)]
    for tau in _tau_grid(bc.L, duration_s):
        lam, Q = bc.eig(tau)
        Xt = Q.T @ X
        Yt = Q.T @ Y
        for i in range(na):
            yt = Yt[:, i]
            scale = max(float(np.var(Y[:, i])), float(v[i]), 1e-30)

            def nll(lv, yt=yt, i=i):
                d = math.exp(lv) * lam + v[i]
                w = 1.0 / d
                A = (Xt * w[:, None]).T @ Xt
                bvec = Xt.T @ (w * yt)
                beta = np.linalg.solve(A, bvec)
                r = yt - Xt @ beta
                # REML: + log|X^T S^-1 X| (the polynomial's degrees of freedom are not wander)
                return 0.5 * (float(np.log(d).sum()) + float((w * r * r).sum()) + float(np.linalg.slogdet(A)[1]))

            lo, hi = math.log(scale * 1e-6), math.log(scale * 10.0)
            res = minimize_scalar(nll, bounds=(lo, hi), method="bounded", options={"xatol": 0.02})
            grid[i].append((float(res.fun), math.sqrt(math.exp(res.x)), float(tau)))
    out = []
    for g in grid:
        # a wander slower than a third of the sweep is an offset of the whole curve (and, over a
        # monotone warm-up, a polynomial of temperature the wander would swallow): not a candidate
        best = min((x for x in g if x[2] <= duration_s / 3.0), default=min(g))
        # a wander slower than a third of the sweep is an offset of the whole curve: the level
        # (anchored on the calibration's own bias where applied) and not the shape
        ok = [(sg, tau) for f, sg, tau in g if 2.0 * (f - best[0]) <= LR95 and tau <= duration_s / 3.0]
        out.append(NoiseModel(best[1], best[2], -best[0], ok))
    return out


def _widest_cov(y, X, bc: BlockCov, white, nm: NoiseModel, Xeval: np.ndarray):
    """GLS coefficients under the REML noise model, and the coefficient covariance of the
    plausible noise model that gives the widest band over ``Xeval`` (mean variance)."""
    beta, cov, _, _ = _gls(y, X, bc.s(nm.wander_sigma, nm.wander_tau_s, white))
    wide = cov
    wv = float(np.einsum("nk,kl,nl->", Xeval, cov, Xeval))
    for sg, tau in nm.plausible:
        if (sg, tau) == (nm.wander_sigma, nm.wander_tau_s):
            continue
        try:
            c2 = _gls(y, X, bc.s(sg, tau, white))[1]
        except np.linalg.LinAlgError:
            continue
        v2 = float(np.einsum("nk,kl,nl->", Xeval, c2, Xeval))
        if v2 > wv:
            wide, wv = c2, v2
    return beta, wide


def _design(T, tref, order):
    d = (np.asarray(T, float) - tref) / X_SCALE_C
    return np.vander(d, order + 1, increasing=True)


@dataclass
class ThermalModel:
    """A fitted bias(T) model of one quantity (``gyro``: °/s, ``accel``: g) for three axes."""

    quantity: str
    unit: str
    reference_temp_c: float
    t_min_c: float
    t_max_c: float
    order: int
    coeffs: np.ndarray  # (3, order+1): bias = sum_k coeffs[i, k] (T - tref)^k
    cov: np.ndarray  # (3, order+1, order+1)
    order_reason: str = ""
    lag_s: float = 0.0
    wander_sigma: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wander_tau_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    residual_rms: np.ndarray = field(default_factory=lambda: np.zeros(3))
    blocks: int = 0
    still_s: float = 0.0
    warnings: list = field(default_factory=list)
    elapsed_s: float = 0.0
    points: StillBlocks | None = field(default=None, repr=False)  # the block means fitted (for figures)
    scale_tempco_per_c: np.ndarray | None = None
    scale_tempco_sigma_per_c: np.ndarray | None = None
    scale_note: str = ""
    scale_items: dict = field(default_factory=dict)  # the scale tempco's keys (benchtool/thermal_scale.py)

    @property
    def span_c(self) -> float:
        return self.t_max_c - self.t_min_c

    def clamp(self, T) -> tuple[np.ndarray, int]:
        """``T`` clamped to the fitted range, and how many values were outside it (nan -> ref)."""
        T = np.asarray(T, float)
        Tn = np.where(np.isfinite(T), T, self.reference_temp_c)
        out = int(np.count_nonzero((Tn < self.t_min_c) | (Tn > self.t_max_c)))
        return np.clip(Tn, self.t_min_c, self.t_max_c), out

    def _basis(self, T) -> np.ndarray:
        """(n, order+1) powers of (T - reference) at ``T`` clamped to the fitted range."""
        Tc, _ = self.clamp(np.atleast_1d(T))
        return np.vander(Tc - self.reference_temp_c, self.order + 1, increasing=True)

    def bias(self, T) -> np.ndarray:
        """(n, 3) bias at temperatures ``T`` (clamped to the fitted range: never extrapolated)."""
        return self._basis(T) @ self.coeffs.T

    def sigma(self, T) -> np.ndarray:
        """(n, 3) 1σ of the fitted bias at ``T`` (clamped)."""
        V = self._basis(T)
        return np.sqrt(np.maximum(np.einsum("nk,akl,nl->na", V, self.cov, V), 0.0))

    def sigma_delta(self, T, t_anchor_c: float) -> np.ndarray:
        """(n, 3) 1σ of ``bias(T) - bias(t_anchor_c)`` (the shape the profile's correction uses: the
        wander's level over the sweep cancels)."""
        V = self._basis(T) - self._basis(t_anchor_c)
        return np.sqrt(np.maximum(np.einsum("nk,akl,nl->na", V, self.cov, V), 0.0))

    def delta(self, T, t_anchor_c: float) -> np.ndarray:
        """bias(T) - bias(t_anchor_c): the thermal change relative to another calibration's temperature."""
        return self.bias(T) - self.bias(np.array([t_anchor_c]))

    # --- profile section ------------------------------------------------------------------------
    def to_section(self) -> dict:
        u = "dps" if self.quantity == "gyro" else "g"
        d = {
            "model": f"bias_{u}(T) = sum_k coeffs_{u}[axis][k] (T_c - reference_temp_c)^k, T clamped to "
                     f"[t_min_c, t_max_c] (never extrapolated); the fit's temperature is the reading + lag_s dT/dt",
            "reference_temp_c": float(self.reference_temp_c),
            "t_min_c": round(float(self.t_min_c), 3),
            "t_max_c": round(float(self.t_max_c), 3),
            "order": int(self.order),
            "order_reason": self.order_reason,
            f"coeffs_{u}": self.coeffs.tolist(),
            "cov": self.cov.tolist(),
            "lag_s": float(self.lag_s),
            f"wander_sigma_{u}": self.wander_sigma.tolist(),
            "wander_tau_s": self.wander_tau_s.tolist(),
            f"residual_rms_{u}": self.residual_rms.tolist(),
            "blocks": int(self.blocks),
            "still_s": round(float(self.still_s), 3),
            "warnings": list(self.warnings),
        }
        if self.scale_tempco_per_c is not None:
            d["scale_tempco_per_c"] = np.asarray(self.scale_tempco_per_c, float).tolist()
            d["scale_tempco_sigma_per_c"] = np.asarray(self.scale_tempco_sigma_per_c, float).tolist()
        d.update(self.scale_items)
        if self.scale_note:
            d["scale_note"] = self.scale_note
        return d

    @classmethod
    def from_section(cls, sec: dict, quantity: str = "gyro") -> "ThermalModel":
        u = "dps" if quantity == "gyro" else "g"
        c = np.asarray(sec[f"coeffs_{u}"], float)
        m = cls(quantity, "°/s" if quantity == "gyro" else "g", float(sec["reference_temp_c"]), float(sec["t_min_c"]),
                float(sec["t_max_c"]), int(sec["order"]), c, np.asarray(sec["cov"], float),
                str(sec.get("order_reason", "")), float(sec.get("lag_s", 0.0)))
        if "scale_tempco_per_c" in sec:
            m.scale_tempco_per_c = np.asarray(sec["scale_tempco_per_c"], float)
            m.scale_tempco_sigma_per_c = np.asarray(sec.get("scale_tempco_sigma_per_c", [math.nan] * 3), float)
        m.scale_items = {k: v for k, v in sec.items() if k.startswith("scale_tempco_") and k not in (
            "scale_tempco_per_c", "scale_tempco_sigma_per_c")}
        m.scale_note = str(sec.get("scale_note", ""))
        m.warnings = list(sec.get("warnings", []))
        return m

    def describe(self) -> str:
        u = self.unit
        lines = [f"{self.quantity} thermal model: order {self.order} ({self.order_reason}), "
                 f"fitted {self.t_min_c:.2f}..{self.t_max_c:.2f} °C (span {self.span_c:.2f} °C), reference "
                 f"{self.reference_temp_c:.2f} °C, {self.blocks} blocks of {self.still_s:.0f} s still data, "
                 f"reading lag {self.lag_s:.0f} s"]
        T = np.linspace(self.t_min_c, self.t_max_c, 3)
        b, s = self.bias(T), self.sigma(T)
        fmt = ".5f" if self.quantity == "gyro" else ".6f"
        for i, ax in enumerate(AXES):
            pts = ", ".join(f"{b[j, i]:{fmt}} ± {s[j, i]:{fmt}} {u} at {T[j]:.1f} °C" for j in range(3))
            lines.append(f"  {ax}: {pts}; wander {self.wander_sigma[i]:{fmt}} {u} (tau {self.wander_tau_s[i]:.0f} s)")
        if self.scale_note:
            lines.append(f"  scale tempco: {self.scale_note}")
        elif self.scale_tempco_per_c is not None:
            lines.append("  scale tempco " + ", ".join(
                f"{ax} {v * 1e6:.1f} ± {s_ * 1e6:.1f} ppm/°C" for ax, v, s_ in
                zip(AXES, self.scale_tempco_per_c, self.scale_tempco_sigma_per_c)))
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        return "\n".join(lines)


def _order_for_span(span: float) -> int:
    return 3 if span >= MIN_SPAN_C else (2 if span >= 5.0 else 1)


def _choose_lag(bm: StillBlocks, bc: BlockCov, tref: float, noise: list) -> float:
    """The reading's lag behind the die: the lag of a grid whose temperature ``T + lag dT/dt``
    fits best under the noise model estimated at lag 0 (-2 log L summed over the axes); kept at 0
    unless the best improves on it by more than 4 (the lag only matters while warming fast)."""
    if np.abs(bm.dtemp_c_per_s).max() * LAG_GRID_S[-1] < 0.05:
        return 0.0
    chol = [np.linalg.cholesky(bc.s(nm.wander_sigma, nm.wander_tau_s, bm.white_var[:, i]))
            for i, nm in enumerate(noise)]
    q = {}
    for lg in LAG_GRID_S:
        Te = bm.temp_c + lg * bm.dtemp_c_per_s
        X = _design(Te, tref, _order_for_span(float(np.ptp(Te))))
        tot = 0.0
        for i, Lc in enumerate(chol):
            Xw, yw = np.linalg.solve(Lc, X), np.linalg.solve(Lc, bm.y[:, i])
            r = yw - Xw @ np.linalg.lstsq(Xw, yw, rcond=None)[0]
            tot += float(r @ r)
        q[lg] = tot
    lg = min(q, key=q.get)
    return float(lg) if q[0.0] - q[lg] > 4.0 else 0.0


ORDER_RULE = "focused"


def _focused_order(fits: dict, Tgrid: np.ndarray, tref: float) -> int:
    """The order whose correction ``bias(T) - bias(tref)`` (what the profile applies, anchored on
    the calibration's own bias) has the least expected squared error over the range, summed over
    the axes (a focused information criterion, Claeskens & Hjort): for order ``o`` below the
    highest ``h``, the error is its variance plus its squared bias, estimated as the squared
    difference from order ``h`` less that difference's variance (``var_h - var_o`` for nested GLS
    fits), floored at 0; order ``h`` is unbiased."""
    h = max(fits)
    est = {}
    for o, per in fits.items():
        V = _design(Tgrid, tref, o) - _design(np.array([tref]), tref, o)
        Vh = _design(Tgrid, tref, h) - _design(np.array([tref]), tref, h)
        tot = 0.0
        for i, (beta, cov, _) in enumerate(per):
            bh, ch, _ = fits[h][i]
            d, v = V @ beta, np.einsum("nk,kl,nl->n", V, cov, V)
            dh, vh = Vh @ bh, np.einsum("nk,kl,nl->n", Vh, ch, Vh)
            tot += float((v + np.maximum((d - dh) ** 2 - np.maximum(vh - v, 0.0), 0.0)).mean())
        est[o] = tot
    return min(est, key=est.get)


def _order_cap(span: float, distinct: int, max_order: int) -> tuple[int, str]:
    """The highest order the data can carry, and why: a short span or few distinct 0.14 °C
    temperature steps cap it at 1, a span under MIN_SPAN_C at 2."""
    cap, why = max_order, "significance"
    if span < 5.0 or distinct < MIN_DISTINCT_STEPS:
        cap, why = 1, f"span {span:.1f} °C, {distinct} distinct 0.14 °C steps"
    elif span < MIN_SPAN_C:
        cap, why = min(cap, 2), f"span {span:.1f} °C < {MIN_SPAN_C:g} °C"
    return cap, why


def _fits_by_order(bm: StillBlocks, bc: BlockCov, Te: np.ndarray, tref: float, cap: int,
                   noise: list) -> tuple[dict, dict]:
    """The GLS fit of every order 1..cap, per axis ``(beta, cov, noise model)``, and Akaike's
    criterion of each order (relative to order 1)."""
    fits = {}
    aic = {1: 0.0}
    for o in range(1, cap + 1):
        X = _design(Te, tref, o)
        per = []
        for i in range(3):
            nm = noise[i]
            beta, cov, _, _ = _gls(bm.y[:, i], X, bc.s(nm.wander_sigma, nm.wander_tau_s, bm.white_var[:, i]))
            per.append((beta, cov, nm))
        fits[o] = per
        if o >= 2:
            # Akaike's criterion over the three axes (one order for all): the top coefficient's
            # chi-square sum_i t_i^2 against 2 per added coefficient
            chi2 = sum((p[0][o] / math.sqrt(p[1][o, o])) ** 2 for p in per)
            aic[o] = aic[o - 1] - chi2 + 2.0 * len(per)
    return fits, aic


def _choose_order(fits: dict, aic: dict, Tgrid: np.ndarray, tref: float, cap: int, max_order: int,
                  why: str) -> tuple[int, str]:
    """The model's order (by :data:`ORDER_RULE`) and the reason the model states for it."""
    if ORDER_RULE == "aic":
        order = min(aic, key=aic.get)
    else:
        order = _focused_order(fits, Tgrid, tref)
    crit = "Akaike's criterion" if ORDER_RULE == "aic" else "least expected error of the correction"
    if cap == max_order:
        reason = f"order {order} of 1..{cap} by {crit}"
    else:
        reason = f"limited to {cap} by {why}" + ("" if order == cap else f"; order {order} by {crit}")
    return order, reason


def fit_blocks(b: StillBlocks, *, quantity: str = "gyro", reference_temp_c: float = 34.0,
               max_order: int = 3, lag_s: float | None = None) -> ThermalModel:
    """Fit the thermal model to still blocks (see the module docstring)."""
    t0 = time.perf_counter()
    unit = "°/s" if quantity == "gyro" else "g"
    if len(b.t_s) < 6:
        raise BenchtoolError(f"only {len(b.t_s)} s of still data with a temperature: too little for a thermal fit")
    warnings = []
    bm = merge_blocks(b)
    # the lag: least squares (order 3 on the block means, all axes) over a grid of lags
    Tq = np.round(b.temp_c / 0.14)
    distinct = len(np.unique(Tq))
    duration = float(bm.t_s.max() - bm.t_s.min() + bm.len_s.max())
    span0 = float(np.ptp(bm.temp_c))
    bc = BlockCov(bm.t_s, bm.len_s)
    noise0 = fit_noise(bm.y, _design(bm.temp_c, reference_temp_c, _order_for_span(span0)), bc, bm.white_var,
                       duration)
    if lag_s is None:
        lag_s = _choose_lag(bm, bc, reference_temp_c, noise0)
    Te_all = b.temp_c + lag_s * b.dtemp_c_per_s
    Te = bm.temp_c + lag_s * bm.dtemp_c_per_s
    t_min, t_max = float(Te_all.min()), float(Te_all.max())
    span = t_max - t_min
    if span < MIN_FIT_SPAN_C:
        raise BenchtoolError(f"the still data span only {span:.2f} °C: no thermal model (it needs at least "
                             f"{MIN_FIT_SPAN_C:g} °C, and {MIN_SPAN_C:g} °C to be trusted)")
    if span < MIN_SPAN_C:
        warnings.append(f"span {span:.1f} °C < {MIN_SPAN_C:g} °C: the model is poorly constrained; warm up "
                        f"from colder (a cold start) or sweep wider")
    cap, why = _order_cap(span, distinct, max_order)
    if lag_s == 0.0 and cap == _order_for_span(span0):
        noise = noise0
    else:
        noise = fit_noise(bm.y, _design(Te, reference_temp_c, cap), bc, bm.white_var, duration)
    Tgrid = np.linspace(Te.min(), Te.max(), 25)
    fits, aic = _fits_by_order(bm, bc, Te, reference_temp_c, cap, noise)
    order, reason = _choose_order(fits, aic, Tgrid, reference_temp_c, cap, max_order, why)
    X = _design(Te, reference_temp_c, order)
    Xg = _design(Tgrid, reference_temp_c, order)
    per = []
    for i in range(3):
        beta, cov = _widest_cov(bm.y[:, i], X, bc, bm.white_var[:, i], noise[i], Xg)
        per.append((beta, cov, noise[i]))
    sc = np.array([X_SCALE_C ** -k for k in range(order + 1)])
    coeffs = np.array([p[0] * sc for p in per])
    cov = np.array([p[1] * np.outer(sc, sc) for p in per])
    X = _design(Te, reference_temp_c, order)
    res = bm.y - (X * 1.0) @ np.array([p[0] for p in per]).T
    m = ThermalModel(quantity, unit, float(reference_temp_c), t_min, t_max, order, coeffs, cov, reason, float(lag_s),
                     np.array([p[2].wander_sigma for p in per]), np.array([p[2].wander_tau_s for p in per]),
                     np.sqrt((res ** 2).mean(axis=0)), len(bm.t_s), float(b.len_s.sum()), warnings)
    m.points = StillBlocks(bm.t_s, bm.len_s, Te, bm.dtemp_c_per_s, bm.y, bm.white_var, bm.n, bm.run)
    m.elapsed_s = time.perf_counter() - t0
    return m


def _still_mask(batch) -> np.ndarray:
    sat = getattr(batch, "saturated", None)
    return np.ones(len(batch), bool) if sat is None else ~np.asarray(sat, bool)


def fit_batch(batch, *, steps: list | None = None, quantity: str = "gyro", reference_temp_c: float = 34.0,
              kinds=None) -> ThermalModel:
    """Thermal model of ``batch``'s still parts (a SampleBatch, or anything with ``t_s``,
    ``gyro_dps``, ``accel_g``, ``temp_c``). ``steps`` (a session's) restrict the fit to still
    steps (``kinds``: default every kind but tracks, whose rests are found anyway)."""
    t0 = time.perf_counter()
    T = np.asarray(batch.temp_c, float)
    if not np.isfinite(T).any():
        raise BenchtoolError("the recording has no temperature: no thermal model")
    mask = _still_mask(batch)
    if steps:
        allow = np.zeros(len(batch), bool)
        for s in steps:
            if s.get("start") is None:
                continue
            if kinds is None or s.get("kind") in kinds:
                allow[int(s["start"]):int(s["end"]) if s.get("end") is not None else len(batch)] = True
        mask &= allow
    q = batch.gyro_dps if quantity == "gyro" else batch.accel_g
    b = still_blocks(batch.t_s, batch.gyro_dps, batch.accel_g, T, quantity=q, mask=mask)
    if quantity == "accel" and len(b.t_s):
        # the accelerometer sees gravity: keep the orientation (still run) that spans most temperature
        best, bspan = None, -1.0
        for r in np.unique(b.run):
            sel = b.run == r
            sp = float(np.ptp(b.temp_c[sel]))
            if sp > bspan:
                best, bspan = r, sp
        sel = b.run == best
        b = StillBlocks(*(getattr(b, f)[sel] for f in StillBlocks.__dataclass_fields__))
    m = fit_blocks(b, quantity=quantity, reference_temp_c=reference_temp_c)
    m.elapsed_s = time.perf_counter() - t0
    return m
