"""The numbers behind the steps: track checks, how well the parameters are determined so far and
which motion helps most, the session's fit and its profile.

Track checks reuse the fit's own segmentation and checks (:func:`benchtool.segment.from_steps`,
:meth:`benchtool.fit.common.FitData.from_batch`), so an accepted track is one the fit uses.
The session fit goes through :func:`benchtool.replay.analyse` (the same code as ``benchtool
replay``) when it is available.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import BenchtoolError
from ..batch import SampleBatch
from .measure import FAIL, PASS, Limit, Measurement

AXES = "xyz"
# cross-coupling parameter order of benchtool.fit.common: xy xz yx yz zx zy (row i, column j)
CROSS_IDX = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))
PARAM_LABELS = (
    [f"bias {a}" for a in AXES] + [f"scale {a}" for a in AXES] + [f"cross {AXES[i]}{AXES[j]}" for i, j in CROSS_IDX])


def preload() -> None:
    """Import the segmentation and fit code up front (the engine calls this when the session
    begins): a first import in the middle of a track would hold the interpreter for a while, and
    a long session keeps one consistent version of the code."""
    from .. import segment  # noqa: F401
    from ..fit import common, threed  # noqa: F401

    try:
        from scipy import stats  # noqa: F401  (the 3-D fit's chi-square test)
    except ImportError:  # pragma: no cover
        pass
    try:
        from .. import replay  # noqa: F401
    except ImportError:  # pragma: no cover
        pass
    from .. import noise  # noqa: F401  (the static capture's ARW)


def step_dict(name: str, kind: str, start: int, end: int, outcome: str = "pass") -> dict:
    """A step as both segment.from_steps and capture.steps_from_events spell it."""
    return {"step": name, "kind": kind, "start": int(start), "end": int(end), "start_sample": int(start),
            "end_sample": int(end), "outcome": outcome}


def _rebased(batch: SampleBatch, steps: list[dict], base: int) -> list[dict]:
    out = []
    for s in steps:
        d = dict(s)
        d["start"] = d["start_sample"] = int(s["start"]) - base
        d["end"] = d["end_sample"] = int(s["end"]) - base
        out.append(d)
    return out


def fit_data(batch: SampleBatch, steps: list[dict], target_temp_c: float, base: int = 0):
    """(Segments, FitData) of ``steps`` (absolute indices) in ``batch`` (whose first sample is ``base``)."""
    from .. import segment
    from ..fit.common import FitData

    st = _rebased(batch, steps, base)
    seg = segment.from_steps(batch, st, target_temp_c, min_tracks=0, temp_tol_c=5.0, extend_static=False)
    return seg, FitData.from_batch(batch, seg)


# --- one track -------------------------------------------------------------------------------------


@dataclass
class TrackCheck:
    accepted: bool
    reason: str
    measurements: list
    rotation_deg: float
    peak_dps: float
    notes: list = field(default_factory=list)
    magnetic: str | None = None  # a magnetic disturbance at the track's rests (the operator decides)
    end_accel_g: np.ndarray | None = None  # the end rest's mean specific force (body, g): its pose
    pose_note: str = ""  # the end rest repeats an earlier pose: one line for the operator


# the end rest's gravity direction within this of an earlier rest's: the same pose again (marginal)
# unless the procedure's tracks.limits.new_pose_deg says otherwise. A unit put back on the same face
# of a flat bench comes within a degree or two; of 400 tracks the simulated hand plans from fresh
# poses (seeds 1-40, 10 tracks each), 1.5 % end within 5° of an earlier rest, 3.5 % within 10°.
NEW_POSE_LIMIT = Limit(low=0.0, marginal_low=5.0)


def _angle_deg(a, b) -> float:
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-300)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def nearest_pose(accel_g, poses) -> tuple[str, float] | None:
    """(label, angle °) of the earlier pose whose gravity direction (the rests' mean specific force,
    body frame) is nearest ``accel_g``'s; ``poses``: [(label, accel mean g)]. The accelerometer's
    calibration sees only that direction: a turn about the vertical gives it nothing new."""
    best = None
    for label, g in poses or ():
        if g is None:
            continue
        d = _angle_deg(accel_g, g)
        if best is None or d < best[1]:
            best = (label, d)
    return best


def pose_note(where: str, angle_deg: float) -> str:
    """The one line (≤ 78 characters: an 80x24 panel) for a track that ended in an earlier pose."""
    return f"ended where {where} ({angle_deg:.1f}° off): turn to a new attitude next"


def check_track(batch: SampleBatch, base: int, static_step: dict, track_step: dict, *, procedure,
                gyro_range_dps: float, initial: dict | None, dropped: int, poses=None) -> TrackCheck:
    """Judge one track attempt against the procedure's limits (see the procedure's [tracks]).
    ``poses``: the session's earlier rests as [(where, mean specific force g)] ("track 2 ended", "the
    static capture was"): an end rest in one of them again is judged by ``new_pose_deg`` (default
    :data:`NEW_POSE_LIMIT`, marginal: the accelerometer's calibration needs distinct poses)."""
    tp = procedure.tracks
    lim = tp.limits
    ms: list[Measurement] = []
    s0, s1 = int(track_step["start"]) - base, int(track_step["end"]) - base
    g = batch.gyro_dps[s0:s1]
    peak = float(np.abs(g).max()) if len(g) else float("nan")
    rng = float(gyro_range_dps)
    ms.append(Measurement.judge("peak_rate_dps", peak, "°/s",
                                Limit(high=rng * (1 - tp.saturation_margin), marginal_high=rng * (1 - tp.saturation_marginal)),
                                label="peak rate", fmt=".1f",
                                note=f"saturation: the gyro reaches its ±{rng:g} °/s range"))
    ms.append(Measurement.judge("dropped_samples", int(dropped), "", lim.get("dropped_samples", Limit(high=0)),
                                label="dropped samples", note="dropped samples: the link lost frames"))
    rot = float("nan")
    reason_fit = ""
    notes: list = []
    rb_s = ra_s = 0.0
    end_accel = start_accel = None
    try:
        seg, fd = fit_data(batch, [static_step, track_step], procedure.warmup.target_temp_c, base)
        ts = seg.tracks[0]
        td = fd.tracks[0]
        fs = seg.sample_rate_hz
        rb_s = (ts.rest_before.stop - ts.rest_before.start) / fs if ts.rest_before is not None else 0.0
        ra_s = (ts.rest_after.stop - ts.rest_after.start) / fs if ts.rest_after is not None else 0.0
        rot = float(td.rotation_deg)
        reason_fit = td.reason or ""
        notes = [f for f in td.flags]
        rests = [r for r in (td.rest_before, td.rest_after) if r is not None]
        if td.rest_after is not None:
            end_accel = np.asarray(td.rest_after.accel_mean_g, float)
        if td.rest_before is not None:
            start_accel = np.asarray(td.rest_before.accel_mean_g, float)
    except BenchtoolError as e:
        reason_fit = str(e)
        rests = []
    except Exception as e:  # a bug in the checks: the track cannot be judged, the session goes on
        reason_fit = f"cannot check the track ({type(e).__name__}: {e})"
        rests = []
    rest_lim = Limit(low=tp.min_rest_s, marginal_low=0.5 * (tp.min_rest_s + tp.rest_s))
    ms.append(Measurement.judge("rest_before_s", rb_s, "s", rest_lim, label="rest before", fmt=".1f",
                                note="no rest at the start: hold the sensor still before moving it"))
    ms.append(Measurement.judge("rest_after_s", ra_s, "s", rest_lim, label="rest after", fmt=".1f",
                                note="no rest at the end: hold the sensor still after moving it"))
    if rests and initial is not None and initial.get("b_norm_gauss"):
        b0, d0 = float(initial["b_norm_gauss"]), float(initial["dip_deg"])
        bch = max(abs(r.attitude.b_norm_gauss - b0) / b0 for r in rests)
        dch = max(abs(r.attitude.dip_deg - d0) for r in rests)
        if "b_change_rel" in lim:
            ms.append(Measurement.judge("b_change_rel", bch, "", lim["b_change_rel"], label="|B| change", fmt=".3f",
                                        note="magnetic disturbance: the field changed (iron or a magnet nearby?)"))
        if "dip_change_deg" in lim:
            ms.append(Measurement.judge("dip_change_deg", dch, "°", lim["dip_change_deg"], label="dip change",
                                        fmt=".2f", note="magnetic disturbance: the field's dip changed"))
    if rests and "g_norm_g" in lim:
        gdev = max(rests, key=lambda r: abs(r.attitude.g_norm_g - 1.0)).attitude.g_norm_g
        ms.append(Measurement.judge("rest_g_norm_g", gdev, "g", lim["g_norm_g"], label="|g| at rest", fmt=".3f",
                                    note="|g| at a rest is not 1 g: the sensor was not still"))
    if "rotation_deg" in lim:
        ms.append(Measurement.judge("rotation_deg", rot, "°", lim["rotation_deg"], label="rotation", fmt=".1f",
                                    note="too small a rotation: turn the sensor further (scale needs large angles)"))
    note = ""
    if end_accel is not None and (poses or start_accel is not None):
        near = nearest_pose(end_accel, ([("it started", start_accel)] if start_accel is not None else [])
                            + list(poses or []))
        if near is not None:
            plim = lim.get("new_pose_deg", NEW_POSE_LIMIT)
            m = Measurement.judge("new_pose_deg", near[1], "°", plim, label="new pose", fmt=".1f",
                                  note=f"no new pose: {pose_note(*near)}")
            ms.append(m)
            if m.outcome != PASS:
                note = pose_note(*near)
    magnetic = None
    mag = [m for m in ms if m.name in MAGNETIC and m.outcome == FAIL]
    if mag:
        magnetic = "; ".join(f"{m.label} {m.value_text()} (limit {m.limit_text()})" for m in mag)
    bad = next((m for m in ms if m.outcome == FAIL and m.name not in MAGNETIC), None)
    if bad is not None:
        reason = bad.note.split(":")[0] + f": {bad.label} {bad.value_text()}"
        if bad.limit is not None:
            reason += f" (limit {bad.limit_text()})"
        if bad.name == "peak_rate_dps":
            reason = saturation_reason(peak, rng, bad.limit_text())
        return TrackCheck(False, reason, ms, rot, peak, notes, magnetic, end_accel, note)
    if reason_fit:
        return TrackCheck(False, reason_fit, ms, rot, peak, notes, magnetic, end_accel, note)
    return TrackCheck(True, "", ms, rot, peak, notes, magnetic, end_accel, note)


