"""The report's figures: the paper's Fig. 1-3, the Allan deviation and the temperature, drawn with
matplotlib's object API on the Agg canvas into deterministic PNGs."""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from .. import sensors
from .data import (AXES, DPI, NCOLS, WIDTH_IN, _Session, _Track, _finite, _num,
                   _peak_hold, envelope)


# x, y, z: colour, line style and marker, so that the axes are told apart in print and in grey
AXIS_STYLE = (
    {"color": "#000000", "linestyle": "-", "marker": "o"},
    {"color": "#1f4fa0", "linestyle": "--", "marker": "s"},
    {"color": "#b03a0c", "linestyle": ":", "marker": "^"},
)
RC = {
    "figure.facecolor": "white",
    "axes.facecolor": "white",
    "savefig.facecolor": "white",
    "axes.edgecolor": "#222222",
    "axes.labelcolor": "#000000",
    "axes.grid": True,
    "grid.color": "#c8c8c8",
    "grid.linewidth": 0.6,
    "font.family": "DejaVu Sans",
    "font.size": 10,
    "axes.titlesize": 10.5,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 11.5,
    "xtick.color": "#000000",
    "ytick.color": "#000000",
    "lines.linewidth": 1.1,
    "svg.hashsalt": "benchtool-report",
    "path.simplify": True,
}


# --- figures ---------------------------------------------------------------------------------

@dataclass
class ReportFigure:
    key: str  # html id
    filename: str
    title: str
    caption: str
    png: bytes | None = None
    missing: str = ""  # why it is not drawn


def _figure(h_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(WIDTH_IN, h_in), dpi=DPI, facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def _layout(fig, title: str, *, top_in: float, bottom_in: float = 0.6, gap_in: float = 0.15, n: int = 1,
            left_in: float = 0.9, right_in: float = 0.15) -> None:
    """Fixed margins in inches (much faster than a tight layout, and the same for every capture),
    and the figure's title 0.12 in below its top edge."""
    W, H = fig.get_size_inches()
    ax_h = (H - top_in - bottom_in - gap_in * (n - 1)) / n
    fig.subplots_adjust(left=left_in / W, right=1 - right_in / W, top=1 - top_in / H, bottom=bottom_in / H,
                        hspace=gap_in / ax_h if n > 1 else 0.2)
    fig.suptitle(title, y=1 - 0.12 / H, va="top")


PALETTE_COLOURS = 256


def _png(fig) -> bytes:
    """The figure as PNG bytes: drawn by Agg, then reduced to a palette of its most frequent
    colours (white, the lines', the shadings' exactly; the rarer anti-aliasing shades map to the
    nearest: no visible change, about half the size), without metadata (no timestamp or version:
    the same figure gives the same bytes)."""
    from PIL import Image

    canvas = fig.canvas
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3]
    h, w = rgb.shape[:2]
    packed = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    u, inv, c = np.unique(packed.ravel(), return_inverse=True, return_counts=True)
    cols = np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=1)
    top = np.argsort(-c, kind="stable")[:PALETTE_COLOURS]
    pal = cols[top]
    # every colour to its nearest palette colour (exact for the palette's own)
    d = ((cols[:, None, :] - pal[None, :, :]) ** 2).sum(axis=2)
    idx = np.argmin(d, axis=1).astype(np.uint8)[inv].reshape(h, w)
    img = Image.fromarray(idx, "P")
    flat = pal.astype(np.uint8).ravel().tolist()
    img.putpalette(flat + [0] * (768 - len(flat)))
    buf = io.BytesIO()
    img.save(buf, format="png", optimize=False)
    return buf.getvalue()


def _shade_tracks(ax, tracks: list[_Track], label: bool) -> None:
    from matplotlib.transforms import blended_transform_factory

    tf = blended_transform_factory(ax.transData, ax.transAxes)
    for k, tr in enumerate(tracks):
        if not _finite(tr.t0):
            continue
        ax.axvspan(tr.t0, tr.t1, color="#ececec" if k % 2 == 0 else "#f7f7f7", zorder=0, lw=0)
        if label:
            txt = tr.name + ("" if tr.used else f" ({tr.status})")
            ax.text(0.5 * (tr.t0 + tr.t1), 1.02, txt, transform=tf, ha="center", va="bottom", fontsize=9,
                    color="#000000" if tr.used else "#8a1c00")


