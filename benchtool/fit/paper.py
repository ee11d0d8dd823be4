"""The paper's method (Cviklovic et al. 2013, "simulated identification"), reproduced faithfully.

Per axis, per track: the angle is the rate integrated with Simpson's rule on six intervals (the
paper's Eq. 7), advancing six samples at a time::

    a_{n+1} = a_n + 1/(3 f) (w_{i-6} + 4 w_{i-5} + 2 w_{i-4} + 4 w_{i-3} + 2 w_{i-2} + 4 w_{i-1} + w_i)

with ``f`` the track's measured mean sample rate (from its timestamps); the up to five samples
after the last complete block (at rest) are not integrated. The correction parameters of each
axis are found by an exhaustive grid search minimising the sum over all tracks of the absolute
deviation between the corrected angle and the reference angle.

Reference angles
    The paper compares against "the initial and final angles" from gravity and the magnetic field.
    Here the reference per-axis angles are the rotation vector (deg) of the reference relative
    rotation between the track's two rests, ``log(R_start^T R_end)`` (the same for the start and
    end body frames). This is the only per-axis quantity a rotation defines; for a rotation about
    a fixed axis it equals the per-axis integrals exactly. For a general hand motion the
    rotations do not commute and per-axis integration cannot represent them: the integral of the
    body rates differs from the rotation vector by commutator terms of the order of the product
    of the angles turned about different axes (tens of degrees for the simulated tracks), which
    the search then absorbs into wrong gains and cross-couplings. That is exactly the paper's
    weakness the default method (:mod:`benchtool.fit.threed`, integration on SO(3)) removes.
    The attitudes define the rotation only modulo whole turns, so the reference angle is unwrapped
    to the multiple of 360 deg nearest the raw integral (:func:`unwrap_reference`).

Per-axis correction and its mapping to the profile's model
    The paper's Eq. (1) is the error model ``w_meas_i = (1 + S_i) w_i + M1_i w_j + M2_i w_k + B_i``
    (j, k the other two axes in order: x -> y, z; y -> x, z; z -> x, y), i.e. the profile's model
    with ``scale_i = S_i``, ``cross[i][j] = M1_i``, ``cross[i][k] = M2_i``, ``bias_i = B_i`` to first
    order. For the search to separate per axis (the paper's six nested loops per axis) the
    correction of axis i may use its own parameters only, so it inverts row i alone, using the
    measured rates of the other axes for their true ones::

        w_corr_i = (w_meas_i - B_i - M1_i w_meas_j - M2_i w_meas_k) / (1 + S_i)

    This is exactly ``w_corr = G w_meas - c`` with ``G[i, i] = 1/(1+S_i)``,
    ``G[i, j] = -M1_i/(1+S_i)``, ``G[i, k] = -M2_i/(1+S_i)``, ``c_i = B_i/(1+S_i)``, which is the
    profile's correction ``K^-1 (w - bias)`` with ``K = G^-1`` and ``bias = K c``. The result
    reports that K and bias (so applying the profile reproduces the paper's corrected rates
    exactly); they differ from (B, S, M) by second-order terms. The paper's own table (B, S, M1,
    M2 per axis and the grid indices) is in ``extra["paper_table"]``.

Grid (the paper's limits and steps)
    offsets: the static capture's mean +- 0.05 deg/s in 0.001 steps (the paper used windows of
    +-0.05 to 0.075 around its means); gains: -0.05 .. 0.05 in 0.001; cross-coupling: -0.0009 ..
    0.0009 in 0.0001. 101 x 101 x 19 x 19 = 3.7 million candidates per axis.

Speed
    The corrected angle is linear in the measured rates, so each track's Simpson integrals of the
    three measured axes and of time are computed once; a candidate's deviation is then
    ``|I_i - M1 I_j - M2 I_k - B T - (1 + S) ref| / (1 + S)``. The full grid is evaluated in numpy
    chunks (offsets by chunk, gains x cross-coupling vectorised), in float64, and the first
    minimum in the loop order (B, S, M1, M2) is taken, as literal nested loops with a strict
    ``<`` would: :func:`brute_force` (the oracle in the tests) gives the same grid indices.

The paper method gives no uncertainty: all sigmas and the covariance are NaN.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .. import BenchtoolError
from .. import so3
from .common import FitData, FitResult, rotations, track_results

OTHERS = ((1, 2), (0, 2), (0, 1))  # (M1 axis, M2 axis) for x, y, z
AXES = "xyz"


@dataclass
class Grid:
    """One axis's grid: values = centre + step * k for the integer k in [-n, n]."""

    b_centre: float
    b_step: float = 0.001
    b_n: int = 50
    s_step: float = 0.001
    s_n: int = 50
    m_step: float = 0.0001
    m_n: int = 9

    @property
    def b(self) -> np.ndarray:
        return self.b_centre + self.b_step * np.arange(-self.b_n, self.b_n + 1)

    @property
    def s(self) -> np.ndarray:
        return self.s_step * np.arange(-self.s_n, self.s_n + 1)

    @property
    def m(self) -> np.ndarray:
        return self.m_step * np.arange(-self.m_n, self.m_n + 1)

    @property
    def size(self) -> int:
        return (2 * self.b_n + 1) * (2 * self.s_n + 1) * (2 * self.m_n + 1) ** 2