MAGNETIC = ("b_change_rel", "dip_change_deg")


def saturation_reason(peak_dps: float, range_dps: float, limit_text: str) -> str:
    return (f"saturation: peak {peak_dps:.0f} °/s, beyond the ±{range_dps:g} °/s range's margin "
            f"(limit {limit_text}); turn more slowly")


# --- how well determined, and what next -----------------------------------------------------------


def _column_weights(v: np.ndarray) -> np.ndarray:
    """Weight of each body axis j in a direction v of the 9 scale/cross parameters: the parameters
    a rotation about axis j informs are column j of K (scale j and cross i<-j)."""
    w = np.zeros(3)
    for j in range(3):
        w[j] += v[j] ** 2  # scale_j
    for k, (i, j) in enumerate(CROSS_IDX):
        w[j] += v[3 + k] ** 2
    return w


@dataclass
class Advice:
    sigmas: list  # [(label, sigma or None when undetermined, unit)]: 12 entries
    undetermined: int
    next_axis: str | None  # "x" | "y" | "z"
    text: str
    source: str  # "fit" or "information"

    def to_dict(self) -> dict:
        return {"sigmas": [list(s) for s in self.sigmas], "undetermined": self.undetermined,
                "next_axis": self.next_axis, "text": self.text, "source": self.source}


