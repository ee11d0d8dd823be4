"""Replay: a capture (session directory or bare dump) -> segments -> fit -> calibration profile.

The same path serves ``benchtool replay``, the demo and the guided session's final fit:
:func:`analyse` works on a decoded batch and (optionally) a session's steps; :func:`build_profile`
turns the result into a profile; :func:`replay_capture` does it all for a file.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import BenchtoolError, __version__
from . import segment
from .batch import SampleBatch
from .capture import Capture, open_capture, steps_from_events
from .fit import paper, threed
from .fit.common import AXES, FitData, FitResult
from . import sensors
from .sensors.model import DeviceInfo

METHODS = {"3d": threed, "paper": paper}  # modules with fit(data, min_tracks=...)


@dataclass
class Analysis:
    method: str
    segments: segment.Segments
    data: FitData
    fit: FitResult
    steps: list | None
    warnings: list = field(default_factory=list)
    segment_s: float = 0.0
    prepare_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.segment_s + self.prepare_s + self.fit.elapsed_s


PRIORS = ("auto", "alignment", "datasheet", "wide", "none")


def check_prior(prior: str, has_datasheet: bool = True) -> str:
    """``--prior`` for a recording whose sensor model's datasheet figures are known
    (``has_datasheet``) or not (an imported recording: another IMU): one of :data:`PRIORS`, else
    refused; "alignment" and "datasheet" name the model's datasheet figures, so for another IMU
    they are refused too (one line, before any work), never the ADIS16405's figures instead."""
    if prior not in PRIORS:
        raise BenchtoolError(f"unknown prior {prior!r} ({', '.join(PRIORS)})")
    if prior in ("alignment", "datasheet") and not has_datasheet:
        raise BenchtoolError(f"--prior {prior}: this recording (imported IMU) has no datasheet figures; "
                             f"use --prior wide")
    return prior


def prior_for(batch, prior: str = "auto") -> dict:
    """The 3d fit's prior keywords: "alignment" (the default for the ADIS16405: 2 % scale, 0.0101
    cross: the gyro relative to the accelerometer frame, both triads' axis-to-frame alignment; what
    the fitted cross-coupling is), "datasheet" (2 % scale, 0.001 cross: the gyro's own axis-to-axis
    figure only, narrower than what is fitted; earlier profiles' default), both from the batch's
    sensor model; "wide" (10 % and 0.1, for other IMUs), "none"; "auto": wide for an imported
    recording (no sensor model: :func:`check_prior` refuses the two named ones there), else the
    alignment prior."""
    sensor = getattr(batch, "sensor", None)
    scale, cross = threed.named_prior(check_prior(prior, sensor is not None), sensor)
    return {"prior_scale_sigma": scale, "prior_cross_sigma": cross}


def _nonnegative_option(v: float | None, flag: str, what: str) -> float | None:
    """An optional figure given on the command line: None (the default) or a finite number >= 0."""
    if v is None:
        return None
    v = float(v)
    if not (math.isfinite(v) and v >= 0.0):
        raise BenchtoolError(f"{flag} {v:g}: must be a finite number >= 0 ({what})")
    return v


def check_bias_instability(v: float | None) -> float | None:
    """``--bias-instability``: None (the default figure) or a finite number >= 0 (°/s)."""
    return _nonnegative_option(v, "--bias-instability", "°/s; your IMU's in-run bias instability")


def check_accel_allowance(v: float | None) -> float | None:
    """``--accel-allowance``: None (the sensor model's figure, the wide one for an imported IMU) or a
    finite number >= 0 (g)."""
    return _nonnegative_option(v, "--accel-allowance", "g; your accelerometer's systematic error at a rest after its bias")