def _fig_static(S: _Session) -> bytes:
    env = S.static_env  # a long capture's: its envelope over the whole static step, from the spill
    if env is None:
        part = S.static_batch
        t = (part.t_us - part.t_us[0]).astype(float) * 1e-6
        g = part.gyro_dps
        n, t_end, temp = len(part), float(t[-1]), float(part.temp_c.mean())
    else:
        n, t_end, temp = env["n"], env["length_s"], env["temp_c"]
    fig = _figure(6.6)
    axs = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axs):
        if env is None:
            X, Y = envelope(t, g[:, i], NCOLS)
            m, s = float(g[:, i].mean()), float(g[:, i].std(ddof=1)) if len(g) > 1 else float("nan")
        else:
            X, Y = env["X"], env["Y"][:, i]
            m, s = env["stats"][i] if env["stats"] else (float("nan"), float("nan"))
            m = float("nan") if m is None else m
        st = AXIS_STYLE[i]
        ax.plot(X, Y, color=st["color"], lw=0.7, solid_joinstyle="miter")
        ax.axhline(m, color="#ffffff", lw=2.6, zorder=3)
        ax.axhline(m, color="#000000", lw=1.2, ls="--", zorder=4)
        ax.set_ylabel(f"ω_{AXES[i]} (°/s)")
        ax.text(0.995, 0.96, f"{AXES[i]} axis: mean {_num(m, '+.4f')} °/s, σ {_num(s, '.3f')} °/s",
                transform=ax.transAxes, ha="right", va="top", fontsize=9,
                bbox={"facecolor": "white", "edgecolor": "#888888", "boxstyle": "round,pad=0.25"})
    axs[-1].set_xlabel("time in the static capture (s)")
    axs[-1].set_xlim(0, max(t_end, 1e-3))
    _layout(fig, f"Fig. 1  Static gyro noise per axis: {n} samples, {t_end:.1f} s at {temp:.2f} °C "
                 f"(dashed: mean)", top_in=0.5, n=3)
    return _png(fig)


def _fig_spectrum(S: _Session, tracks: list[_Track]) -> bytes:
    k = len(tracks)
    fig = _figure(1.2 + 2.45 * k)
    axs = fig.subplots(k, 1, sharex=True, squeeze=False)[:, 0]
    fmax = max(tr.check["nyquist_hz"] for tr in tracks)
    fmin = min(float(tr.spectrum[0][1]) for tr in tracks)
    for ax, tr in zip(axs, tracks):
        f, amp = tr.spectrum
        fc, a = _peak_hold(f, amp)
        for i in range(3):
            st = AXIS_STYLE[i]
            y = np.where(a[:, i] > 0, a[:, i], np.nan)
            ax.plot(fc, y, color=st["color"], ls=st["linestyle"], lw=1.2, label=f"ω_{AXES[i]}")
        chk = tr.check
        ax.axvline(chk["nyquist_hz"], color="#000000", lw=1.6)
        ax.axvline(chk["limit_hz"], color="#555555", lw=1.1, ls=(0, (1, 1.5)))
        ax.axvline(chk["f_energy_hz"], color="#555555", lw=1.1, ls="-.")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylabel("|ω(f)| (°/s)")
        ok = chk["ok"]
        verdict = "OK, well below fs/2" if ok else "FLAGGED: content too close to fs/2"
        ax.set_title(f"{tr.name}: {verdict}. {100 * chk['fraction_below_limit']:.2f} % of the energy below "
                     f"fs/10 = {chk['limit_hz']:.1f} Hz, 99 % below {chk['f_energy_hz']:.2f} Hz",
                     loc="left", color="#000000" if ok else "#8a1c00")
        ymin, ymax = ax.get_ylim()
        ax.text(chk["nyquist_hz"] / 1.04, ymax / 1.6, f"fs/2 = {chk['nyquist_hz']:.1f} Hz", ha="right", va="top",
                fontsize=9, bbox={"facecolor": "white", "edgecolor": "none", "pad": 1})
    axs[0].legend(loc="lower left", ncol=3, framealpha=0.95)
    axs[-1].set_xlim(fmin, fmax * 1.25)
    axs[-1].set_xlabel("frequency f (Hz)   [solid: fs/2; dotted: check limit fs/10; dash-dot: 99 % of the energy]")
    _layout(fig, "Fig. 2  Single-sided amplitude spectrum of the angular rate, per track (Hann window)",
            top_in=0.75, gap_in=0.5, n=k)
    return _png(fig)