def advise(fd, *, rel_tol: float = 1e-9, information_only: bool = False) -> Advice:
    """σ of each parameter from the tracks so far, and the rotation axis that helps most next.

    With enough tracks for the 3-D fit its covariance is used; before that, the information matrix
    ``J^T J`` of the whitened problem at the current estimate (static bias, K = I): parameters in its
    null space are undetermined. The advice is the body axis whose column of K (scale and the
    cross-couplings it feeds) carries most of the weakest direction of the scale/cross block."""
    from ..fit import threed
    from ..fit.common import pack

    H = None
    cov = None
    source = "information"
    try:
        if information_only:
            raise ValueError("the information matrix only")
        res = threed.fit(fd, min_tracks=3)
        cov = np.asarray(res.extra.get("statistical_covariance", res.covariance), float)
        source = "fit"
    except (BenchtoolError, np.linalg.LinAlgError, ValueError):
        cov = None
    if cov is None:
        used = fd.used_tracks
        if not used:
            H = np.zeros((12, 12))
            bs = np.asarray(fd.static.gyro_sigma_mean_dps, float)
            H[:3, :3] = np.diag(1.0 / np.maximum(bs, 1e-12) ** 2)
        else:
            prob = threed._Problem(fd, 0.5 * fd.bias_instability_dps)
            theta = pack(fd.static.gyro_mean_dps, np.zeros(3), np.zeros((3, 3)))
            _, J = prob.evaluate(theta)
            H = J.T @ J
    sig = np.full(12, np.nan)
    if cov is not None:
        sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
        C = cov[3:, 3:]  # marginal covariance of scale/cross
        ev, V = np.linalg.eigh(0.5 * (C + C.T))
        v = V[:, -1]
        weights = _column_weights(v)
        null = 0
    else:
        ev, V = np.linalg.eigh(0.5 * (H + H.T))
        lam_max = max(float(ev.max()), 1e-300)
        nullmask = ev <= rel_tol * lam_max
        Vn = V[:, nullmask]
        undet = (Vn ** 2).sum(axis=1) > 1e-6 if nullmask.any() else np.zeros(12, bool)
        inv = np.where(nullmask, 0.0, 1.0 / np.where(nullmask, 1.0, ev))
        var = (V ** 2) @ inv
        sig = np.where(undet, np.nan, np.sqrt(np.maximum(var, 0.0)))
        # Schur complement on scale/cross (the bias is pinned by the static capture)
        Hbb, Hbs, Hss = H[:3, :3], H[:3, 3:], H[3:, 3:]
        try:
            S = Hss - Hbs.T @ np.linalg.solve(Hbb, Hbs)
        except np.linalg.LinAlgError:
            S = Hss
        es, Vs = np.linalg.eigh(0.5 * (S + S.T))
        smax = max(float(es.max()), 1e-300)
        weak = es <= max(rel_tol * smax, es.min() * (1 + 1e-9))
        weights = sum(_column_weights(Vs[:, k]) for k in np.flatnonzero(weak))
        null = int(undet.sum())
    sigmas = []
    for k, lab in enumerate(PARAM_LABELS):
        unit = "°/s" if k < 3 else ""
        s = sig[k]
        sigmas.append((lab, None if not np.isfinite(s) else float(s), unit))
    axis = AXES[int(np.argmax(weights))] if np.sum(weights) > 0 else None
    if axis is None:
        text = "any large rotation helps"
    else:
        j = AXES.index(axis)
        others = [f"{AXES[i]}{axis}" for i in range(3) if i != j]
        worst = "the least determined" if null == 0 else "not yet determined"
        text = f"next: turn mostly about {axis.upper()} (scale {axis}, cross {', '.join(others)}: {worst})"
    return Advice(sigmas, null, axis, text, source)


