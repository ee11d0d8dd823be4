"""Every simulator variant's bare dump through `benchtool replay`: profile, |err|/sigma, held-out error.

For each variant (:data:`benchtool.sources.simulated.VARIANTS`) and seed: the session's bare dump
(no events) is written to a file and replayed (:func:`benchtool.replay.replay_capture`, the code of
`benchtool replay --prior alignment`, profile saved); the 12 fitted parameters are compared with the unit's truth in
the accelerometer frame (:meth:`SimErrors.calibration_truth`); and a held-out minute of motion of
the same unit (:func:`benchtool.sources.simulated.held_out_motion`, never in the dump) is
integrated on SO(3) with the fitted parameters and with the true ones: the RMS attitude error over
the minute (sampled every 0.5 s), the fitted one in the accelerometer frame, the true one in the
body frame. The ratio fitted / true is the table's last column (the baseline: the true parameters
in the same run on the same samples); ``expect`` the ratio the fit's own covariance predicts
(:func:`added_model`), and a per-variant table aggregates over the seeds (RMS of the fitted
and of the true errors, their ratio: a per-dump ratio is one of two random errors).

The variants are shapes overlaid on the bench's own procedures (``base``): the default
procedure's tracks (``procedures/adis16405-simulated-identification.toml``, 8) for all but
``paper`` (the paper procedure's 3), ``few-tracks`` (5-7, an operator who stops early) and
``many-tracks`` (10-14). The criteria (:data:`AGGREGATE_LIMIT` and the rest, ``holds``):

- on the default procedure's tracks or more, the aggregate fit/true within 1.3 and every dump
  within 3. Per dump 1.3 is out of reach of any fit: the bias alone (the true scale and cross, the
  fitted bias) costs a median 1.1-1.2, the calibration run's bias wander (0.007 °/s, 100 s)
  against the held-out minute's, two independent draws (up to 2.46 per dump measured, warmup
  seed 4: the held-out minute's own error is the smallest there, 0.135°, and the bias alone gives
  2.11);
- ``paper`` and ``few-tracks`` cannot reach 1.3 (their tracks do not set scale and cross well
  enough): judged against their own covariance, the error the fit adds (the RMS rotation between
  the attitudes the fitted and the true parameters integrate, :func:`added_by_fit_deg`) against
  the predicted ``added``; the table says what the covariance predicts;
- every variant, its sigmas as the held-out minute sees them: what the fits add within 1.5x of
  what their covariances predict (RMS over the dumps, ``adds/pred``), and no dump's added error
  less likely than p = 0.001 under its own covariance (:func:`added_tail_p`: 2.5x the expected
  added has a 1.2 % chance when one direction carries it, so a per-dump 2.5x, the test's limit on
  its 17 dumps, is crossed about twice by chance in 180 honest dumps);
- every dump a profile, >= 95 % of the parameters within 3 sigma.

Measured (``--seeds 5 --decompose``, all variants, seeds 0-4, 900 s; then ``--seed0 5 --seeds 10``
of hard-iron, short-rests, misaligned, dropouts and worst-case): profiles 60/60, 99.4 % of the 720
parameters within 3 sigma (RMS |err|/sigma 1.10); aggregate fit/true on the default procedure's
tracks or more, seeds 0-4, 1.10-1.37 (their covariances expect 1.13-1.38): warmup 1.10,
stalled-heater 1.22, long-tracks 1.19, many-tracks 1.22, rates 1.24, worst-case 1.30, and
hard-iron, misaligned and dropouts 1.32-1.33, where seeds 2 and 4 (one unit and one held-out
minute for all three) give 1.5-1.7 each; over seeds 0-14 hard-iron 1.21, misaligned 1.21,
dropouts 1.18, worst-case 1.12. short-rests (1 s rests) sits nearest the limit: its covariance
predicts 1.20, and over seeds 0-44 (``--variants short-rests --seeds 45 --decompose``) it measures
1.28, in blocks of 15 seeds 1.36, 1.31 and 1.19 (predicted 1.20, 1.25, 1.17). Its sigmas are honest
as the held-out minute sees them: what the fit measured adds (``adds``, :func:`added_by_fit_deg`)
over what its covariance predicts is 1.04 over the 45 (0.99, 1.01, 1.11 per block); fit/true
exceeds the prediction through the cross term of the held-out minute's own error with the fit's
(correlation 0.12 pooled over the 45; per dump 0.09, standard error 0.06: 1.5 of them from 0).
That term is the held-out minutes' bias-wander draws on these seeds, not the fit: the same 45
sessions with the simulator's wander off give a correlation of 0.03, fit/true 1.21 (predicted
1.25); with its g-sensitivity off instead, 0.17 and 1.32 (predicted 1.23). The bias's error against the
session's true bias, once 1.27x its sigma on seeds 5-14, is 0.88-1.06x on seeds 15-44 (per axis),
the static capture's and the rests' gyro means 1.04 and 1.02x theirs: seeds 5-14 were a poor
draw. The accelerometer calibration's covariance in the references (the 3d fit's track
covariance) took its RMS |err|/sigma over seeds 0-14 from 1.13 to 1.08.
paper: 3.05 (its covariance expects 3.76); few-tracks 1.53 (1.53).

A second held-out minute (``cont.``, reported beside the first, not instead of it): the same run of
the unit continued right after the session (``held_out_motion(continued=True)``: its bias-wander
state carried on, as when the calibrated unit goes straight to work), where the first is a later
use of the unit (a fresh wander realisation).

``--decompose`` prints where the held-out error comes from: the true parameters with one group
(bias, scale or cross) taken from the fit; ``floor`` the true K with the true bias at every sample
(the wander and g-sensitivity included: what angle random walk alone leaves); ``static`` the true
K with the true mean bias of the dump's static capture (a perfect reading of it: the calibration
run's own wander, which no fit can separate from the unit's bias).

Run: .venv/bin/python bench/bench_variants.py [--seeds N] [--seed0 K] [--variants a,b,...] [--decompose]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchtool import BenchtoolError
from benchtool import so3
from benchtool import replay
from benchtool.fit.common import PARAM_NAMES, prior_set_names, theta_to_k
from benchtool.sources import simulated as sim


# the cross-coupling prior of the gyro relative to the accelerometer frame (replay --prior alignment):
# the default "datasheet" one (0.001, the gyro's axis-to-axis) is too narrow for a misaligned unit
PRIOR = "alignment"

# The criteria (the issue's, read as the statistics allow; see the docstring):
# - every variant on the default procedure's tracks (or more): the held-out error aggregated over
#   its seeds (RMS fitted / RMS true) within AGGREGATE_LIMIT, and every dump within PER_DUMP_LIMIT;
# - the shapes with fewer tracks than the default procedure (COVARIANCE_JUDGED) cannot reach that:
#   their held-out error is judged against what the fit's own covariance predicts: the error the
#   fitted parameters add (added_by_fit_deg), over the variant's dumps, within HONEST_LIMIT x the
#   predicted ``added`` (RMS over RMS), and no dump's less likely than ADDED_P under its own
#   covariance (added_tail_p); both for every variant;
# - every dump gets a profile, and >= 95 % of all parameters lie within 3 sigma of the truth.
AGGREGATE_LIMIT = 1.3
PER_DUMP_LIMIT = 3.0
ADDED_FACTOR = 2.5  # the test's per-dump limit on its 17 dumps (tests/test_variants.py)
# the bench's (180 dumps at --seeds 15): a dump whose added error has less than this chance under
# its own covariance (added_tail_p); 2.5x the expected added has a 1.2 % chance when one direction
# carries it, so 180 honest dumps would cross 2.5x about twice by chance
ADDED_P = 0.001
HONEST_LIMIT = 1.5  # per variant: RMS of what the fits add over what their covariances predict
COVARIANCE_JUDGED = ("paper", "few-tracks")


def base_of(variant: str) -> str:
    """The procedure shape a variant is built on (see :mod:`benchtool.sources.simulated.variants`)."""
    if variant == "paper":
        return f"paper {sim.procedure_tracks(sim.PAPER_PROCEDURE)}"
    if variant == "few-tracks":
        return "fewer"
    if variant == "many-tracks":
        return "more"
    return f"default {sim.procedure_tracks()}"


@dataclass
class Row:
    variant: str
    seed: int
    profile: bool
    reason: str
    rate_hz: float
    tracks_used: int
    max_z: float
    n_over3: int
    z: np.ndarray | None
    held_fit_deg: float
    held_true_deg: float
    prior_set: list
    seconds: float
    # the decomposition (RMS attitude error over the held-out minute, deg): the true parameters with
    # one group (bias, scale, cross) taken from the fit; 'floor' the true K with the true bias at
    # every sample (wander and g-sensitivity included: angle random walk and quantisation only);
    # 'static' the true K with the bias a perfect estimator would read off the dump's static capture
    # (the true mean bias there: the calibration run's own wander included)
    parts: dict | None = None
    # the second held-out minute: the same run of the unit right after the session (its bias-wander
    # state carried on: sim.held_out_motion(continued=True)), fitted and true parameters
    cont_fit_deg: float = float("nan")
    cont_true_deg: float = float("nan")

    @property
    def ratio(self) -> float:
        return self.held_fit_deg / self.held_true_deg if self.held_true_deg > 0 else float("nan")

    @property
    def cont_ratio(self) -> float:
        return self.cont_fit_deg / self.cont_true_deg if self.cont_true_deg > 0 else float("nan")

    @property
    def expected_ratio(self) -> float:
        """fitted/true expected from the fit's own covariance (:func:`added_model`): what any estimate
        with that covariance costs, ``sqrt(1 + added^2 / true^2)``."""
        if not self.parts or "added" not in self.parts or not self.held_true_deg > 0:
            return float("nan")
        return math.sqrt(1.0 + (self.parts["added"] / self.held_true_deg) ** 2)


def attitude_errors_deg(h: sim.HeldOut, K: np.ndarray, b_dps: np.ndarray, U: np.ndarray | None = None,
                        step_s: float = 0.5) -> np.ndarray:
    """(m, 3) rotation vectors (deg) of the error, every ``step_s`` over the held-out stretch, between
    the true attitude change since its start and the one integrated from the gyro corrected by
    (K, b) (``b_dps`` (3,) or one per sample); ``U``: the frame of (K, b) is the accelerometer's,
    ``v_acc = U v_body`` (the truth is compared as ``U dR U^T``)."""
    w = np.linalg.solve(K, (h.gyro_dps - b_dps).T).T
    n = len(h.t_s)
    k = max(2, int(round(step_s / float(np.median(np.diff(h.t_s))))))
    # the decoded samples are the sensor's first n (no drops in a held-out stretch); the steps'
    # rotation vectors once, composed in blocks of k steps (one batched tree), then block by block
    phi, _ = so3.increments(h.t_s, w)
    m = -(-len(phi) // k)
    pad = np.zeros((m * k, 3))
    pad[:len(phi)] = phi
    blocks = so3.compose_increments(pad.reshape(m, k, 3))
    cuts = np.minimum(np.arange(1, m + 1) * k, n - 1)
    Rq = sim._q2R(h.quat[np.concatenate([[0], cuts])])
    Rt = np.einsum("ji,njk->nik", Rq[0], Rq[1:])  # true change since the start, at each cut
    if U is not None:
        Rt = U @ Rt @ U.T
    Rest = np.empty_like(Rt)
    acc = np.eye(3)
    for j in range(m):
        acc = acc @ blocks[j]
        Rest[j] = acc
    errs = so3.log_so3(np.swapaxes(Rt, 1, 2) @ Rest)
    return np.degrees(errs)


def attitude_error_rms_deg(h: sim.HeldOut, K: np.ndarray, b_dps: np.ndarray, U: np.ndarray | None = None,
                           step_s: float = 0.5) -> float:
    """RMS over the held-out stretch of the attitude error angle (see :func:`attitude_errors_deg`)."""
    e = attitude_errors_deg(h, K, b_dps, U, step_s)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def added_model(h: sim.HeldOut, theta_true: np.ndarray, cov: np.ndarray, U: np.ndarray) -> tuple[float, np.ndarray]:
    """(expected added °, weights) of the error a parameter error distributed as the fit's own
    covariance adds over the held-out stretch (linearised: the error's sensitivity ``J`` to each
    parameter by a one-sigma difference). The squared RMS added error is then the quadratic form
    ``sum_i w_i z_i^2`` in independent standard normals ``z``, ``w`` the eigenvalues of
    ``L^T J^T J L / m`` (``P = L L^T``, ``m`` the error's points); its expectation is ``sum w``."""
    K, b = theta_to_k(theta_true)
    e0 = attitude_errors_deg(h, K, b, U).ravel()
    sd = np.sqrt(np.diag(cov))
    J = np.empty((e0.size, len(theta_true)))
    for i in range(len(theta_true)):
        th = theta_true.copy()
        th[i] += sd[i]
        K, b = theta_to_k(th)
        J[:, i] = (attitude_errors_deg(h, K, b, U).ravel() - e0) / sd[i]
    m = e0.size // 3
    L = np.linalg.cholesky(0.5 * (cov + cov.T))
    JL = J @ L
    w = np.clip(np.linalg.eigvalsh(JL.T @ JL / m), 0.0, None)
    return float(math.sqrt(w.sum())), w


def added_tail_p(weights: np.ndarray, added_deg: float, draws: int = 200_000) -> float:
    """The chance that a parameter error distributed as the fit's covariance adds at least
    ``added_deg`` (the tail of ``sum_i w_i z_i^2``, :func:`added_model`; seeded Monte Carlo, so
    ``1/draws`` is its floor): how surprising one dump's measured added error is for honest sigmas,
    whatever the number of directions that share it (one dominant direction: 2.5x the expected
    added has a 1.2 % chance; three equal ones: 0.03 %)."""
    w = np.asarray(weights, float)
    z = np.random.default_rng(0).standard_normal((draws, w.size))
    q = (z * z) @ w
    return max(float(np.mean(q >= added_deg ** 2)), 1.0 / draws)


def decompose(h: sim.HeldOut, theta_fit: np.ndarray, theta_true: np.ndarray, U: np.ndarray,
              b_static_true: np.ndarray | None = None) -> dict:
    """RMS attitude error (deg) of the held-out stretch for the true parameters (accelerometer
    frame, ``theta_true``) with each group replaced by the fit's, and two references (see
    :attr:`Row.parts`)."""
    out = {}
    for name, sl in (("bias", slice(0, 3)), ("scale", slice(3, 6)), ("cross", slice(6, 12))):
        th = theta_true.copy()
        th[sl] = theta_fit[sl]
        K, b = theta_to_k(th)
        out[name] = attitude_error_rms_deg(h, K, b, U)
    K_true, _ = theta_to_k(theta_true)
    if h.bias_dps is not None:
        out["floor"] = attitude_error_rms_deg(h, K_true, h.bias_dps, U)
    if b_static_true is not None:
        out["static"] = attitude_error_rms_deg(h, K_true, b_static_true, U)
    return out


def run_one(variant: str, seed: int, workdir: Path, prior: str = PRIOR, continued: bool = True) -> Row:
    """One dump of ``variant`` / ``seed`` replayed and judged; ``continued=False`` skips the second
    held-out minute (the same run continued: a reference beside the criterion, not part of it)."""
    t0 = time.perf_counter()
    ses = sim.simulate_variant(variant, seed)
    path = workdir / f"{variant}-{seed}.bin"
    path.write_bytes(ses.data)
    fs = ses.truth.sample_rate_hz
    e = ses.truth.errors
    try:
        out = replay.replay_capture(path, profiles_dir=workdir / "profiles", save=True, prior=prior)
    except BenchtoolError as ex:
        return Row(variant, seed, False, str(ex), fs, 0, float("nan"), 0, None, float("nan"), float("nan"), [],
                   time.perf_counter() - t0)
    r = out.analysis.fit
    truth = e.calibration_truth(r.temperature_c)
    z = (r.theta - truth) / np.sqrt(np.diag(r.covariance))
    h = sim.held_out_motion(ses, seed)
    K_fit, b_fit = theta_to_k(r.theta)
    U = e.accel_frame_rotation
    fit_err = attitude_error_rms_deg(h, K_fit, b_fit, U)
    b_true = e.gyro_bias_dps + e.gyro_tempco_dps_per_c * (float(np.mean(h.temp_c)) - sim.REFERENCE_TEMP_C)
    true_err = attitude_error_rms_deg(h, e.gyro_matrix, b_true)
    st = next((x for x in ses.truth.steps if x["kind"] == "static"), None)
    b_static = np.asarray(st["gyro_bias_mean_dps"]) if st and "gyro_bias_mean_dps" in st else None
    th_true = e.calibration_truth(float(np.mean(h.temp_c)))
    parts = decompose(h, r.theta, th_true, U, b_static)
    parts["added"], w = added_model(h, th_true, r.covariance, U)
    parts["added_meas"] = added_error_rms_deg(h, r.theta, th_true, U)
    parts["added_p"] = added_tail_p(w, parts["added_meas"])
    cont_fit = cont_true = float("nan")
    if continued:
        hc = sim.held_out_motion(ses, seed, continued=True)
        bc_true = e.gyro_bias_dps + e.gyro_tempco_dps_per_c * (float(np.mean(hc.temp_c)) - sim.REFERENCE_TEMP_C)
        cont_fit = attitude_error_rms_deg(hc, K_fit, b_fit, U)
        cont_true = attitude_error_rms_deg(hc, e.gyro_matrix, bc_true)
    return Row(variant, seed, out.profile_path is not None and out.profile_path.exists(), "", fs, r.tracks_used,
               float(np.abs(z).max()), int((np.abs(z) >= 3).sum()), z, fit_err, true_err, prior_set_names(r),
               time.perf_counter() - t0, parts, cont_fit, cont_true)


def run(variants, seeds, workdir: Path, prior: str = PRIOR, continued: bool = True, progress=None) -> list[Row]:
    """:func:`run_one` for every variant and seed; ``progress(row)`` after each (e.g. a line to stderr)."""
    rows = []
    for v in variants:
        for s in seeds:
            rows.append(run_one(v, s, workdir, prior, continued))
            if progress is not None:
                progress(rows[-1])
    return rows


def added_by_fit_deg(r: Row) -> float:
    """The error the fitted parameters add to the true ones' over the held-out minute, measured:
    the RMS over the minute of the rotation between the attitudes the two integrate
    (``parts["added_meas"]``, :func:`added_error_rms_deg`), what ``added`` predicts. A row without
    it (an older pickle): ``sqrt(fit^2 - true^2)`` (0 if the fit did better), which also holds
    the cross term of the held-out minute's own error with the fit's (either sign, as large as the
    fit's own share: on short-rests seed 20 it gives 2.69x the predicted ``added``, the measured 1.92x)."""
    if r.parts and "added_meas" in r.parts:
        return float(r.parts["added_meas"])
    return math.sqrt(max(0.0, r.held_fit_deg ** 2 - r.held_true_deg ** 2))


def added_p(r: Row) -> float:
    """The chance of a dump's measured added error under its own covariance (:func:`added_tail_p`);
    1 for a row without it (an older pickle)."""
    return float(r.parts.get("added_p", 1.0)) if r.parts else 1.0


def added_error_rms_deg(h: sim.HeldOut, theta_fit: np.ndarray, theta_true: np.ndarray, U: np.ndarray) -> float:
    """RMS over the held-out stretch of the rotation (deg) between the attitude integrated with the
    fitted parameters and the one integrated with the true ones (both in the accelerometer frame,
    every ``step_s`` as :func:`attitude_errors_deg`): the error the fit adds, without the held-out
    minute's own (noise, wander), which both share."""
    Kf, bf = theta_to_k(theta_fit)
    Kt, bt = theta_to_k(theta_true)
    ef, et = attitude_errors_deg(h, Kf, bf, U), attitude_errors_deg(h, Kt, bt, U)
    d = so3.log_so3(np.swapaxes(so3.exp_so3(np.radians(et)), 1, 2) @ so3.exp_so3(np.radians(ef)))
    return float(np.degrees(np.sqrt(np.mean(np.sum(d * d, axis=1)))))


def verdicts(rows: list[Row]) -> dict:
    """Per variant: the criterion it is judged by and whether it holds (see the module's limits):
    ``{"criterion": str, "ok": bool, "why": str}``."""
    agg = aggregate(rows)
    out = {}
    for v in dict.fromkeys(r.variant for r in rows):
        mine = [r for r in rows if r.variant == v]
        ok = [r for r in mine if r.profile]
        bad = []
        if len(ok) < len(mine):
            bad.append(f"{len(mine) - len(ok)} without a profile")
        over = [r.seed for r in ok if r.parts and added_p(r) < ADDED_P]
        if over:
            bad.append(f"fit adds more than its covariance allows (p < {ADDED_P:g}; seeds {over})")
        a = agg.get(v)
        if a is not None and not a["adds_over_predicted"] <= HONEST_LIMIT:
            bad.append(f"the fits add {a['adds_over_predicted']:.2f}x what their covariances predict (> {HONEST_LIMIT:g})")
        if v in COVARIANCE_JUDGED:
            crit = f"adds/pred <= {HONEST_LIMIT:g}, each p >= {ADDED_P:g}"
        else:
            crit = f"aggregate <= {AGGREGATE_LIMIT:g}, each <= {PER_DUMP_LIMIT:g}"
            if a is not None and not a["ratio"] <= AGGREGATE_LIMIT:
                bad.append(f"aggregate fit/true {a['ratio']:.2f} > {AGGREGATE_LIMIT:g}")
            each = [r.seed for r in ok if not r.ratio <= PER_DUMP_LIMIT]
            if each:
                bad.append(f"per-dump fit/true > {PER_DUMP_LIMIT:g} (seeds {each})")
        out[v] = {"criterion": crit, "ok": not bad, "why": "; ".join(bad)}
    return out


def table(rows: list[Row]) -> str:
    out = [f"{'variant':<15}{'seed':>5}{'rate Hz':>9}{'profile':>9}{'tracks':>7}{'max|err|/σ':>12}{'>3σ':>5}"
           f"{'held-out fit °':>16}{'true °':>8}{'fit/true':>9}{'expect':>8}"
           f"{'cont. fit °':>13}{'true °':>8}{'fit/true':>9}  prior-set"]
    for r in rows:
        if not r.profile:
            out.append(f"{r.variant:<15}{r.seed:>5}{r.rate_hz:>9.1f}{'no':>9}  {r.reason}")
            continue
        out.append(f"{r.variant:<15}{r.seed:>5}{r.rate_hz:>9.1f}{'yes':>9}{r.tracks_used:>7}{r.max_z:>12.2f}"
                   f"{r.n_over3:>5}{r.held_fit_deg:>16.3f}{r.held_true_deg:>8.3f}{r.ratio:>9.2f}{r.expected_ratio:>8.2f}"
                   f"{r.cont_fit_deg:>13.3f}{r.cont_true_deg:>8.3f}{r.cont_ratio:>9.2f}  "
                   f"{', '.join(r.prior_set) or '-'}")
    ok = [r for r in rows if r.profile]
    Z = np.array([r.z for r in ok]) if ok else np.zeros((0, 12))
    within = float((np.abs(Z) < 3).mean()) if Z.size else float("nan")
    out.append("")
    out.append(f"profiles {len(ok)}/{len(rows)}; parameters within 3σ: {within * 100:.1f} % of {Z.size} "
               f"(RMS |err|/σ {math.sqrt(float(np.mean(Z ** 2))) if Z.size else float('nan'):.2f}); "
               f"held-out fit/true: median {np.median([r.ratio for r in ok]):.2f}, max {max(r.ratio for r in ok):.2f}, "
               f"within 1.3x: {sum(r.ratio <= 1.3 for r in ok)}/{len(ok)}"
               + (f"; continued minute (the same run, its wander carried on): median "
                  f"{np.median([r.cont_ratio for r in ok]):.2f}, max {max(r.cont_ratio for r in ok):.2f}, within 1.3x: "
                  f"{sum(r.cont_ratio <= 1.3 for r in ok)}/{len(ok)}" if any(r.cont_ratio == r.cont_ratio for r in ok) else ""))
    dec = [r for r in ok if r.parts]
    if dec:
        b = [r.parts["bias"] / r.held_true_deg for r in dec]
        out.append(f"with the true scale and cross and only the bias fitted: fit/true median {np.median(b):.2f}, "
                   f"max {max(b):.2f}, within 1.3x: {sum(x <= 1.3 for x in b)}/{len(b)} (the calibration run's own "
                   f"bias wander against the held-out minute's: two independent draws)")
    out.append("")
    out.append(aggregate_table(rows))
    return "\n".join(out)


def aggregate(rows: list[Row]) -> dict:
    """Per variant over its seeds: RMS of the fitted and of the true held-out errors, their ratio
    (the aggregate fitted/true), the median per-dump ratio, and the expected aggregate ratio from
    the fits' own covariances (``sqrt(1 + mean added^2 / mean true^2)``), and the RMS of what the
    fits measured add over the RMS of what their covariances predict (``adds_over_predicted``: 1 for
    honest sigmas, seen from the held-out minute)."""
    out = {}
    for v in dict.fromkeys(r.variant for r in rows):
        ok = [r for r in rows if r.variant == v and r.profile]
        if not ok:
            continue
        f = math.sqrt(float(np.mean([r.held_fit_deg ** 2 for r in ok])))
        t = math.sqrt(float(np.mean([r.held_true_deg ** 2 for r in ok])))
        # how far the aggregate moves with the draw of seeds: a seeded bootstrap over the dumps
        f2, t2 = np.array([r.held_fit_deg ** 2 for r in ok]), np.array([r.held_true_deg ** 2 for r in ok])
        pick = np.random.default_rng(0).integers(0, len(ok), (2000, len(ok)))
        boot = np.sqrt(f2[pick].mean(axis=1) / np.maximum(t2[pick].mean(axis=1), 1e-300))
        lo, hi = (float(x) for x in np.percentile(boot, [5, 95]))
        add = [r.parts["added"] ** 2 for r in ok if r.parts and "added" in r.parts]
        exp = math.sqrt(1.0 + float(np.mean(add)) / t ** 2) if add else float("nan")
        cf = math.sqrt(float(np.mean([r.cont_fit_deg ** 2 for r in ok])))
        ct = math.sqrt(float(np.mean([r.cont_true_deg ** 2 for r in ok])))
        meas = [added_by_fit_deg(r) ** 2 for r in ok if r.parts and "added" in r.parts]
        honest = math.sqrt(float(np.mean(meas)) / float(np.mean(add))) if add and np.mean(add) > 0 else float("nan")
        out[v] = {"n": len(ok), "fit_rms_deg": f, "true_rms_deg": t, "ratio": f / t, "ratio_90": (lo, hi),
                  "adds_over_predicted": honest,
                  "median": float(np.median([r.ratio for r in ok])), "expected": exp,
                  "tracks": sorted({r.tracks_used for r in ok}),
                  "cont_fit_rms_deg": cf, "cont_true_rms_deg": ct, "cont_ratio": cf / ct if ct > 0 else float("nan"),
                  "cont_median": float(np.median([r.cont_ratio for r in ok]))}
    return out


def aggregate_table(rows: list[Row]) -> str:
    agg = aggregate(rows)
    ver = verdicts(rows)
    out = [f"{'variant':<15}{'base':>11}{'dumps':>6}{'tracks':>8}{'RMS fit °':>11}{'RMS true °':>12}{'fit/true':>10}"
           f"{'90 % (seeds)':>13}{'median':>8}{'expect':>8}{'adds/pred':>10}  {'criterion':<36}{'holds':<6}"
           f" continued: {'RMS fit °':>10}{'RMS true °':>12}{'fit/true':>10}{'median':>8}"]
    for v, a in agg.items():
        tr = "-".join(str(x) for x in (a["tracks"][0], a["tracks"][-1])) if len(a["tracks"]) > 1 else str(a["tracks"][0])
        out.append(f"{v:<15}{base_of(v):>11}{a['n']:>6}{tr:>8}{a['fit_rms_deg']:>11.3f}{a['true_rms_deg']:>12.3f}"
                   f"{a['ratio']:>10.2f}{a['ratio_90'][0]:>7.2f}-{a['ratio_90'][1]:<5.2f}{a['median']:>8.2f}{a['expected']:>8.2f}{a['adds_over_predicted']:>10.2f}  {ver[v]['criterion']:<36}"
                   f"{'yes' if ver[v]['ok'] else 'NO':<6} {'':>11}{a['cont_fit_rms_deg']:>10.3f}"
                   f"{a['cont_true_rms_deg']:>12.3f}{a['cont_ratio']:>10.2f}{a['cont_median']:>8.2f}")
    for v in ver:
        if not ver[v]["ok"]:
            out.append(f"  {v}: {ver[v]['why']}")
    few = [v for v in agg if v in COVARIANCE_JUDGED]
    if few:
        out.append("")
        out.append(
            f"{', '.join(few)}: fewer tracks than the default procedure's {sim.procedure_tracks()}; these shapes cannot "
            f"reach {AGGREGATE_LIMIT:g}x: their fits' own covariances predict an aggregate fit/true of "
            + ", ".join(f"{agg[v]['expected']:.2f} ({v})" for v in few)
            + f" (the 'expect' column), and each is judged against that prediction (what the fits add at most "
              f"{HONEST_LIMIT:g}x the covariances' 'added', RMS over the dumps, and no dump's added error less likely "
              f"than p = {ADDED_P:g} under its own covariance).")
    return "\n".join(out)


def parts_table(rows: list[Row]) -> str:
    """The held-out error's decomposition per dump (deg, RMS over the minute): the true
    parameters with one group from the fit (each / true), and the references; ``added`` what the
    fit's covariance predicts it adds, ``adds`` what it measured adds (:func:`added_by_fit_deg`),
    ``p`` the chance of that under the fit's own covariance (:func:`added_tail_p`)."""
    out = [f"{'variant':<15}{'seed':>5}{'floor °':>9}{'static °':>10}{'true °':>8}{'bias °':>8}{'scale °':>9}"
           f"{'cross °':>9}{'fit °':>8}{'added °':>9}{'adds °':>8}{'p':>8}   bias/true scale/true cross/true fit/true expect"]
    for r in rows:
        if not r.profile or not r.parts:
            continue
        p = r.parts
        t = r.held_true_deg
        out.append(f"{r.variant:<15}{r.seed:>5}{p.get('floor', math.nan):>9.3f}{p.get('static', math.nan):>10.3f}"
                   f"{t:>8.3f}{p['bias']:>8.3f}{p['scale']:>9.3f}{p['cross']:>9.3f}{r.held_fit_deg:>8.3f}"
                   f"{p.get('added', math.nan):>9.3f}{p.get('added_meas', math.nan):>8.3f}{p.get('added_p', math.nan):>8.4f}"
                   f"   {p['bias'] / t:>9.2f}{p['scale'] / t:>11.2f}{p['cross'] / t:>11.2f}{r.ratio:>9.2f}"
                   f"{r.expected_ratio:>7.2f}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--variants", default=",".join(sim.VARIANTS))
    ap.add_argument("--prior", default=PRIOR, help="replay's --prior (default alignment)")
    ap.add_argument("--decompose", action="store_true",
                    help="also print the held-out error's decomposition (bias, scale, cross from the fit, one at a time)")
    ap.add_argument("--seed0", type=int, default=0, help="first seed (default 0): seeds seed0 .. seed0 + N - 1")
    a = ap.parse_args(argv)
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in sim.VARIANTS]
    if unknown:
        print(f"bench_variants: unknown variant {unknown[0]!r} (choose from {', '.join(sim.VARIANTS)})", file=sys.stderr)
        return 2
    t0 = time.perf_counter()

    def progress(r: Row) -> None:
        print(f"  {r.variant} seed {r.seed}: {'profile' if r.profile else 'NO profile'}, fit/true "
              f"{r.ratio:.2f} ({r.seconds:.0f} s)", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as d:
        rows = run(variants, range(a.seed0, a.seed0 + a.seeds), Path(d), a.prior, progress=progress)
    print(table(rows))
    if a.decompose:
        print()
        print(parts_table(rows))
    print(f"({len(rows)} sessions in {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