def _fig_rate_difference(S: _Session, tracks: list[_Track]) -> bytes:
    spans = sorted([tr.span for tr in tracks], key=lambda s: s.start)
    idx = np.concatenate([np.arange(s.start, s.stop) for s in spans])
    idx = np.unique(idx)
    t = S.t[idx]
    w = S.gyro[idx]
    dw = w - S.fit.correct(w)
    # break the line between spans that do not touch
    brk = np.flatnonzero(np.diff(idx) > 1)
    fig = _figure(6.8)
    axs = fig.subplots(3, 1, sharex=True)
    t0, t1 = float(t[0]), float(t[-1])
    for i, ax in enumerate(axs):
        _shade_tracks(ax, tracks, label=(i == 0))
        if brk.size:
            pieces = np.split(np.arange(t.shape[0]), brk + 1)
        else:
            pieces = [np.arange(t.shape[0])]
        st = AXIS_STYLE[i]
        for p in pieces:
            X, Y = envelope(t[p], dw[p, i], max(8, int(NCOLS * (t[p[-1]] - t[p[0]]) / max(t1 - t0, 1e-9))))
            ax.plot(X, Y, color=st["color"], lw=0.8)
        ax.axhline(float(S.fit.bias_dps[i]), color="#000000", lw=1.0, ls="--")
        ax.set_ylabel(f"δω_{AXES[i]} (°/s)")
    axs[-1].set_xlabel("time in the session (s)   [dashed: the bias, δω at rest]")
    axs[-1].set_xlim(t0, t1)
    _layout(fig, f"Fig. 3  Angular-rate difference before and after calibration, δω = ω_raw − ω_calibrated "
                 f"({S.fit.method} fit)", top_in=0.75, n=3)
    return _png(fig)


def _fig_allan(S: _Session) -> bytes:
    rep = S.noise_rep
    fig = _figure(5.6)
    ax = fig.subplots()
    taus = []
    for i, a in enumerate(AXES):
        ad = rep["gyro"][a]["allan"]
        tau = np.array([np.nan if v is None else v for v in ad["tau_s"]], float)
        dev = np.array([np.nan if v is None else v for v in ad["adev"]], float)
        lo = np.array([np.nan if v is None else v for v in ad["ci_lo"]], float)
        hi = np.array([np.nan if v is None else v for v in ad["ci_hi"]], float)
        taus.append(tau)
        st = AXIS_STYLE[i]
        g = rep["gyro"][a]
        lab = (f"{a}: ARW {_num(g['arw_deg_per_sqrt_hr'], '.2f')} °/√hr, "
               f"min {_num(g['bias_instability_dps'], '.4f')} °/s at {_num(g['bias_instability_tau_s'], '.3g')} s"
               + ("" if g["bias_instability_reached"] else " (not reached)"))
        ax.errorbar(tau, dev, yerr=[np.clip(dev - lo, 0, None), np.clip(hi - dev, 0, None)], color=st["color"],
                    ls=st["linestyle"], marker=st["marker"], ms=4.5, mfc="white", mew=1.1, lw=1.2, capsize=2.5,
                    elinewidth=0.9, label=lab)
    tt = np.concatenate(taus)
    tt = tt[np.isfinite(tt)]
    tl = np.geomspace(tt.min() / 1.5, tt.max() * 1.5, 50)
    ds = rep.get("datasheet")  # the capture's model's figures (None: an imported IMU's datasheet is not ours)
    if ds:
        arw = ds["arw_deg_per_sqrt_hr"]
        ax.plot(tl, arw / 60.0 / np.sqrt(tl), color="#6a6a6a", lw=2.2, ls=(0, (7, 3)),
                label=(f"datasheet ARW {arw:g} °/√hr: "
                       f"σ(τ) = ({arw:g}/60)/√τ °/s"))
        ax.axhline(ds["bias_stability_dps"], color="#6a6a6a", lw=2.2, ls="-.",
                   label=f"datasheet bias stability {ds['bias_stability_dps']:g} °/s")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(tl[0], tl[-1])
    ax.grid(True, which="minor", color="#e4e4e4", lw=0.4)
    ax.set_xlabel("averaging time τ (s)")
    ax.set_ylabel("Allan deviation σ(τ) (°/s)")
    ax.legend(loc="lower left", framealpha=0.95, handlelength=4.0)
    _layout(fig, f"Allan deviation of the static capture (overlapping, octave τ, 68 % CI): "
                 f"{rep['n_samples']} samples, {rep['duration_s']:.1f} s", top_in=0.5)
    return _png(fig)