# --- the session's fit and profile ----------------------------------------------------------------


def analyse_session(batch: SampleBatch, steps: list[dict], *, method: str, target_temp_c: float, min_tracks: int,
                    prior: str = "auto"):
    """Fit the session: :func:`benchtool.replay.analyse` (the same code as `benchtool replay`, so
    a replay of the capture gives the same profile). ``prior``: the procedure's ``fit.prior``
    (:func:`benchtool.replay.prior_for`; "auto": the alignment prior for the ADIS16405).
    Returns an object with ``.fit`` (FitResult), ``.segments`` and ``.warnings``."""
    from ..replay import analyse

    return analyse(batch, steps, method=method, target_temp_c=target_temp_c, min_tracks=min_tracks, prior=prior)


def build_profile(analysis, serial: str, capture_sha256: str, device_info, capture_path=None,
                  frames: int | None = None) -> dict:
    """The profile of a session: :func:`benchtool.replay.build_profile` if present, else the same
    fields here (schema benchtool.profile/1)."""
    try:
        from ..replay import build_profile as bp
    except ImportError:
        bp = None
    if bp is not None:
        try:
            return bp(analysis, serial, capture_sha256, device_info, capture_path=capture_path, frames=frames)
        except TypeError:
            return bp(analysis, serial, capture_sha256, device_info)
    from ..profiles import SCHEMA

    r = analysis.fit
    dev = {"model": "ADIS16405", "serial": serial}
    if device_info is not None:
        d = device_info.to_dict() if hasattr(device_info, "to_dict") else dict(device_info)
        dev.update({k: v for k, v in d.items() if v is not None and k != "serial"})
    L = lambda x: np.asarray(x, float).tolist()  # noqa: E731
    return {
        "schema": SCHEMA,
        "device": dev,
        "conditions": {"temperature_c": float(r.temperature_c)},
        "gyro": {"bias_dps": L(r.bias_dps), "bias_sigma_dps": L(r.bias_sigma_dps), "scale": L(r.scale),
                 "scale_sigma": L(r.scale_sigma), "cross": L(r.cross), "cross_sigma": L(r.cross_sigma)},
        "fit": {"method": r.method, "tracks_used": [t.name for t in r.tracks if t.used],
                "residual_before_deg": float(r.residual_before_deg), "residual_after_deg": float(r.residual_after_deg)},
        "capture": {"sha256": capture_sha256},
    }