def analyse(batch: SampleBatch, steps: list | None = None, *, method: str = "3d",
            target_temp_c: float | None = segment.TARGET_TEMP_C, min_tracks: int = 3, prior: str = "auto",
            g_sensitivity: bool = False, accel_model: str = "auto",
            bias_instability_dps: float | None = None, accel_allowance_g: float | None = None) -> Analysis:
    """Segment ``batch`` (by the session's steps when given, else automatically) and fit it.

    ``target_temp_c=None``: no temperature gating (a recording without a heater, e.g. imported).
    ``prior``: see :func:`prior_for`. ``g_sensitivity``: also fit the gyro's g-sensitivity where
    the data excite it (3d only). ``accel_model``: see :meth:`FitData.from_batch`.
    ``bias_instability_dps``: the gyro's in-run bias instability (°/s) for the bias sigma and the
    wander allowance; None: the ADIS16405's datasheet figure for its captures, an imported IMU's
    own, measured from the static capture (:meth:`FitData.from_batch`). ``accel_allowance_g``: the
    accelerometer's systematic allowance at each rest (g per axis); None: the sensor model's (the
    wide one for an imported IMU) until a calibration from many poses measures its own."""
    if method not in METHODS:
        raise BenchtoolError(f"unknown fit method {method!r} (choose from {', '.join(METHODS)})")
    bias_instability_dps = check_bias_instability(bias_instability_dps)
    accel_allowance_g = check_accel_allowance(accel_allowance_g)
    kw = {"min_tracks": min_tracks}
    if method == "3d":
        kw.update(prior_for(batch, prior))  # before any work: a prior the recording has no figures for
        if g_sensitivity:
            kw["g_sensitivity"] = True
    elif g_sensitivity:
        raise BenchtoolError("the g-sensitivity is fitted by the 3d method only")
    if len(batch) < 100:
        raise BenchtoolError(f"only {len(batch)} samples: too short for a calibration")
    t0 = time.perf_counter()
    if steps:
        seg = segment.from_steps(batch, steps, target_temp_c)
    else:
        seg = segment.auto(batch, target_temp_c)
    seg.require(min_tracks)
    t1 = time.perf_counter()
    data = FitData.from_batch(batch, seg, accel_model=accel_model, bias_instability_dps=bias_instability_dps,
                              accel_sys_sigma_g=accel_allowance_g)
    t2 = time.perf_counter()
    result = METHODS[method].fit(data, **kw)
    warnings = list(seg.warnings)
    return Analysis(method, seg, data, result, steps, warnings, t1 - t0, t2 - t1)


def reference_sections(data: FitData) -> dict:
    """The profile's optional ``[accel]`` and ``[mag]`` sections from a fit's reference
    self-calibration (empty when there was none)."""
    L = lambda x: np.asarray(x, float).tolist()  # noqa: E731
    out: dict = {}
    ac = getattr(data, "accel_cal", None)
    cal = getattr(data, "calibration", {}) or {}
    conv = "a_meas = (I + diag(scale) + cross) a_true + bias_g (g); cross symmetric"
    if ac is not None:
        out["accel"] = {"model": conv, "level": ac.level, "poses": int(ac.n_poses), "rests": int(ac.n_rests),
                        "bias_g": L(ac.bias_g), "bias_sigma_g": L(ac.bias_sigma_g),
                        "scale": L(ac.scale), "scale_sigma": L(ac.scale_sigma),
                        "cross": L(ac.cross), "cross_sigma": L(ac.cross_sigma),
                        "rms_g": float(ac.rms_g), "reference_allowance_g": float(ac.sys_sigma_g)}
        if ac.mag_rotation is not None:
            out["accel"]["dip_deg"] = float(ac.dip_deg)
    elif isinstance(cal.get("accel_bias"), dict) and cal["accel_bias"].get("ok"):
        ab = cal["accel_bias"]
        out["accel"] = {"model": conv, "level": "bias", "poses": int(getattr(data, "n_poses", 0)),
                        "rests": int(ab.get("n_rests", 0)),
                        "bias_g": L(ab["bias_g"]), "bias_sigma_g": L(ab["sigma_g"])}
    mc = getattr(data, "mag_cal", None)
    if mc is not None:
        m = {"model": "m_cal = soft_iron (m_meas - hard_iron_gauss) [then rotation]; |m_cal| = field_gauss",
             "hard_iron_gauss": L(mc.hard_iron_gauss), "soft_iron": L(mc.soft_inv),
             "field_gauss": float(mc.field_gauss), "rms_gauss": float(mc.rms_gauss), "coverage": float(mc.coverage)}
        if mc.hard_iron_sigma_gauss is not None:
            m["hard_iron_sigma_gauss"] = L(mc.hard_iron_sigma_gauss)
            m["soft_iron_sigma"] = L(mc.soft_inv_sigma)
        if ac is not None and ac.mag_rotation is not None:
            m["rotation"] = L(ac.mag_rotation)  # field frame -> accelerometer frame
            m["rotation_sigma_deg"] = L(ac.mag_rotation_sigma_deg)
        out["mag"] = m
    return out