def simpson_weights(n: int) -> np.ndarray:
    """Weights (length 6K+1, K = (n-1)//6) of Eq. 7 applied block after block: 1 4 2 4 2 4 2 ... 4 1."""
    K = (n - 1) // 6
    L = 6 * K + 1
    w = np.where(np.arange(L) % 2 == 1, 4.0, 2.0)
    if L:
        w[0] = 1.0
        w[-1] = 1.0
    return w


def track_rate_hz(t_s: np.ndarray) -> float:
    """The measured mean sample rate of a track (its f)."""
    return (len(t_s) - 1) / float(t_s[-1] - t_s[0])


def simpson_integrals(t_s: np.ndarray, w_dps: np.ndarray) -> tuple[np.ndarray, float]:
    """(per-axis Simpson integrals of the measured rates (deg), Simpson integral of 1 (s))."""
    f = track_rate_hz(t_s)
    wts = simpson_weights(len(t_s))
    L = wts.shape[0]
    I = wts @ np.asarray(w_dps, float)[:L] / (3.0 * f)
    T = float(wts.sum() / (3.0 * f))
    return I, T


def simpson6_loop(t_s: np.ndarray, w: np.ndarray) -> float:
    """Eq. 7 literally: a Python loop over six-sample blocks of one axis (the brute force's integrator)."""
    f = track_rate_hz(t_s)
    a = 0.0
    i = 6
    n = len(w)
    while i < n:
        a = a + 1.0 / (3.0 * f) * (w[i - 6] + 4 * w[i - 5] + 2 * w[i - 4] + 4 * w[i - 3] + 2 * w[i - 2]
                                   + 4 * w[i - 1] + w[i])
        i += 6
    return a