PARAM_KEYS = tuple([f"bias_{a}" for a in AXES] + [f"scale_{a}" for a in AXES]
                   + [f"cross_{AXES[i]}{AXES[j]}" for i, j in CROSS_IDX])


def _posterior_sigmas(res) -> dict:
    out = {}
    for i, a in enumerate(AXES):
        out[f"bias_{a}"] = float(res.bias_sigma_dps[i])
        out[f"scale_{a}"] = float(res.scale_sigma[i])
    for i, j in CROSS_IDX:
        out[f"cross_{AXES[i]}{AXES[j]}"] = float(res.cross_sigma[i][j])
    return out


def prior_fractions(res) -> dict:
    """name -> share of the parameter's information that came from the prior (0 without one)."""
    pf = (getattr(res, "extra", None) or {}).get("prior_fraction") or {}
    return {k: float(pf.get(k, 0.0)) for k in PARAM_KEYS}


def data_sigmas(res) -> dict:
    """name -> σ from the data alone (inf where the prior set it all): the fit's own
    ``extra["sigma_data"]`` when it gives one, else 1/σ_data² = 1/σ_post² − 1/σ_prior², i.e.
    σ_data = σ_post / sqrt(1 − prior fraction)."""
    post = _posterior_sigmas(res)
    given = (getattr(res, "extra", None) or {}).get("sigma_data")
    if isinstance(given, dict):
        return {k: float(given.get(k, post[k])) for k in PARAM_KEYS}
    if given is not None:
        try:
            arr = np.asarray(given, float).reshape(-1)
            if arr.size >= 12:
                return {k: float(arr[i]) for i, k in enumerate(PARAM_KEYS)}
        except (TypeError, ValueError):
            pass
    pf = prior_fractions(res)
    out = {}
    for k in PARAM_KEYS:
        f = pf[k]
        out[k] = post[k] / math.sqrt(1.0 - f) if f < 0.999 else math.inf
    return out


def prior_set(res, threshold: float = 0.5) -> list:
    """Parameters the prior set rather than the data (more than half their information from it)."""
    pf = prior_fractions(res)
    return [k for k in PARAM_KEYS if pf[k] > threshold]


def label_of(key: str) -> str:
    return key.replace("_", " ")


def labels_of(keys) -> str:
    """Parameter names, grouped: "scale z, cross xy, xz, zy"."""
    out = []
    for kind in ("bias", "scale", "cross"):
        ks = [k.split("_")[1] for k in keys if k.startswith(kind + "_")]
        if ks:
            out.append(f"{kind} {', '.join(ks)}")
    return ", ".join(out)