def _model_name(analysis: Analysis, info: DeviceInfo | None) -> str:
    """The profile's device model: the INFO frame's, else the fitted batch's sensor's, else the default."""
    if info is not None:
        return info.sensor.name
    sensor = getattr(getattr(analysis, "data", None), "sensor", None)
    return sensor.name if sensor is not None else sensors.DEFAULT_NAME


def build_profile(analysis: Analysis, serial: str, capture_sha256: str,
                  device_info: DeviceInfo | None = None, capture_path: str | None = None,
                  frames: int | None = None, model: str | None = None) -> dict:
    r = analysis.fit
    info = device_info
    L = lambda x: np.asarray(x, float).tolist()  # noqa: E731
    prof = {
        "schema": "benchtool.profile/1",
        "tool_version": __version__,
        "device": {"model": model or _model_name(analysis, info), "serial": serial},
        "conditions": {"temperature_c": round(float(r.temperature_c), 3)},
        "gyro": {
            "bias_dps": L(r.bias_dps), "bias_sigma_dps": L(r.bias_sigma_dps),
            "scale": L(r.scale), "scale_sigma": L(r.scale_sigma),
            "cross": L(r.cross), "cross_sigma": L(r.cross_sigma),
        },
        "fit": {
            "method": r.method,
            **({"prior": (r.extra or {})["prior"]} if (r.extra or {}).get("prior") else {}),
            "tracks_used": int(r.tracks_used),
            "residual_before_deg": float(r.residual_before_deg),
            "residual_after_deg": float(r.residual_after_deg),
            "reduced_chi2": float(r.reduced_chi2) if math.isfinite(r.reduced_chi2) else float("nan"),
            "elapsed_ms": round(r.elapsed_s * 1e3, 3),
            "tracks": [t.to_dict() for t in r.tracks],
            "notes": list(r.notes),
        },
        "capture": {"sha256": capture_sha256},
    }
    gs = (r.extra or {}).get("g_sensitivity")
    if gs:
        prof["gyro"]["g_sensitivity_dps_per_g"] = L(gs["G_dps_per_g"])
        prof["gyro"]["g_sensitivity_sigma_dps_per_g"] = L(gs["sigma_dps_per_g"])
    data = getattr(analysis, "data", None)
    if data is not None:
        prof.update(reference_sections(data))
        if math.isfinite(getattr(data, "bias_instability_dps", math.nan)):
            # the figure in the bias sigma, and whose it is (a device fact belongs to its device)
            prof["fit"]["bias_instability_dps"] = float(data.bias_instability_dps)
            if getattr(data, "bias_instability_source", ""):
                prof["fit"]["bias_instability_source"] = str(data.bias_instability_source)
        if math.isfinite(getattr(data, "accel_sys_sigma_g", math.nan)) and getattr(data, "accel_allowance_source", ""):
            prof["fit"]["accel_allowance_g"] = float(data.accel_sys_sigma_g)
            prof["fit"]["accel_allowance_source"] = str(data.accel_allowance_source)
    if info is not None:
        prof["device"].update({"prod_id": info.prod_id, "firmware": info.firmware,
                               "gyro_range_dps": info.gyro_range_dps, "smpl_prd": info.smpl_prd})
    if capture_path is not None:
        prof["capture"]["path"] = str(capture_path)
    if frames is not None:
        prof["capture"]["frames"] = int(frames)
    return prof


def _pm(v: float, s: float, fmt: str) -> str:
    """``v ± s``: the value with its sign (``fmt``), the sigma without (it is never negative)."""
    return f"{v:{fmt}} ± {s:{fmt.replace('+', '')}}" if math.isfinite(s) else f"{v:{fmt}} (no σ)"