BAND_COLOURS = {"warmup": "#fbe9d7", "static": "#dfe9f7", "attitude": "#eeeeee", "track": "#e3f0d6",
                "rest": "#f4f4f4"}


def _fig_temperature(S: _Session) -> bytes:
    from matplotlib.transforms import blended_transform_factory

    fig = _figure(5.6)
    ax, az = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.5, 1.0]})
    bands = S.step_bands()
    if S.temp_long is not None:  # a long capture: its whole session, from the spill
        tl = S.temp_long
        t0_, t1_ = 0.0, S.duration_s
        span = t1_ or 1.0
        X, Y, xm, ym = tl["X"], tl["Y"], tl["xm"], tl["ym"]
        t_min, t_max = tl["min_c"], tl["max_c"]
    else:
        t, T = S.t, S.temp.astype(float)
        t0_, t1_ = float(t[0]), float(t[-1])
        t_min, t_max = float(T.min()), float(T.max())
        span = float(t[-1] - t[0]) or 1.0
        X, Y = envelope(t, T, NCOLS)
        if t.shape[0] > 2 * NCOLS:
            xm, ym = envelope(t, T, min(NCOLS // 3, max(20, int(span))), mean=True)
        else:  # short: a running mean over ~1 s
            w = max(1, min(t.shape[0], int(round(S.fs)) if _finite(S.fs) else 1))
            c = np.concatenate(([0.0], np.cumsum(T)))
            ym = (c[w:] - c[:-w]) / w
            xm = t[w // 2: w // 2 + ym.shape[0]]
    fit_t = S.fit.temperature_c if S.fit is not None else (
        S.st.segments.temperature_c if S.st.segments is not None else float("nan"))
    for a in (ax, az):
        for k, (label, kind, t0, t1) in enumerate(bands):
            a.axvspan(t0, t1, facecolor=BAND_COLOURS.get(kind, "#f4f4f4"), edgecolor="#8c8c8c", lw=0.5, zorder=0)
        a.plot(X, Y, color="#9a9a9a", lw=0.6, label="samples (min/max per pixel column)")
        a.plot(xm, ym, color="#000000", lw=1.5, label="mean")
        if _finite(fit_t):
            a.axhline(fit_t, color="#1f4fa0", lw=1.5, ls="--", label=f"fit data at {fit_t:.2f} °C")
        a.axhline(S.target, color="#b03a0c", lw=1.5, ls=":", label=f"target {S.target:.1f} °C")
        a.set_ylabel("temperature (°C)")
    tf = blended_transform_factory(ax.transData, ax.transAxes)
    last_end = -1e300
    for label, kind, t0, t1 in bands:
        wpx = (t1 - t0) / span * WIDTH_IN * DPI * 0.85
        if wpx >= 7.0 * len(label) and t0 >= last_end:
            ax.text(0.5 * (t0 + t1), 1.015, label, transform=tf, ha="center", va="bottom", fontsize=9)
            last_end = t1
    lo, hi = S.target - 0.6, S.target + 0.6
    if _finite(fit_t):
        lo, hi = min(lo, fit_t - 0.3), max(hi, fit_t + 0.3)
    az.set_ylim(lo, hi)
    az.set_title(f"zoom: {lo:.1f} °C to {hi:.1f} °C", loc="left", fontsize=9.5)
    ax.set_xlim(t0_, t1_)
    az.set_xlabel("time in the session (s)   [shaded: the session's steps]")
    ax.legend(loc="lower right", framealpha=0.95)
    _layout(fig, f"Temperature over the session ({t_min:.2f} °C to {t_max:.2f} °C)", top_in=0.75, gap_in=0.45,
            n=2)
    return _png(fig)


def _drawn(f: ReportFigure, ok: bool, draw, missing) -> ReportFigure:
    """``f`` with its PNG (``draw()``) when ``ok``, else with the reason it is missing (``missing()``)."""
    if ok:
        f.png = draw()
    else:
        f.missing = missing()
    return f


def _figures(S: _Session) -> list[ReportFigure]:
    import matplotlib

    out = []
    specs = [t for t in S.tracks if t.spectrum is not None]
    fdiff = [t for t in S.tracks if t.span is not None and t.span.stop > t.span.start]
    with matplotlib.rc_context(RC):
        f = ReportFigure("fig1", "fig1_static_noise.png", "Fig. 1: static noise per axis over time",
                         "The gyro rate of each axis during the static capture (°/s against time), as the paper's "
                         "Fig. 1; long records are drawn as the min/max envelope per pixel column. "
                         + (f"Static part: {S.static_where}." if S.static_where else ""))
        out.append(_drawn(f, (S.static_batch is not None and len(S.static_batch) >= 2) or S.static_env is not None,
                          lambda: _fig_static(S), lambda: S.noise_error or "no static capture"))

        f = ReportFigure("fig2", "fig2_spectrum.png", "Fig. 2: single-sided amplitude spectrum per track",
                         "Amplitude spectrum |ω(f)| of the raw gyro rate over each track (Hann window, amplitude "
                         "normalised: a sinusoid of amplitude A peaks at A), drawn as the peak per column of log "
                         "frequency. The check: at least 99 % of the non-DC energy lies below fs/10, i.e. the "
                         "motion lies well below half the sample rate (the paper's Nyquist-Shannon argument).")
        out.append(_drawn(f, bool(specs), lambda: _fig_spectrum(S, specs), lambda: "no track captured"))

        f = ReportFigure("fig3", "fig3_rate_difference.png",
                         "Fig. 3: angular-rate difference before and after calibration",
                         "δω = ω_raw − ω_calibrated per axis over the tracks (°/s against session time), as the "
                         "paper's Fig. 3: the bias at rest, plus the scale-factor and cross-coupling corrections "
                         "while the sensor turns. Shaded: the tracks.")
        out.append(_drawn(f, S.fit is not None and bool(fdiff), lambda: _fig_rate_difference(S, fdiff),
                          lambda: f"no fit: {S.st.no_fit}" if S.fit is None else "no track captured"))

        ci = ("Overlapping Allan deviation of each gyro axis at octave τ with 68 % confidence intervals "
              "(chi-squared, Greenhall EDF)")
        if getattr(S.cap, "is_imported", False):
            ci += " (an imported recording: no datasheet lines, the ADIS16405's figures do not apply)."
        else:
            s = S.info.sensor if S.info is not None else sensors.default()
            ci += (f", against the {s.name} datasheet's angle random walk "
                   f"({s.arw_deg_per_sqrt_hr:g} °/√hr, the −½ slope line) and in-run bias stability "
                   f"({s.bias_stability_dps:g} °/s).")
        f = ReportFigure("allan", "allan_deviation.png", "Allan deviation of the static capture", ci)
        out.append(_drawn(f, S.noise_rep is not None, lambda: _fig_allan(S),
                          lambda: S.noise_error or "no static capture"))

        from .. import report_thermal

        f = ReportFigure("thermal", "bias_vs_temperature.png", "Gyro bias vs temperature",
                         "Each axis's mean rate over the still 1 s blocks (merged into at most 120) against the "
                         "temperature, the fitted bias(T) polynomial and its ±3σ band (the wander's correlation "
                         "accounted for), over the fitted range only: the thermal model is never extrapolated.")
        tm, why = report_thermal.fit_for_report(S.batch, S.steps)
        out.append(_drawn(f, tm is not None,
                          lambda: report_thermal.fig_bias_temperature(tm, report_thermal.saved_model(S.previous)),
                          lambda: why))

        f = ReportFigure("temperature", "temperature.png", "Temperature over the session",
                         "The sensor's temperature (°C) against session time, with the temperature of the data the "
                         f"fit used and the procedure's target ({S.target:.1f} °C). Shaded: the session's steps.")
        f.png = _fig_temperature(S)
        out.append(f)
    return out
