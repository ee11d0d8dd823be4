"""What the report shows, collected from a capture: the previous profile, the fit or its absence, the
tracks, the noise and the temperatures (:class:`_Session`); small formatting helpers."""

from __future__ import annotations

import html
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import BenchtoolError, segment
from ..capture import Capture, steps_from_events
from .. import sensors
from ..fit.common import drift_dpm


REPORT_NAME = "report.html"
DPI = 100
WIDTH_IN = 10.0
NCOLS = 900  # columns of the envelope of a time series (about the axes' width in pixels)
SPECTRUM_COLS = 300  # peak-hold columns of a spectrum (log frequency)
AXES = "xyz"
CROSS_IDX = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))
# the ADIS16405's datasheet ARW as sigma(1 s), deg/s, and bias stability (a capture's own model's
# figures: its noise report's "datasheet")
ARW_DPS = sensors.default().arw_deg_per_sqrt_hr / 60.0
BIAS_STAB_DPS = sensors.default().bias_stability_dps
SIGNIFICANT = 3.0  # |change| / sigma above this is flagged in the comparison table

# --- small helpers ---------------------------------------------------------------------------

def _finite(x) -> bool:
    try:
        return x is not None and math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _num(x, fmt: str, unit: str = "", none: str = "—") -> str:
    if not _finite(x):
        return none
    s = f"{float(x):{fmt}}".replace("-", "−")
    return f"{s} {unit}".rstrip() if unit else s


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def envelope(x, y, ncols: int = NCOLS, x0: float | None = None, x1: float | None = None, *, mean: bool = False):
    """Decimate a series for plotting: per column of ``ncols`` equal columns over [x0, x1], the
    minimum and maximum of ``y`` (N,) or (N, k), interleaved so that one polyline draws the band the
    raw samples would; columns without samples break the line (NaN). ``x`` must be sorted. Series
    of at most ``2 ncols`` points are returned as they are. With ``mean=True`` returns
    ``(x_centres, column means)`` instead."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = x.shape[0]
    if n == 0:
        return x, y
    x0 = float(x[0]) if x0 is None else float(x0)
    x1 = float(x[-1]) if x1 is None else float(x1)
    if n <= 2 * ncols or not x1 > x0:
        return x, y
    col = np.floor((x - x0) * (ncols / (x1 - x0))).astype(np.int64)
    np.clip(col, 0, ncols - 1, out=col)
    starts = np.flatnonzero(np.concatenate(([True], col[1:] != col[:-1])))
    c = col[starts]
    xc = x0 + (c + 0.5) * ((x1 - x0) / ncols)
    gap = np.flatnonzero(np.diff(c) > 1)
    if mean:
        cnt = np.diff(np.concatenate((starts, [n])))
        m = np.add.reduceat(y, starts, axis=0) / (cnt if y.ndim == 1 else cnt[:, None])
        if gap.size:
            xc = np.insert(xc, gap + 1, np.nan)
            m = np.insert(m, gap + 1, np.nan, axis=0)
        return xc, m
    lo = np.minimum.reduceat(y, starts, axis=0)
    hi = np.maximum.reduceat(y, starts, axis=0)
    X = np.repeat(xc, 2)
    Y = np.empty((2 * c.shape[0],) + y.shape[1:])
    Y[0::2], Y[1::2] = lo, hi
    if gap.size:
        ins = 2 * (gap + 1)
        X = np.insert(X, ins, np.nan)
        Y = np.insert(Y, ins, np.nan, axis=0)
    return X, Y


def _peak_hold(f, a, ncols: int = SPECTRUM_COLS):
    """Spectrum decimated to its maximum per column of log frequency (f > 0), (F,) or (F, k)."""
    f = np.asarray(f, float)
    a = np.asarray(a, float)
    keep = f > 0
    f, a = f[keep], a[keep]
    if f.shape[0] <= 2 * ncols:
        return f, a
    lf = np.log10(f)
    col = np.floor((lf - lf[0]) * (ncols / (lf[-1] - lf[0]))).astype(np.int64)
    np.clip(col, 0, ncols - 1, out=col)
    starts = np.flatnonzero(np.concatenate(([True], col[1:] != col[:-1])))
    hi = np.maximum.reduceat(a, starts, axis=0)
    ends = np.concatenate((starts[1:], [f.shape[0]])) - 1
    fc = np.sqrt(f[starts] * f[ends])  # geometric centre of the bins in the column
    return fc, hi


def _target_temp(cap: Capture) -> float:
    """The procedure's target temperature: meta ``procedure`` (a table), the guided session's
    ``procedure_definition.warmup.target_temp_c``, else 34 °C."""
    meta = cap.meta if isinstance(cap.meta, dict) else {}
    proc = meta.get("procedure")
    if isinstance(proc, dict):
        for key in ("target_temp_c", "temperature_c"):
            if isinstance(proc.get(key), (int, float)):
                return float(proc[key])
    pd = meta.get("procedure_definition")
    if isinstance(pd, dict) and isinstance(pd.get("warmup"), dict):
        v = pd["warmup"].get("target_temp_c")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    return segment.TARGET_TEMP_C


def default_out_dir(capture_path) -> Path:
    """``CAPTURE/report`` for a session directory, ``CAPTURE.report`` beside a bare dump."""
    p = Path(capture_path)
    return p / "report" if p.is_dir() else p.with_name(p.name + ".report")


# --- the previous profile --------------------------------------------------------------------

def previous_profile(profiles_dir, serial: str | None, sha256: str) -> tuple[dict | None, str]:
    """The profile to compare this capture's fit with: the current profile of ``serial`` in
    ``profiles_dir``, or, if the current one came from this very capture (same sha256), the latest
    one before it in the history that came from another capture. ``(profile or None, where)``."""
    from .. import profiles

    if profiles_dir is None:
        return None, "no profiles directory given"
    if not serial:
        return None, "the capture names no serial"
    try:
        cur = profiles.load_profile(profiles_dir, serial)
    except BenchtoolError:
        return None, f"no earlier profile of {serial} in {profiles_dir}"
    sha = lambda p: str((p.get("capture") or {}).get("sha256", "")).lower()  # noqa: E731
    if sha(cur) != sha256:
        return cur, f"the current profile of {serial} (created {cur.get('created', '?')})"
    try:
        hist = profiles.history(profiles_dir, serial)
    except BenchtoolError:
        hist = []
    mine = [i for i, e in enumerate(hist) if sha(e["profile"]) == sha256]
    j = mine[-1] if mine else len(hist)
    for e in reversed(hist[:j]):
        if sha(e["profile"]) != sha256:
            return e["profile"], (f"the profile before this capture's (history #{e['n']}, created "
                                  f"{e['profile'].get('created', e['saved'])}); the current profile of {serial} "
                                  f"came from this capture")
    return None, f"the current profile of {serial} came from this capture and no earlier one is on file"


# --- collecting what the report shows ---------------------------------------------------------

@dataclass
class _Stages:
    analysis: object | None = None  # replay.Analysis (or the guided session's) when the fit ran
    segments: segment.Segments | None = None
    data: object | None = None  # FitData
    fit: object | None = None  # FitResult
    no_fit: str | None = None
    seg_error: str | None = None
    data_error: str | None = None
    warnings: list = field(default_factory=list)


def _analyse(batch, steps, method: str, target: float, fit_options: dict | None = None) -> _Stages:
    """The fit as ``benchtool replay`` runs it; when it cannot run, what exists up to it."""
    from ..fit.common import FitData
    from ..replay import analyse

    st = _Stages()
    try:
        a = analyse(batch, steps, method=method, target_temp_c=target, **(fit_options or {}))
        st.analysis, st.segments, st.data, st.fit = a, a.segments, a.data, a.fit
        st.warnings = list(a.warnings)
        return st
    except BenchtoolError as e:
        st.no_fit = str(e)
    except Exception as e:  # a bug in the fit: the report still shows the session
        st.no_fit = f"the fit failed: {type(e).__name__}: {e}"
    try:
        if steps:
            st.segments = segment.from_steps(batch, steps, target, min_tracks=0)
        else:
            st.segments = segment.auto(batch, target, min_tracks=0)
        st.warnings = list(st.segments.warnings)
    except BenchtoolError as e:
        st.seg_error = str(e)
        return st
    except Exception as e:
        st.seg_error = f"segmentation failed: {type(e).__name__}: {e}"
        return st
    if st.segments.static is not None:
        try:
            st.data = FitData.from_batch(batch, st.segments)
        except BenchtoolError as e:
            st.data_error = str(e)
        except Exception as e:
            st.data_error = f"{type(e).__name__}: {e}"
    return st


def _foreign(a, n: int) -> str | None:
    """Why the Analysis ``a`` cannot be of a capture of ``n`` samples (its slices reach beyond)."""
    seg = getattr(a, "segments", None)
    if seg is None:
        return None
    sls = [seg.static] + [x for t in seg.tracks for x in (t.rest_before, t.motion, t.rest_after, t.span)]
    top = max((x.stop for x in sls if x is not None), default=0)
    return f"its segments reach sample {top}, the capture has {n}" if top > n else None


def _from_analysis(batch, a) -> _Stages:
    """Stages of an Analysis computed elsewhere (the guided session's)."""
    st = _Stages(analysis=a, segments=getattr(a, "segments", None), data=getattr(a, "data", None),
                 fit=getattr(a, "fit", None), warnings=list(getattr(a, "warnings", []) or []))
    if st.data is None and st.segments is not None and st.segments.static is not None:
        from ..fit.common import FitData

        try:
            st.data = FitData.from_batch(batch, st.segments)
        except Exception as e:  # noqa: BLE001 - only the track table needs it
            st.data_error = str(e)
    if st.fit is None:
        st.no_fit = "the analysis given holds no fit"
    return st


@dataclass
class _Track:
    name: str
    span: slice | None
    t0: float = float("nan")
    t1: float = float("nan")
    used: bool = False
    status: str = ""
    reason: str = ""
    duration_s: float = float("nan")
    rotation_deg: float = float("nan")
    res_before: float = float("nan")
    res_after: float = float("nan")
    peak_dps: float = float("nan")
    flags: list = field(default_factory=list)
    spectrum: tuple | None = None  # (f, amp (F, 3))
    check: dict | None = None

    @property
    def drift_before(self) -> float:
        return drift_dpm(self.res_before, self.duration_s)

    @property
    def drift_after(self) -> float:
        return drift_dpm(self.res_after, self.duration_s)


class _Session:
    """Everything the report reads, gathered once."""

    def __init__(self, cap: Capture, method: str, profiles_dir, analysis, fit_options: dict | None = None) -> None:
        self.timings: dict = {}
        t0 = time.perf_counter()
        self.cap = cap
        from .long import open_long
        from ..protocol import DecodedCapture

        # a session with a static step longer than the fit reads (an overnight noise run): one
        # streamed decode into the batch the fit reads and a spill of the whole capture for the
        # noise and the whole-session figures (memory independent of the length); else in memory
        self.long = lc = open_long(cap)
        dc = cap.decoded if lc is None else DecodedCapture(lc.batch, lc.stats, [(0, lc.info)] if lc.info else [])
        self.dc = dc
        self.batch = b = dc.batch
        self.n = len(b)
        if self.n == 0:
            raise BenchtoolError(f"not a capture: {cap.path} has no sample frames")
        self.n_total = self.n if lc is None else lc.n_total
        self.timings["decode_s"] = time.perf_counter() - t0
        self.t = (b.t_us - b.t_us[0]).astype(float) * 1e-6
        self.gyro = b.gyro_dps
        self.temp = b.temp_c
        self.duration_s = float(self.t[-1]) if lc is None else lc.duration_s
        # mean rate over the record, counting the samples the decoder saw missing
        self.fs = ((self.n_total - 1 + dc.stats.dropped) / self.duration_s if self.n_total > 1 and self.duration_s > 0
                   else float("nan"))
        self.meta = cap.meta if cap.is_session and isinstance(cap.meta, dict) else {}
        self.events = cap.events if cap.is_session else []
        self.steps_all = steps_from_events(self.events) if cap.is_session else []
        from ..replay import usable_steps

        if lc is not None:
            self.steps = lc.steps  # the trimmed batch's (remapped) steps
            self.steps_whole = usable_steps(self.steps_all, self.n_total)
        else:
            self.steps = usable_steps(self.steps_all, self.n, cap.warnings) if cap.is_session else None
            self.steps_whole = self.steps
        self.target = _target_temp(cap)
        self.sha256 = cap.sha256()
        info = dc.info
        self.info = info
        self.serial = (info.serial if info is not None and info.serial else None) or self.meta.get("serial") or None

        t1 = time.perf_counter()
        why = _foreign(analysis, self.n) if analysis is not None else None
        if why:  # computed on other data: refit this capture rather than draw nonsense
            analysis = None
        if analysis is not None:
            self.st = _from_analysis(b, analysis)
            self.method = getattr(getattr(analysis, "fit", None), "method", None) or method
        else:
            self.st = _analyse(b, self.steps, method, self.target, fit_options)
            self.method = method
            if why:
                self.st.warnings.insert(0, f"the analysis passed in was not used ({why}); refitted the capture")
        self.timings["analysis_s"] = time.perf_counter() - t1

        if lc is not None and lc.note and self.st.fit is not None:
            self.st.fit.notes.append(lc.note)
        t2 = time.perf_counter()
        self.previous, self.previous_where = previous_profile(profiles_dir, self.serial, self.sha256)
        self.static_env = None  # a long capture's Fig. 1 (the envelope over its whole static step)
        self.temp_long = None  # a long capture's whole-session temperature (see LongCapture.temperature)
        try:
            if lc is not None:
                self._noise_long()
                self.temp_long = lc.temperature()
                self._bands_long = self._step_bands_long()
            else:
                self._noise()
        finally:
            if lc is not None:
                lc.close()
        self.timings["noise_s"] = time.perf_counter() - t2
        t3 = time.perf_counter()
        self.tracks = self._tracks()
        self.timings["tracks_s"] = time.perf_counter() - t3

    def _noise_long(self) -> None:
        """:meth:`_noise` of a long capture, from its spill: the noise report of the whole static
        step (``benchtool noise``'s) and Fig. 1's envelope over it."""
        from .. import noise

        lc = self.long
        self.static_batch = None
        self.noise_rep = None
        self.noise_error = None
        try:
            i0, i1, where, _ = noise.static_range(self.cap, lc.spill)
        except BenchtoolError as e:
            self.static_where = ""
            self.noise_error = f"no static part: {e}"
            return
        self.static_where = where
        try:
            self.noise_rep = noise.noise_report_spill(self.cap, lc.spill, lc.stats, self.info,
                                                      source=str(self.cap.path), warnings=list(self.cap.warnings))
        except BenchtoolError as e:
            self.noise_error = str(e)
        except Exception as e:  # noqa: BLE001
            self.noise_error = f"noise analysis failed: {type(e).__name__}: {e}"
        if i1 - i0 >= 2:
            self.static_env = lc.static_envelope(i0, i1)
            rep = self.noise_rep
            self.static_env["stats"] = ([(rep["gyro"][a]["mean_dps"], rep["gyro"][a]["sigma_dps"]) for a in AXES]
                                        if rep is not None else None)

    def _step_bands_long(self) -> list:
        """:meth:`step_bands` of a long capture: the whole capture's steps at their session times."""
        out = []
        steps = [s for s in (self.steps_whole or []) if s.get("start") is not None and s.get("end") is not None
                 and s.get("kind") in ("warmup", "static", "attitude", "track", "rest")]
        at = self.long.time_at([p for s in steps for p in (int(s["start"]), min(int(s["end"]), self.n_total) - 1)])
        for s in steps:
            a, z = int(s["start"]), min(int(s["end"]), self.n_total) - 1
            if z > a:
                out.append((str(s.get("step")), str(s.get("kind")), at[a], at[z]))
        return out

    # the static part and its noise
    def _noise(self) -> None:
        from .. import noise

        self.static_batch = None
        self.static_where = ""
        self.noise_rep = None
        self.noise_error = None
        seg = self.st.segments
        warns: list = []
        try:
            if seg is not None and seg.static is not None and seg.static.stop - seg.static.start >= 2:
                sl = seg.static
                part = self.batch[sl]
                where = (f"the fit's static capture, samples {sl.start}–{sl.stop} "
                         f"({self.t[sl.stop - 1] - self.t[sl.start]:.1f} s)")
            else:
                part, where, warns = noise.static_part(self.cap)
        except BenchtoolError as e:
            self.noise_error = f"no static part: {e}"
            return
        self.static_batch = part
        self.static_where = where
        try:
            self.noise_rep = noise.noise_report(part, source=str(self.cap.path), where=where, warnings=warns,
                                                info=self.info, imported=noise.imported_device(self.cap))
        except BenchtoolError as e:
            self.noise_error = str(e)
        except Exception as e:  # noqa: BLE001
            self.noise_error = f"noise analysis failed: {type(e).__name__}: {e}"

    # the tracks: segments, fit results, spectra
    def _tracks(self) -> list[_Track]:
        from .. import noise

        st = self.st
        seg, data, fit = st.segments, st.data, st.fit
        out: list[_Track] = []
        fr = {t.name: t for t in fit.tracks} if fit is not None else {}
        td = {t.name: t for t in data.tracks} if data is not None else {}
        raw_res = {}
        if fit is None and data is not None:
            from ..fit.common import residual_angle_deg, rotations

            have = [t for t in data.tracks if t.t_s is not None and t.dR_ref is not None]
            if have:
                try:
                    Rr = rotations(data, have, np.eye(3), np.zeros(3))
                    raw_res = {t.name: residual_angle_deg(t, R) for t, R in zip(have, Rr)}
                except Exception:  # noqa: BLE001 - the table shows "—"
                    raw_res = {}
        if seg is not None:
            for ts in seg.tracks:
                span = ts.span
                if span is None:
                    parts = [x for x in (ts.rest_before, ts.motion, ts.rest_after) if x is not None]
                    span = slice(min(x.start for x in parts), max(x.stop for x in parts)) if parts else None
                tr = _Track(ts.name, span)
                tr.flags = list(ts.notes)
                if ts.name in fr:
                    r = fr[ts.name]
                    tr.used, tr.reason = bool(r.used), r.reason
                    tr.rotation_deg, tr.duration_s = r.rotation_deg, r.duration_s
                    tr.res_before, tr.res_after = r.residual_before_deg, r.residual_after_deg
                    tr.flags = list(r.flags)
                elif ts.name in td:
                    d = td[ts.name]
                    tr.used = False
                    tr.reason = d.reason
                    tr.rotation_deg, tr.duration_s = d.rotation_deg, d.duration_s
                    tr.res_before = raw_res.get(ts.name, float("nan"))
                    tr.flags = list(d.flags)
                else:
                    tr.reason = ts.reason or ""
                out.append(tr)
        elif self.steps:
            for s in self.steps:
                if s.get("kind") == "track":
                    out.append(_Track(str(s.get("step")), slice(int(s["start"]), int(s["end"]))))
        for tr in out:
            if tr.used:
                tr.status = "used"
            elif tr.reason:
                tr.status = "rejected"
            elif fit is None:
                tr.status = "accepted, no fit" if data is not None else "not analysed"
            else:
                tr.status = "not used"
            sp = tr.span
            if sp is None:
                continue
            sp = slice(max(0, sp.start), min(self.n, sp.stop))
            tr.span = sp
            if sp.stop - sp.start < 2:
                continue
            tr.t0, tr.t1 = float(self.t[sp.start]), float(self.t[sp.stop - 1])
            g = self.gyro[sp]
            tr.peak_dps = float(np.abs(g).max())
            if not _finite(tr.duration_s):
                tr.duration_s = float("nan")
            tt = self.t[sp]
            if sp.stop - sp.start >= 16 and tt[-1] > tt[0]:
                f, amp = noise.amplitude_spectrum(tt, g)
                fs = (tt.shape[0] - 1) / (tt[-1] - tt[0])
                tr.spectrum = (f, amp)
                tr.check = noise.spectral_check(f, amp, fs)
        return out

    @property
    def fit(self):
        return self.st.fit

    @property
    def outcome(self) -> tuple[str | None, str]:
        end = next((e for e in reversed(self.events) if e.get("event") == "end"), None)
        outcome = self.meta.get("outcome") or (end or {}).get("outcome")
        reason = (end or {}).get("reason") or ""
        return outcome, str(reason)

    def step_bands(self) -> list[tuple[str, str, float, float]]:
        """(label, kind, t0, t1) of the session's steps (or the segments of a bare dump)."""
        if self.long is not None:
            return list(self._bands_long)
        out = []
        if self.steps:
            for s in self.steps:
                if s.get("start") is None or s.get("end") is None or s.get("kind") not in (
                        "warmup", "static", "attitude", "track", "rest"):
                    continue
                a, z = int(s["start"]), min(int(s["end"]), self.n) - 1
                if z > a:
                    out.append((str(s.get("step")), str(s.get("kind")), float(self.t[a]), float(self.t[z])))
        elif self.st.segments is not None:
            seg = self.st.segments
            if seg.warmup_end > 0:
                out.append(("warm-up", "warmup", 0.0, float(self.t[min(seg.warmup_end, self.n) - 1])))
            if seg.static is not None:
                out.append(("static", "static", float(self.t[seg.static.start]), float(self.t[seg.static.stop - 1])))
            for tr in self.tracks:
                if _finite(tr.t0):
                    out.append((tr.name, "track", tr.t0, tr.t1))
        return out

    def superseded(self) -> list[dict]:
        """Track attempts the guided session ended without using (redo, fail), with their reasons."""
        out = []
        for ev in self.events:
            if ev.get("event") == "step_end" and ev.get("kind") == "track" and ev.get("outcome") in ("redo", "fail"):
                out.append({"step": ev.get("step"), "outcome": ev.get("outcome"),
                            "reason": ev.get("reason") or ev.get("then") or "", "sample": ev.get("sample")})
        return out