def format_result(a: Analysis) -> str:
    r = a.fit
    temp = f"temperature {r.temperature_c:.2f} °C" if math.isfinite(r.temperature_c) else "temperature not measured"
    out = [f"method {r.method}: {r.tracks_used} track(s) used, {temp}, fit {r.elapsed_s * 1e3:.1f} ms"]
    out.append("")
    out.append(f"{'axis':<5}{'bias (°/s)':>22}{'scale error':>24}")
    for i, ax in enumerate(AXES):
        out.append(f"{ax:<5}{_pm(r.bias_dps[i], r.bias_sigma_dps[i], '+.4f'):>22}"
                   f"{_pm(r.scale[i], r.scale_sigma[i], '+.5f'):>24}")
    out.append("")
    out.append("cross-coupling cross[i][j] (sensitivity of axis i to rate about j):")
    for i, ax in enumerate(AXES):
        cells = []
        for j in range(3):
            cells.append(f"{'—':>22}" if i == j else f"{_pm(r.cross[i, j], r.cross_sigma[i, j], '+.5f'):>22}")
        out.append(f"  {ax}  " + "".join(cells))
    out.append("")
    out.append(f"{'track':<10}{'used':<6}{'rotation':>10}{'length':>9}{'residual before':>17}{'after':>10}"
               f"{'drift before':>15}{'after':>12}")
    for t in r.tracks:
        used = "yes" if t.used else "no"
        out.append(f"{t.name:<10}{used:<6}{t.rotation_deg:>8.1f} °{t.duration_s:>7.1f} s"
                   f"{t.residual_before_deg:>15.3f} °{t.residual_after_deg:>8.3f} °"
                   f"{t.drift_before_dpm:>9.2f} °/min{t.drift_after_dpm:>6.3f} °/min")
    for t in r.tracks:
        if not t.used:
            out.append(f"  {t.name} rejected: {t.reason}")
        elif t.flags:
            out.append(f"  {t.name}: {'; '.join(t.flags)}")
    out.append("")
    out.append(f"residual (RMS over used tracks): before {r.residual_before_deg:.3f} °, "
               f"after {r.residual_after_deg:.4f} °")
    if math.isfinite(r.reduced_chi2):
        out.append(f"fit quality: χ²/dof = {r.chi2:.1f}/{r.dof} = {r.reduced_chi2:.2f}")
    for n in r.notes:
        out.append(f"note: {n}")
    for w in a.warnings:
        out.append(f"warning: {w}")
    return "\n".join(out)


@dataclass
class ReplayOutcome:
    capture: Capture
    analysis: Analysis
    serial: str
    profile: dict
    profile_path: Path | None
    previous: dict | None
    decode_s: float
    stats: object = None  # the capture's DecodeStats (read in chunks for a long session)


REPLAY_STATIC_MAX_S = 600.0  # a longer static step: the fit reads its last 10 min (nearest the tracks)


def _remap(p, drops):
    """Position ``p`` of the whole capture in the batch that lacks the ``drops`` ranges."""
    if p is None:
        return None
    return int(p) - sum(max(0, min(int(p), b) - a) for a, b in drops)


