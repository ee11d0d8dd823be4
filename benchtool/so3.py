"""SO(3) algebra, rotation integration from timestamps, and block pre-integration for the fit.

Conventions (docs/architecture.md): ``R`` maps body-frame vectors to the world frame; a body rate
``w`` (rad/s) gives ``dR/dt = R [w]x``; a world-fixed vector ``v`` is seen in the body as ``R^T v``.
World frame: z up (against gravity), x towards the horizontal component of the magnetic field
(magnetic north), y completing the right-handed frame (west). A still, level sensor's
accelerometer reads the specific force ``+1 g`` on the axis pointing up.

Everything is vectorised over leading axes; nothing loops in Python over samples.

Rotation of a track
    The body rates are sampled at the timestamps ``t_s`` (the bridge's clock, never the nominal
    rate). Each step's rotation vector is the trapezoid increment plus the coning term, which is
    exact to third order for a rate linear between samples::

        phi_k = (w_k + w_{k+1}) dt_k / 2 + dt_k^2 / 12 (w_k x w_{k+1})

    and the steps are composed on SO(3), ``R = exp(phi_0) exp(phi_1) ... exp(phi_{n-2})``, by a
    pairwise (tree) reduction over batched 3x3 matrices: O(N) work, log2(N) numpy passes.

Sensitivity of a track's rotation (for the fit's Jacobian)
    If step ``k`` is perturbed, ``exp(phi_k + d_k) = exp(phi_k) exp(J_r(phi_k) d_k)``, and the
    product moves by ``R exp(sum_k Q_k^T J_r(phi_k) d_k)`` with ``Q_k`` the product of the steps
    after ``k``. For perturbations ``d_k = sum_p w_k[p] u_p`` (common 3-vectors ``u_p`` weighted per
    step) the sensitivity is ``V[:, :, p] = sum_k Q_k^T J_r(phi_k) w_k[p]``. Segments combine
    associatively (``a`` before ``b``): ``R = R_a R_b``, ``V = R_b^T V_a + V_b``, so ``V`` reduces in
    the same tree as ``R``. See :func:`compose_increments`.

Block pre-integration (the fit's fast path)
    :func:`preintegrate` sums each ~20 ms block of steps once into four measured-only integrals;
    :func:`block_rotvecs` then gives the block rotation vectors for any correction
    ``K^-1 (w - b)`` exactly in K and b (second-order multi-sample coning, < 1e-6 rad per track of
    hand motion) and their analytic derivatives, so a fit iteration composes a few hundred blocks
    per track instead of every sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEG = math.pi / 180.0

# --- basic SO(3) ---------------------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` (..., 3, 3) with ``[v]x u = v x u``."""
    v = np.asarray(v, float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` for the antisymmetric part: ``vee([v]x) = v``."""
    m = np.asarray(m, float)
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def _sym_form(a: np.ndarray, b: np.ndarray, c: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``a I + b [phi]x + c phi phi^T`` for per-row scalars a, b, c (...,) and phi (..., 3)."""
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    out = np.empty(phi.shape[:-1] + (3, 3))
    cx, cy, cz = c * x, c * y, c * z
    bx, by, bz = b * x, b * y, b * z
    out[..., 0, 0] = a + cx * x
    out[..., 1, 1] = a + cy * y
    out[..., 2, 2] = a + cz * z
    cxy, cxz, cyz = cx * y, cx * z, cy * z
    out[..., 0, 1] = cxy - bz
    out[..., 1, 0] = cxy + bz
    out[..., 0, 2] = cxz + by
    out[..., 2, 0] = cxz - by
    out[..., 1, 2] = cyz - bx
    out[..., 2, 1] = cyz + bx
    return out


def _coeffs(theta2: np.ndarray):
    """(theta, sin(t)/t, (1 - cos t)/t^2) without cancellation (np.sinc handles t = 0)."""
    theta = np.sqrt(theta2)
    a = np.sinc(theta / math.pi)  # sin(t)/t
    h = np.sinc(theta / (2.0 * math.pi))  # sin(t/2)/(t/2)
    b = 0.5 * h * h  # (1 - cos t)/t^2 = 2 sin^2(t/2)/t^2
    return theta, a, b


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors phi (..., 3) in rad (Rodrigues)."""
    phi = np.asarray(phi, float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    _, a, b = _coeffs(t2)
    return _sym_form(1.0 - b * t2, a, b, phi)


def _c_coeff(theta: np.ndarray, t2: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(t - sin t)/t^3 = (1 - sin(t)/t)/t^2, series below 1e-2 rad."""
    small = theta < 1e-2
    safe = np.where(small, 1.0, t2)
    series = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 * t2 * t2 / 362880.0
    return np.where(small, series, (1.0 - a) / safe)


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """``J_r(phi)``: ``exp(phi + d) = exp(phi) exp(J_r(phi) d)`` to first order in d."""
    phi = np.asarray(phi, float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    theta, a, b = _coeffs(t2)
    c = _c_coeff(theta, t2, a)
    # J_r = I - b [phi]x + c [phi]x^2 = (1 - c t^2) I - b [phi]x + c phi phi^T, 1 - c t^2 = sin(t)/t
    return _sym_form(a, -b, c, phi)


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """``J_r(phi)^-1``: ``log(exp(phi) exp(d)) = phi + J_r^-1(phi) d`` to first order (|phi| < 2 pi)."""
    phi = np.asarray(phi, float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    theta = np.sqrt(t2)
    small = theta < 1e-2
    st = np.where(small, 1.0, theta)
    half = 0.5 * st
    closed = 1.0 / (st * st) - np.cos(half) / (2.0 * st * np.sin(half))
    series = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1209600.0
    d = np.where(small, series, closed)
    # J_r^-1 = I + [phi]x / 2 + d [phi]x^2
    return _sym_form(1.0 - d * t2, 0.5 * np.ones_like(t2), d, phi)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), angle in [0, pi], of rotation matrices (..., 3, 3).

    Accurate near 0 (no arccos) and near pi (axis from the symmetric part, sign from the
    antisymmetric part)."""
    R = np.asarray(R, float)
    v = vee(R)  # sin(t) n
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(s, c)
    # general case: phi = v t / sin t (t / sin t = 1 / sinc(t / pi), fine away from pi)
    k = 1.0 / np.sinc(np.minimum(theta, 3.0) / math.pi)
    phi = v * k[..., None]
    near_pi = c < -0.95
    if np.any(near_pi):
        Rn = R[near_pi]
        cn = c[near_pi]
        sym = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)  # (1 - c) n n^T
        diag = np.einsum("nii->ni", sym)
        i = np.argmax(diag, axis=-1)
        col = np.take_along_axis(sym, i[:, None, None], axis=-1)[..., 0]  # (1 - c) n n_i
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.where(np.einsum("ni,ni->n", n, v[near_pi]) < 0, -1.0, 1.0)
        phi[near_pi] = n * (sign * theta[near_pi])[:, None]
    return phi


def angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle (deg) of rotation matrices."""
    return np.degrees(np.linalg.norm(log_so3(R), axis=-1))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation matrix closest (Frobenius) to each 3x3 matrix M (..., 3, 3)."""
    u, _, vt = np.linalg.svd(np.asarray(M, float))
    d = np.linalg.det(u @ vt)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


# --- integration of body rates -------------------------------------------------------------------


def increments(t_s: np.ndarray, w_dps: np.ndarray, coning: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per-step rotation vectors (rad), shape (N-1, 3), and steps dt (s), from rates sampled at t_s.

    ``phi_k = (w_k + w_{k+1}) dt_k / 2`` plus, with ``coning``, ``dt_k^2/12 (w_k x w_{k+1})``."""
    t = np.asarray(t_s, float)
    w = np.radians(np.asarray(w_dps, float))
    dt = np.diff(t)
    phi = 0.5 * (w[:-1] + w[1:]) * dt[:, None]
    if coning:
        phi += (dt * dt / 12.0)[:, None] * cross(w[:-1], w[1:])
    return phi, dt


def _padded_length(n: int, max_odd: int = 32) -> int:
    """Smallest m * 2^k >= n with m <= max_odd (padding waste below 1/max_odd)."""
    if n <= max_odd:
        return max(n, 1)
    k = 0
    while (n + (1 << k) - 1) >> k > max_odd:
        k += 1
    m = (n + (1 << k) - 1) >> k
    return m << k


def compose(R: np.ndarray) -> np.ndarray:
    """Ordered product ``R[..., 0, :, :] @ R[..., 1, :, :] @ ...`` over axis -3, by pairwise reduction."""
    R = np.asarray(R, float)
    n = R.shape[-3]
    if n == 0:
        return np.broadcast_to(np.eye(3), R.shape[:-3] + (3, 3)).copy()
    while n > 1:
        if n % 2:
            head = np.matmul(R[..., 0:n - 1:2, :, :], R[..., 1:n - 1:2, :, :])
            R = np.concatenate([head, R[..., n - 1:n, :, :]], axis=-3)
        else:
            R = np.matmul(R[..., 0::2, :, :], R[..., 1::2, :, :])
        n = R.shape[-3]
    return R[..., 0, :, :]


def compose_increments(phi: np.ndarray, dphi: np.ndarray | None = None):
    """Compose per-step rotation vectors on SO(3) by a pairwise tree; optionally the sensitivity.

    phi: (..., n, 3) rad. Returns ``R`` (..., 3, 3) = exp(phi_0) exp(phi_1) ... exp(phi_{n-1}).
    With ``dphi`` (..., n, 3, p), the derivatives of each step's rotation vector with respect to
    p parameters, also returns ``S`` (..., 3, p) = sum_k Q_k^T J_r(phi_k) dphi_k (``Q_k`` the
    product of the steps after k): a parameter change ``d`` moves the product to
    ``R exp(S d)`` to first order. Segments combine as (R_a, S_a) then (R_b, S_b) ->
    (R_a R_b, R_b^T S_a + S_b), so S reduces in the same tree as R (O(n) work, log2(n) passes).
    """
    phi = np.asarray(phi, float)
    lead = phi.shape[:-2]
    n = phi.shape[-2]
    phi = phi.reshape((-1, n, 3))
    m = phi.shape[0]
    if n == 0:
        R = np.broadcast_to(np.eye(3), (m, 3, 3)).copy()
        if dphi is None:
            return R.reshape(lead + (3, 3))
        p = np.shape(dphi)[-1]
        return R.reshape(lead + (3, 3)), np.zeros(lead + (3, p))
    L = _padded_length(n)
    if L != n:  # identity padding: exp(0) = I, no sensitivity
        phi = np.concatenate([phi, np.zeros((m, L - n, 3))], axis=1)
    R = exp_so3(phi)
    if dphi is None:
        return compose(R).reshape(lead + (3, 3))
    d = np.asarray(dphi, float)
    p = d.shape[-1]
    d = d.reshape((m, n, 3, p))
    if L != n:
        d = np.concatenate([d, np.zeros((m, L - n, 3, p))], axis=1)
    S = np.matmul(right_jacobian(phi), d)
    nn = L
    while nn > 1 and nn % 2 == 0:
        Rb = R[:, 1::2]
        S = np.matmul(np.swapaxes(Rb, -1, -2), S[:, 0::2]) + S[:, 1::2]
        R = np.matmul(R[:, 0::2], Rb)
        nn = R.shape[1]
    Rt, St = R[:, 0], S[:, 0]
    for j in range(1, nn):  # at most 32 left
        Rb = R[:, j]
        St = np.matmul(np.swapaxes(Rb, -1, -2), St) + S[:, j]
        Rt = np.matmul(Rt, Rb)
    return Rt.reshape(lead + (3, 3)), St.reshape(lead + (3, p))


def integrate(t_s: np.ndarray, w_dps: np.ndarray, coning: bool = True) -> np.ndarray:
    """Rotation (3, 3) from the first sample to the last of body rates (deg/s) sampled at t_s:
    ``R_last = R_first @ integrate(t_s, w_dps)``."""
    phi, _ = increments(t_s, w_dps, coning)
    if phi.shape[0] == 0:
        return np.eye(3)
    return compose_increments(phi)


def integrate_sequential(t_s: np.ndarray, w_dps: np.ndarray, coning: bool = True) -> np.ndarray:
    """Reference implementation of :func:`integrate`: a plain loop over steps (tests only)."""
    phi, _ = increments(t_s, w_dps, coning)
    R = np.eye(3)
    for k in range(phi.shape[0]):
        R = R @ exp_so3(phi[k])
    return R


# --- block pre-integration (multi-sample coning) for the fit ------------------------------------


@dataclass
class Preintegrated:
    """Per-block integrals of measured rates that make a track's rotation cheap to re-evaluate for
    any correction ``w_true = K^-1 (w_meas - b)``.

    Steps are grouped in blocks of ``block`` samples. With ``G = K^-1``, ``c = G b`` the corrected
    trapezoid increments are ``a_i = G alpha_i - c dt_i`` (``alpha_i`` the measured ones), and a
    block's rotation vector to second order (BCH; the per-step coning term included) is::

        phi = G A - c T + cof(G) C + (G D) x c

    because ``(G u) x (G v) = cof(G) (u x v)``, with the measured-only sums
    ``A = sum alpha_i``, ``T = sum dt_i``, ``C = 1/2 sum_{i<j} alpha_i x alpha_j + sum dt_i^2/12 w_i x w_{i+1}``,
    ``D = 1/2 sum_{i<j} (dt_i alpha_j - dt_j alpha_i) + sum dt_i^2/12 (w_{i+1} - w_i)``.
    The third-order remainder is below 1e-6 rad per 10 s track of hand motion with 16-sample
    (20 ms) blocks (checked in the tests against the per-sample composition), far below the angle
    random walk (~2e-3 rad)."""

    A: np.ndarray  # (nb, 3) rad
    T: np.ndarray  # (nb,) s
    C: np.ndarray  # (nb, 3) rad^2
    D: np.ndarray  # (nb, 3) rad s
    block: int
    duration_s: float
    n_samples: int

    @property
    def n_blocks(self) -> int:
        return int(self.T.shape[0])


def preintegrate(t_s: np.ndarray, w_dps: np.ndarray, block: int = 16) -> Preintegrated:
    """Block integrals of rates (deg/s) sampled at t_s, for :func:`block_rotvecs`."""
    t = np.asarray(t_s, float)
    n = t.shape[0]
    block = max(1, int(block))
    if n < 2:
        z = np.zeros((0, 3))
        return Preintegrated(z, np.zeros(0), z, z, block, 0.0, n)
    m = n - 1
    nb = -(-m // block)
    L = nb * block
    # component-first (3, n) rates in rad/s; per-step quantities in zero-padded (., L) buffers
    w = np.empty((3, n))
    np.multiply(np.asarray(w_dps, float).T, math.pi / 180.0, out=w)
    w0, w1 = w[:, :-1], w[:, 1:]
    dt = np.zeros(L)
    np.subtract(t[1:], t[:-1], out=dt[:m])
    al = np.zeros((3, L))
    np.add(w0, w1, out=al[:, :m])
    al[:, :m] *= 0.5 * dt[:m]
    q = dt[:m] * dt[:m] / 12.0
    kc = np.zeros((3, L))  # coning: q w_i x w_{i+1} (into C) and q (w_{i+1} - w_i) (into D)
    kc[0, :m] = w0[1] * w1[2] - w0[2] * w1[1]
    kc[1, :m] = w0[2] * w1[0] - w0[0] * w1[2]
    kc[2, :m] = w0[0] * w1[1] - w0[1] * w1[0]
    kc[:, :m] *= q
    kd = np.zeros((3, L))
    np.subtract(w1, w0, out=kd[:, :m])
    kd[:, :m] *= q
    al3 = al.reshape(3, nb, block)
    dtb = dt.reshape(nb, block)
    S = np.cumsum(al3, axis=2)
    S -= al3  # exclusive prefix sums within each block
    tau = np.cumsum(dtb, axis=1)
    tau -= dtb
    A = al3.sum(axis=2).T
    T = dtb.sum(axis=1)
    cr = np.stack([S[1] * al3[2] - S[2] * al3[1], S[2] * al3[0] - S[0] * al3[2], S[0] * al3[1] - S[1] * al3[0]])
    C = (0.5 * cr.sum(axis=2) + kc.reshape(3, nb, block).sum(axis=2)).T
    D = (0.5 * ((tau * al3).sum(axis=2) - (dtb * S).sum(axis=2)) + kd.reshape(3, nb, block).sum(axis=2)).T
    return Preintegrated(A, T, C, D, block, float(t[-1] - t[0]), n)


def block_rotvecs(A: np.ndarray, T: np.ndarray, C: np.ndarray, D: np.ndarray, K: np.ndarray, b: np.ndarray,
                  jacobian: bool = False):
    """Block rotation vectors (..., nb, 3) for the correction ``K^-1 (w - b)`` (b in rad/s), and
    with ``jacobian`` their derivatives (..., nb, 3, 12) with respect to ``(b_0..b_2, K_00, K_01, ...,
    K_22)`` (K row-major). See :class:`Preintegrated` for the formula."""
    A = np.asarray(A, float)
    shp = A.shape[:-1]
    soa = [np.ascontiguousarray(np.moveaxis(np.asarray(x, float), -1, 0).reshape(3, -1)) for x in (A, C, D)]
    res = block_rotvecs_soa(soa[0], np.asarray(T, float).reshape(-1), soa[1], soa[2], K, b, jacobian)
    if not jacobian:
        return np.moveaxis(res, 0, -1).reshape(shp + (3,))
    phi, dphi = res
    return (np.moveaxis(phi, 0, -1).reshape(shp + (3,)),
            np.moveaxis(dphi, (0, 1), (-2, -1)).reshape(shp + (3, 12)))


def block_rotvecs_soa(A3: np.ndarray, T: np.ndarray, C3: np.ndarray, D3: np.ndarray, K: np.ndarray, b: np.ndarray,
                      jacobian: bool = False):
    """:func:`block_rotvecs` on component-first arrays: A3, C3, D3 (3, M), T (M,); returns phi (3, M)
    and dphi (3, 12, M) (the fast layout: the block axis innermost)."""
    b = np.asarray(b, float)
    K, G, detG, GA, GD, KtC = _soa_terms(A3, C3, D3, K)
    c = G @ b
    phi = GA - c[:, None] * T + detG * KtC + _cross_const(GD, c)
    if not jacobian:
        return phi
    gxc = np.cross(G.T, c).T  # (out, i): G[:, i] x c
    return phi, _soa_jacobian(G, detG, GA, GD, KtC, C3, T, (G[:, :, None] * c)[..., None] * T, gxc[:, :, None],
                              c[:, None])


def block_rotvecs_soa_varbias(A3: np.ndarray, T: np.ndarray, C3: np.ndarray, D3: np.ndarray, K: np.ndarray,
                              b3: np.ndarray, jacobian: bool = False):
    """:func:`block_rotvecs_soa` with a bias that differs per block: ``b3`` (3, M) rad/s (the gyro's
    g-sensitivity times each block's mean specific force, plus the bias). The derivatives (3, 12, M)
    are with respect to ``(b_0..b_2, K row-major)`` of each block's own bias, so a parameter that
    moves block j's bias by ``u_j`` has the derivative ``sum_i dphi[:, i, j] u_j[i]``."""
    b3 = np.asarray(b3, float)
    K, G, detG, GA, GD, KtC = _soa_terms(A3, C3, D3, K)
    c = G @ b3  # (3, M)
    phi = GA - c * T + detG * KtC + cross(GD.T, c.T).T
    if not jacobian:
        return phi
    M = A3.shape[1]
    gxc = np.stack([cross(np.broadcast_to(G[:, i], (M, 3)), c.T).T for i in range(3)], axis=1)  # (out, i, M)
    return phi, _soa_jacobian(G, detG, GA, GD, KtC, C3, T, G[:, :, None, None] * (c * T)[None, None, :, :], gxc, c)


def _soa_terms(A3: np.ndarray, C3: np.ndarray, D3: np.ndarray, K) -> tuple:
    """The products both block kernels start from: K, G = K^-1, det G, G A, G D, K^T C."""
    K = np.asarray(K, float)
    G = np.linalg.inv(K)
    return K, G, 1.0 / np.linalg.det(K), G @ A3, G @ D3, K.T @ C3


def _soa_jacobian(G, detG, GA, GD, KtC, C3, T, cT, gxc, c) -> np.ndarray:
    """The block kernels' derivatives (3, 12, M), the bias term's pieces given by the caller (constant
    bias: ``gxc`` (3, 3, 1) and ``c`` (3, 1); per-block: (3, 3, M) and (3, M); ``cT`` the
    ``G c T`` term (3, 3, 3, M)), in the same order of operations as each kernel had alone."""
    M = GA.shape[1]
    out = np.empty((3, 12, M))
    X = np.stack([_cross_const(GD, G[:, i]) for i in range(3)], axis=1)  # (out, i, M): GD x G[:, i]
    out[:, :3] = -G[:, :, None] * T + X
    d = -G[:, :, None, None] * GA[None, None, :, :]
    d += cT
    d -= (detG * G.T)[None, :, :, None] * KtC[:, None, None, :]
    d += detG * np.eye(3)[:, None, :, None] * C3[None, :, None, :]
    d -= gxc[:, :, None, :] * GD[None, None, :, :]
    d -= c[None, None, :, :] * X[:, :, None, :]
    out[:, 3:] = d.reshape(3, 9, M)
    return out


def _cross_const(u3: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v for component-first u (3, M) and a constant 3-vector v."""
    return np.stack([u3[1] * v[2] - u3[2] * v[1], u3[2] * v[0] - u3[0] * v[2], u3[0] * v[1] - u3[1] * v[0]])


def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v over the last axis (broadcasting), faster than np.cross for many small vectors."""
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)