def search_axis(I: np.ndarray, T: np.ndarray, ref: np.ndarray, axis: int, grid: Grid, chunk: int = 4):
    """Exhaustive grid search of one axis. I (nt, 3) Simpson integrals of the measured axes (deg),
    T (nt,) of time (s), ref (nt,) reference angles of this axis (deg). Returns
    ((iB, iS, iM1, iM2), objective)."""
    j, k = OTHERS[axis]
    bv, sv, mv = grid.b, grid.s, grid.m
    nt = I.shape[0]
    # x[t, m1, m2] = I_i - M1 I_j - M2 I_k - ref ; y[t, b, s] = B T + S ref ; |x - y| summed over t
    x = (I[:, axis, None, None] - mv[None, :, None] * I[:, j, None, None] - mv[None, None, :] * I[:, k, None, None]
         - ref[:, None, None]).reshape(nt, -1)
    y = bv[None, :, None] * T[:, None, None] + sv[None, None, :] * ref[:, None, None]  # (nt, nb, ns)
    inv = 1.0 / (1.0 + sv)
    nm = x.shape[1]
    best = (math.inf, None)
    acc = np.empty((chunk, sv.shape[0], nm))
    buf = np.empty_like(acc)
    for b0 in range(0, bv.shape[0], chunk):
        b1 = min(bv.shape[0], b0 + chunk)
        a = acc[: b1 - b0]
        u = buf[: b1 - b0]
        for t in range(nt):
            np.subtract(x[t][None, None, :], y[t, b0:b1, :, None], out=u if t else a)
            if t:
                np.abs(u, out=u)
                a += u
            else:
                np.abs(a, out=a)
        a *= inv[None, :, None]
        idx = int(np.argmin(a))
        v = float(a.flat[idx])
        if v < best[0]:  # strict: the first minimum in loop order wins
            best = (v, (b0,) + np.unravel_index(idx, a.shape))
    b_i, s_i, m_i = best[1][0] + best[1][1], best[1][2], best[1][3]
    m1, m2 = divmod(int(m_i), mv.shape[0])
    return (int(b_i), int(s_i), m1, m2), best[0]


def brute_force(tracks: list, refs: np.ndarray, axis: int, grid: Grid):
    """Plain brute force (the oracle): nested Python loops over the grid, and for every candidate
    the corrected samples re-integrated with Eq. 7 (a loop over six-sample blocks). tracks:
    [(t_s, w_dps (n, 3))]; refs (nt,) deg. Returns ((iB, iS, iM1, iM2), objective)."""
    j, k = OTHERS[axis]
    best, arg = math.inf, None
    bv, sv, mv = grid.b, grid.s, grid.m
    for ib, B in enumerate(bv):
        for i_s, S in enumerate(sv):
            for i1, M1 in enumerate(mv):
                for i2, M2 in enumerate(mv):
                    dev = 0.0
                    for (t, w), ref in zip(tracks, refs):
                        wc = (w[:, axis] - B - M1 * w[:, j] - M2 * w[:, k]) / (1.0 + S)
                        dev += abs(simpson6_loop(t, wc) - ref)
                    if dev < best:
                        best, arg = dev, (ib, i_s, i1, i2)
    return arg, best


def unwrap_reference(ref_deg: np.ndarray, raw_deg: np.ndarray, turns: int = 3) -> np.ndarray:
    """The reference rotation vector with its angle taken modulo 360 deg closest to the raw
    per-axis integral: the attitudes at the rests define the rotation only modulo whole turns, so a
    track turning 270 deg about x reads -90 deg; the paper compares "initial and final angles",
    equally modulo 360. ``(angle + 360 k) * axis`` for |k| <= ``turns``, nearest to ``raw_deg``."""
    ang = float(np.linalg.norm(ref_deg))
    if ang < 1e-9:
        axis = raw_deg / max(float(np.linalg.norm(raw_deg)), 1e-12)
    else:
        axis = ref_deg / ang
    cands = [(ang + 360.0 * k) * axis for k in range(-turns, turns + 1)]
    return min(cands, key=lambda c: float(np.linalg.norm(c - raw_deg)))


def correction_from_table(B: np.ndarray, S: np.ndarray, M1: np.ndarray, M2: np.ndarray):
    """The profile's (K, bias) equivalent to the paper's per-axis correction (see the module doc)."""
    G = np.zeros((3, 3))
    c = np.zeros(3)
    for i in range(3):
        j, k = OTHERS[i]
        G[i, i] = 1.0 / (1.0 + S[i])
        G[i, j] = -M1[i] / (1.0 + S[i])
        G[i, k] = -M2[i] / (1.0 + S[i])
        c[i] = B[i] / (1.0 + S[i])
    K = np.linalg.inv(G)
    return K, K @ c