def prior_advice(res) -> str | None:
    """The extra track that would let the data set the prior-set parameters: a turn about body
    axis j informs scale j and the cross terms of column j (the response of the other axes to j)."""
    ps = prior_set(res)
    if not ps:
        return None
    w = {a: 0 for a in AXES}
    for k in ps:
        if k.startswith("scale_"):
            w[k[-1]] += 1
        elif k.startswith("cross_"):
            w[k[-1]] += 1
    axis = max(AXES, key=lambda a: w[a]) if any(w.values()) else None
    names = labels_of(ps)
    if axis is None:
        return f"set by the prior, not the data (P): {names}"
    return (f"set by the prior, not the data (P): {names}; an extra track to a new attitude, turning mostly "
            f"about {axis.upper()}, lets the data set them")


def fit_measurements(res, procedure) -> list:
    """The Fit step's judged measurements (procedure [fit.limits]). The σ limits judge the data's
    own σ (what the tracks determine), never the prior's width."""
    lim = procedure.fit.limits
    ms = []
    drifts = [t.drift_after_dpm for t in res.tracks if t.used and math.isfinite(t.drift_after_dpm)]
    rms = float(np.sqrt(np.mean(np.square(drifts)))) if drifts else float("nan")
    ms.append(Measurement.judge("drift_after_dpm", rms, "°/min", lim.get("drift_after_dpm"),
                                label="drift after", fmt=".2f"))
    sd = data_sigmas(res)
    ps = set(prior_set(res))
    for kind, name in (("scale", "scale_sigma"), ("cross", "cross_sigma")):
        keys = [k for k in PARAM_KEYS if k.startswith(kind + "_")]
        worst_k = max(keys, key=lambda k: sd[k])
        v = sd[worst_k]
        prior_keys = [k for k in keys if k in ps]
        note = (f"P, set by the prior: {labels_of(prior_keys)}" if prior_keys else "")
        label = f"{kind} σ (data)"
        if math.isfinite(v):
            ms.append(Measurement.judge(name, v, "", lim.get(name), label=label, fmt=".4f", note=note))
        else:
            out = FAIL if lim.get(name) is not None else "info"
            ms.append(Measurement.verdict(name, f"{label_of(worst_k)}: prior only", out, label=label,
                                          note=note or "the data do not determine it"))
    ms.append(Measurement.info("tracks_used", int(res.tracks_used), label="tracks used"))
    ms.append(Measurement.info("reduced_chi2", float(res.reduced_chi2), label="reduced χ²", fmt=".2f"))
    return ms


def fit_table(res) -> dict:
    """What the results screen shows: parameters ± 1σ (with the prior's share and the data's own
    σ) and the per-track report."""
    rows = []
    for i, a in enumerate(AXES):
        rows.append({"param": f"bias {a}", "value": float(res.bias_dps[i]), "sigma": float(res.bias_sigma_dps[i]),
                     "unit": "°/s"})
    for i, a in enumerate(AXES):
        rows.append({"param": f"scale {a}", "value": float(res.scale[i]) * 1e6,
                     "sigma": float(res.scale_sigma[i]) * 1e6, "unit": "ppm"})
    for i, j in CROSS_IDX:
        rows.append({"param": f"cross {AXES[i]}{AXES[j]}", "value": float(res.cross[i][j]) * 1e6,
                     "sigma": float(res.cross_sigma[i][j]) * 1e6, "unit": "ppm"})
    pf = prior_fractions(res)
    sd = data_sigmas(res)
    for r, k in zip(rows, PARAM_KEYS):
        r["key"] = k
        r["prior_fraction"] = pf[k]
        r["prior_set"] = pf[k] > 0.5
        r["sigma_data"] = sd[k] * (1e6 if r["unit"] == "ppm" else 1.0)
    tracks = [{"name": t.name, "used": bool(t.used), "reason": t.reason, "rotation_deg": float(t.rotation_deg),
               "gravity_only": bool(getattr(t, "gravity_only", False)),
               "residual_before_deg": float(t.residual_before_deg), "residual_after_deg": float(t.residual_after_deg),
               "drift_before_dpm": float(t.drift_before_dpm), "drift_after_dpm": float(t.drift_after_dpm)}
              for t in res.tracks]
    return {"method": res.method, "rows": rows, "tracks": tracks, "temperature_c": float(res.temperature_c),
            "residual_before_deg": float(res.residual_before_deg), "residual_after_deg": float(res.residual_after_deg),
            "reduced_chi2": float(res.reduced_chi2), "notes": list(res.notes), "elapsed_s": float(res.elapsed_s),
            "prior_set": [label_of(k) for k in prior_set(res)], "prior_advice": prior_advice(res)}