def _decode_for_fit(cap: Capture, on_batch=None):
    """A session with a static step longer than REPLAY_STATIC_MAX_S (an overnight run), read in
    chunks keeping only what the fit reads: every sample but the static step's head. Returns
    ``(batch, stats, info, steps, note)`` or None for a capture that needs no trimming.
    ``on_batch(batch)`` (optional) sees every decoded chunk, trimmed or not (``benchtool report``
    spills the whole capture in the same pass)."""
    from . import stream
    from .batch import SampleBatch

    if not cap.is_session or cap.is_imported:
        return None
    raw = steps_from_events(cap.events)
    info, _ = stream.probe(cap.raw_path)
    rate = info.nominal_rate_hz if info is not None else 819.2
    keep_n = int(REPLAY_STATIC_MAX_S * rate)
    drops, names = [], []
    for s in raw:
        if s.get("kind") != "static" or s.get("outcome") == "redo" or s.get("start") is None or s.get("end") is None:
            continue
        if s["end"] - s["start"] > keep_n:
            drops.append((int(s["start"]), int(s["end"]) - keep_n))
            names.append((s.get("step"), (s["end"] - s["start"]) / rate))
    if not drops:
        return None
    drops.sort()
    pieces = []
    with stream.progress(cap.size_bytes, f"decoding {cap.raw_path.name}") as bar:
        sd = stream.StreamDecode(cap.raw_path, on_bytes=bar.update)
        for b in sd:
            if on_batch is not None:
                on_batch(b)
            keep = np.ones(len(b), bool)
            for a, e in drops:
                keep &= ~((b.index >= a) & (b.index < e))
            if keep.all():
                pieces.append(b)
            elif keep.any():
                pieces.append(b[np.flatnonzero(keep)])
    batch = SampleBatch.concat(pieces)
    n_total = sd.stats.frames
    steps = []
    for s in usable_steps(raw, n_total, cap.warnings):
        s = dict(s)
        for k in ("start", "end", "start_sample", "end_sample"):
            if k in s:
                s[k] = _remap(s[k], drops)
        steps.append(s)
    note = "; ".join(f"static step '{nm}' lasts {dur:.0f} s: the fit reads its last {REPLAY_STATIC_MAX_S:.0f} s "
                     f"(nearest the tracks); its noise over the whole step: benchtool noise" for nm, dur in names)
    return batch, sd.stats, (sd.info if sd.infos else info), steps, note


def _target_temp(cap: Capture) -> float | None:
    """The heater's target temperature the session was taken at (34 °C by default); None (no
    temperature gating) for an imported recording unless its metadata name one."""
    if getattr(cap, "is_imported", False):
        v = cap.meta.get("target_temp_c") if isinstance(cap.meta, dict) else None
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None
    proc = cap.meta.get("procedure") if isinstance(cap.meta, dict) else None
    if isinstance(proc, dict):
        for key in ("target_temp_c", "temperature_c"):
            if isinstance(proc.get(key), (int, float)):
                return float(proc[key])
    return segment.TARGET_TEMP_C


def usable_steps(steps: list[dict], n_samples: int, warnings: list | None = None) -> list[dict]:
    """The steps a fit reads: a redone step is superseded by its redo; a step the session never
    ended (a crash, an unplugged cable) runs to the end of the data. A step beyond the data (raw
    bytes that end before their events: a truncated copy) is cut at the end of the data or
    dropped, with one warning in ``warnings``."""
    out, cut, dropped = [], [], []
    for s in steps:
        if s.get("start") is None or s.get("outcome") == "redo":
            continue
        s = dict(s)
        if s.get("end") is None:
            s["end"] = s["end_sample"] = n_samples
        if s["start"] >= n_samples or s["end"] <= s["start"]:
            dropped.append(str(s.get("step")))
            continue
        if s["end"] > n_samples:
            cut.append(f"{s.get('step')} (ends at sample {s['end']})")
            s["end"] = s["end_sample"] = n_samples
        out.append(s)
    if (cut or dropped) and warnings is not None:
        parts = []
        if cut:
            parts.append(f"cut at the end of the data: {', '.join(cut)}")
        if dropped:
            parts.append(f"no data left for: {', '.join(dropped)}")
        warnings.append(f"the capture's samples end at {n_samples}, before its events (a truncated copy?); "
                        f"replaying up to the data; steps {'; '.join(parts)}")
    return out