def fit(data: FitData, *, b_halfwidth_dps: float = 0.05, b_step_dps: float = 0.001, s_limit: float = 0.05,
        s_step: float = 0.001, m_limit: float = 0.0009, m_step: float = 0.0001, min_tracks: int = 1,
        chunk: int = 4) -> FitResult:
    """The paper's fit (``--method paper``); see the module docstring."""
    t0 = time.perf_counter()
    used = [t for t in data.used_tracks if not t.gravity_only]
    notes = []
    skipped = [t.name for t in data.used_tracks if t.gravity_only]
    if skipped:
        notes.append("gravity-only tracks not usable by the paper method (it needs the full attitude): "
                     + ", ".join(skipped))
    if len(used) < min_tracks:
        raise BenchtoolError(f"the paper method needs at least {min_tracks} track(s) with a full reference attitude; "
                             f"got {len(used)}")
    I = np.zeros((len(used), 3))
    T = np.zeros(len(used))
    ref = np.zeros((len(used), 3))
    for n, tr in enumerate(used):
        I[n], T[n] = simpson_integrals(tr.t_s, tr.gyro_dps)
        ref[n] = unwrap_reference(np.degrees(so3.log_so3(tr.dR_ref)), I[n] - data.static.gyro_mean_dps * T[n])
    nb = int(round(b_halfwidth_dps / b_step_dps))
    ns = int(round(s_limit / s_step))
    nm = int(round(m_limit / m_step))
    table = {}
    B, S, M1, M2 = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    total = 0.0
    for ax in range(3):
        mean = float(data.static.gyro_mean_dps[ax])
        grid = Grid(round(mean / b_step_dps) * b_step_dps, b_step_dps, nb, s_step, ns, m_step, nm)
        (ib, i_s, i1, i2), obj = search_axis(I, T, ref[:, ax], ax, grid, chunk)
        B[ax], S[ax], M1[ax], M2[ax] = grid.b[ib], grid.s[i_s], grid.m[i1], grid.m[i2]
        total += obj
        j, k = OTHERS[ax]
        edge = [name for name, i, n in (("B", ib, 2 * nb), ("S", i_s, 2 * ns), ("M1", i1, 2 * nm), ("M2", i2, 2 * nm))
                if i in (0, n)]
        if edge:
            notes.append(f"{AXES[ax]} axis: {', '.join(edge)} at the edge of the paper's grid")
        table[AXES[ax]] = {"B": B[ax], "S": S[ax], "M1": M1[ax], "M1_axis": AXES[j], "M2": M2[ax], "M2_axis": AXES[k],
                           "indices": [ib, i_s, i1, i2], "sum_abs_deviation_deg": obj,
                           "grid_b_dps": [float(grid.b[0]), float(grid.b[-1])]}
    K, b = correction_from_table(B, S, M1, M2)
    scale = np.diag(K) - 1.0
    cross = K - np.diag(np.diag(K))
    nan3 = np.full(3, np.nan)
    # track report (the same residual angles as the default method, on SO(3))
    have = [t for t in data.tracks if t.t_s is not None and t.dR_ref is not None]
    Rc = dict(zip((t.name for t in have), rotations(data, have, K, b)))
    Rr = dict(zip((t.name for t in have), rotations(data, have, np.eye(3), np.zeros(3))))
    used_names = {t.name for t in used}
    trs = track_results(data, Rc, Rr, lambda tr: tr.name in used_names,
                        lambda tr: tr.reason or ("" if tr.name in used_names
                                                 else "gravity only: no full reference for the paper method"))
    notes.append("the paper method gives no uncertainty: sigmas are NaN")
    if len(used) < 4:
        notes.append(f"{len(used)} tracks for 4 parameters per axis: the per-axis problem is underdetermined; "
                     "the grid's discretisation picks among near-equal optima")
    return FitResult("paper", b, nan3, scale, nan3.copy(), cross, np.full((3, 3), np.nan), np.full((12, 12), np.nan),
                     trs, data.temperature_c, float("nan"), 0, time.perf_counter() - t0, list(data.notes) + notes, 0,
                     {"paper_table": table, "objective_sum_abs_deg": total})