def magnetic_cost(fd, name: str) -> str:
    """What keeping track ``name`` gravity-only costs, from the information the tracks so far
    carry (data only, no prior): e.g. "2 equations instead of 3; worst scale/cross σ 900 ppm
    instead of 640 ppm". Never raises (the cost is a help)."""
    td = next((t for t in fd.tracks if t.name == name), None)
    eq = "2 equations instead of 3 (its turn about the vertical is not measured)"
    if td is None:
        return eq
    was = td.gravity_only
    n_go = sum(2 if (t.gravity_only or t is td) else 3 for t in fd.used_tracks)
    if n_go < 9:
        eq += f": {n_go} of the 9 the fit needs so far"

    def worst(a: Advice):
        vals = [s for _, s, _ in a.sigmas[3:]]
        return None if any(v is None for v in vals) else max(vals)

    try:
        td.gravity_only = True
        w_go = worst(advise(fd, information_only=True))
        td.gravity_only = False
        w_full = worst(advise(fd, information_only=True))
    except Exception:  # noqa: BLE001  (a help: fall back to the count of equations)
        return eq
    finally:
        td.gravity_only = was
    if w_go is None and w_full is not None:
        return f"{eq}; scale/cross stay undetermined until more tracks (redone: ≤ {w_full * 1e6:.0f} ppm)"
    if w_go is None or w_full is None:
        return eq
    return f"{eq}; worst scale/cross σ {w_go * 1e6:.0f} ppm instead of {w_full * 1e6:.0f} ppm"


def fit_shortfall(batch: SampleBatch, steps: list[dict], *, target_temp_c: float, min_tracks: int,
                  extra_left: int, auto: bool = False) -> str | None:
    """None if the tracks give the 3-D fit enough to run, else one sentence: what is missing and
    what to do, e.g. "3 tracks give 8 of the 9 equations the fit needs (track2 gravity-only:
    magnetic disturbance): one more track to a new attitude, turning mostly about Y (e: extra
    track)."."""
    try:
        _, fd = fit_data(batch, steps, target_temp_c, 0)
    except BenchtoolError:
        return None  # the fit's own error says it
    used = fd.used_tracks
    eq = sum(2 if t.gravity_only else 3 for t in used)
    need_tracks = max(min_tracks, 3)
    if len(used) >= need_tracks and eq >= 9:
        return None
    why = [f"{t.name} gravity-only" + (": magnetic disturbance" if t.magnetic else "")
           for t in used if t.gravity_only]
    why += [f"{t.name} not usable: {t.reason}" for t in fd.tracks if not t.used]
    n = len(used)
    tracks = f"{n} usable track{'s' if n != 1 else ''}"
    what = (f"{tracks} give{'s' if n == 1 else ''} {eq} of the 9 equations the fit needs" if eq < 9 else
            f"{tracks}, the fit needs {need_tracks}")
    if why:
        what += f" ({'; '.join(why)})"
    more = max(need_tracks - len(used), -(-(9 - eq) // 3), 1)
    try:
        axis = advise(fd, information_only=True).next_axis
    except Exception:  # noqa: BLE001
        axis = None
    turn = f", turning mostly about {axis.upper()}" if axis else ""
    # each to a new attitude: the accelerometer's references are calibrated from the distinct poses
    todo = f"{'one more track' if more == 1 else f'{more} more tracks'} to a new attitude{turn}"
    if extra_left >= more:
        todo += "" if auto else " (e: extra track)"
    else:
        todo += (f", but the procedure allows {extra_left} more (tracks.extra_max)"
                 + ("" if auto else ": x to end as failed, then a new session"))
    return f"{what[:1].upper()}{what[1:]}: {todo}."


def readable_fit_error(msg: str, limit: int = 200) -> str:
    """A fit error short enough for the screen (the whole text stays in the record)."""
    msg = " ".join(str(msg).split())
    return msg if len(msg) <= limit else msg[: limit - 1].rstrip() + "…"