def replay_capture(path, *, serial: str | None = None, method: str = "3d", profiles_dir=None,
                   save: bool = True, prior: str = "auto", g_sensitivity: bool = False,
                   bias_instability_dps: float | None = None, accel_allowance_g: float | None = None) -> ReplayOutcome:
    from . import profiles

    check_bias_instability(bias_instability_dps)  # before the capture is read
    check_accel_allowance(accel_allowance_g)
    cap = open_capture(path)
    if method == "3d":
        check_prior(prior, not cap.is_imported)  # before the samples are read
    t0 = time.perf_counter()
    trimmed = _decode_for_fit(cap)
    if trimmed is not None:
        batch, stats, info, steps, note = trimmed
    else:
        dc = cap.decoded
        batch, stats, info, note = dc.batch, dc.stats, dc.info, None
        steps = usable_steps(steps_from_events(cap.events), dc.stats.frames, cap.warnings) if cap.is_session else None
    decode_s = time.perf_counter() - t0
    if stats.frames == 0:
        raise BenchtoolError(f"not a capture: {path} has no sample frames")
    given = bool(serial)
    if not serial:  # None or "" (an empty --serial): the capture's own
        serial = (info.serial if info and info.serial else None) or cap.meta.get("serial") or None
    if not serial:
        raise BenchtoolError("the capture names no unit serial (no INFO serial, no metadata): pass --serial S")
    why = profiles.serial_problem(serial)
    if why and not given:
        raise BenchtoolError(f"the capture's serial {serial[:70]!r} cannot name a profile ({why}): pass --serial S")
    serial = profiles.validate_serial(serial)
    try:
        a = analyse(batch, steps, method=method, target_temp_c=_target_temp(cap), prior=prior,
                    g_sensitivity=g_sensitivity, bias_instability_dps=bias_instability_dps,
                    accel_allowance_g=accel_allowance_g)
    except BenchtoolError as e:
        short = [w for w in cap.warnings if "before its events" in w or "skipped" in w]
        if short:
            raise BenchtoolError(f"{e} ({short[0]})") from e
        raise
    a.warnings[:0] = [f"capture: {w}" for w in cap.warnings]
    if note:
        a.fit.notes.append(note)
    model = (cap.meta.get("model") or None) if getattr(cap, "is_imported", False) else None
    prof = build_profile(a, serial, cap.sha256(), info, str(Path(path).resolve()), stats.frames, model=model)
    previous, ppath = None, None
    if profiles_dir is not None:
        try:
            previous = profiles.load_profile(profiles_dir, serial)
        except BenchtoolError:
            previous = None
    from . import thermal

    # the bias(T) model: this capture's warm-up/sweep, or the unit's earlier (wider) one carried over
    prof, tnotes = thermal.for_profile(prof, batch, steps, previous)
    a.fit.notes.extend(tnotes)
    if profiles_dir is not None:
        if save:
            ppath = profiles.save_profile(profiles_dir, prof)
    return ReplayOutcome(cap, a, serial, prof, ppath, previous, decode_s, stats)


def cli_replay(args) -> int:
    from . import profiles

    t0 = time.perf_counter()
    out = replay_capture(args.capture, serial=args.serial, method=args.method,
                         profiles_dir=None if args.no_save else args.profiles, save=not args.no_save,
                         prior=getattr(args, "prior", None) or "auto",
                         g_sensitivity=bool(getattr(args, "g_sensitivity", False)),
                         bias_instability_dps=getattr(args, "bias_instability", None),
                         accel_allowance_g=getattr(args, "accel_allowance", None))
    wall = time.perf_counter() - t0
    if args.json:
        d = {"serial": out.serial, "profile_path": str(out.profile_path) if out.profile_path else None,
             "fit": out.analysis.fit.to_dict(), "segments": out.analysis.segments.to_dict(),
             "warnings": out.analysis.warnings, "decode_s": out.decode_s, "wall_s": wall}
        print(json.dumps(d, indent=2, allow_nan=True))
        return 0
    st = out.stats if out.stats is not None else out.capture.decoded.stats
    print(f"capture {out.capture.path}: {st.frames} frames, {st.dropped} dropped, {st.crc_errors} CRC errors")
    print(f"unit {out.serial}")
    print(format_result(out.analysis))
    if out.previous is not None:
        diff = profiles.diff_profiles(out.previous, out.profile)
        if diff:
            print("changes against the previous profile:")
            for line in diff:
                print(f"  {line}")
    if out.profile_path:
        print(f"profile written: {out.profile_path}")
    print(f"replay took {wall * 1e3:.0f} ms (decode {out.decode_s * 1e3:.0f} ms, "
          f"segment {out.analysis.segment_s * 1e3:.0f} ms, prepare {out.analysis.prepare_s * 1e3:.0f} ms, "
          f"fit {out.analysis.fit.elapsed_s * 1e3:.1f} ms)")
    return 0
