"""The report's HTML: one self-contained page (inline CSS, figures as data URIs)."""

from __future__ import annotations

import base64
import math

import numpy as np

from .. import __version__
from ..noise import temp_range_text
from .. import sensors
from .data import AXES, CROSS_IDX, SIGNIFICANT, _Session, _e, _finite, _num
from .figures import ReportFigure


# --- HTML ------------------------------------------------------------------------------------

CSS = """
body { font-family: "DejaVu Sans", Helvetica, Arial, sans-serif; font-size: 10.5pt; color: #000; background: #fff;
       max-width: 1060px; margin: 1.2em auto; padding: 0 1em; line-height: 1.35; }
h1 { font-size: 16pt; margin: 0.2em 0 0.1em; }
h2 { font-size: 13pt; border-bottom: 1px solid #444; margin-top: 1.4em; padding-bottom: 0.15em; }
.sub { color: #333; margin: 0 0 0.8em; }
table { border-collapse: collapse; margin: 0.5em 0 0.8em; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #999; padding: 0.2em 0.5em; vertical-align: top; }
th { background: #eee; text-align: left; }
td.n { text-align: right; white-space: nowrap; }
table.kv th { width: 13em; }
.badge { display: inline-block; padding: 0.05em 0.55em; border: 1.5px solid; border-radius: 0.3em; font-weight: bold; }
.pass { color: #0a5a12; } .fail, .aborted, .incomplete { color: #9a1c00; }
.bad { color: #9a1c00; font-weight: bold; }
.nofit { border: 2px solid #9a1c00; padding: 0.5em 0.8em; color: #9a1c00; font-weight: bold; margin: 0.6em 0; }
.missing { border: 1px dashed #9a1c00; padding: 0.5em 0.8em; color: #9a1c00; }
figure { margin: 1em 0 1.4em; page-break-inside: avoid; break-inside: avoid; }
figure img { max-width: 100%; height: auto; border: 1px solid #ccc; }
figcaption { font-size: 9.5pt; color: #222; margin-top: 0.3em; }
ul.notes li { margin: 0.15em 0; }
.small { font-size: 9pt; color: #333; }
code { font-size: 9.5pt; }
@media print { body { max-width: none; margin: 0; } h2 { page-break-after: avoid; } }
@page { margin: 14mm; }
"""


def _kv(rows: list[tuple[str, str]], tid: str) -> str:
    body = "".join(f'<tr><th scope="row">{_e(k)}</th><td>{v}</td></tr>' for k, v in rows)
    return f'<table class="kv" id="{tid}">{body}</table>'


def _header_rows(S: _Session) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    info = S.info
    dev = S.meta.get("device") if isinstance(S.meta.get("device"), dict) else {}
    if info is not None:
        warn = info.sensor.check_prod_id(info.prod_id)
        pid = f"PROD_ID 0x{info.prod_id:04X}" + (f' <span class="bad">({_e(warn)})</span>' if warn else "")
        rows.append(("Device", f"{_e(info.sensor.name)}, {pid}, gyro range ±{info.gyro_range_dps} °/s, "
                               f"firmware {_e(info.firmware or '(none reported)')}, SMPL_PRD 0x{info.smpl_prd:04X} "
                               f"(nominal {info.nominal_rate_hz:.4f} Hz)"))
    elif dev:
        rows.append(("Device", _e(f"{dev.get('model', sensors.DEFAULT_NAME)} (from the metadata; no INFO frame), PROD_ID "
                                  f"{dev.get('prod_id')}, range ±{dev.get('gyro_range_dps')} °/s, firmware "
                                  f"{dev.get('firmware')}")))
    else:
        rows.append(("Device", '<span class="bad">no INFO frame: model, range and firmware unknown (±300 °/s '
                               'assumed)</span>'))
    rows.append(("Serial", _e(S.serial or "(unknown)")))
    proc = S.meta.get("procedure")
    if isinstance(proc, dict):
        proc = proc.get("name") or str(proc)
    ptxt = _e(proc or ("(bare dump: no session metadata)" if not S.cap.is_session else "(none recorded)"))
    if S.meta.get("procedure_file"):
        ptxt += f' <span class="small">({_e(S.meta["procedure_file"])})</span>'
    rows.append(("Procedure", ptxt))
    outcome, reason = S.outcome
    if S.cap.is_session:
        oc = outcome or "incomplete"
        txt = f'<span class="badge {_e(oc)}">{_e(oc)}</span>'
        if outcome is None:
            txt += " no outcome recorded: the session ended without closing (crash, kill or unplug)"
        if reason:
            txt += f" {_e(reason)}"
    else:
        txt = "(bare dump: no outcome recorded)"
    rows.append(("Outcome", txt))
    rows.append(("Started", _e(S.meta.get("started") or "—")))
    rows.append(("Ended", _e(S.meta.get("ended") or "(not recorded)")))
    if S.temp_long is not None:  # a long capture: its whole session, from the spill
        tl = S.temp_long
        t_start, t_end, t_min, t_max = tl["start_c"], tl["end_c"], tl["min_c"], tl["max_c"]
    else:
        T = S.temp.astype(float)
        k = max(1, int(round(S.fs))) if _finite(S.fs) else 1
        t_start = float(T[:k].mean())
        t_end = float(T[-k:].mean())
        t_min, t_max = float(T.min()), float(T.max())
    fit_t = S.fit.temperature_c if S.fit is not None else (
        S.st.segments.temperature_c if S.st.segments is not None else float("nan"))
    rows.append(("Temperatures", f"start {_num(t_start, '.2f', '°C')}, end {_num(t_end, '.2f', '°C')}, "
                                 f"range {_num(t_min, '.2f')} to {_num(t_max, '.2f', '°C')} over the session; "
                                 f"fit data at {_num(fit_t, '.2f', '°C')} (target {S.target:.1f} °C)"))
    dur = S.duration_s
    rows.append(("Data", f"{S.n_total} samples, {dur:.2f} s, mean rate {_num(S.fs, '.3f', 'Hz')}"
                         + (f" (the fit read {S.n} of them: {_e(S.long.note)})" if S.long is not None and S.long.note
                            else "")))
    st = S.dc.stats
    bad = lambda x: f'<span class="bad">{x}</span>' if x else str(x)  # noqa: E731
    gaps = st.gaps
    gtxt = ""
    if gaps:
        gtxt = " (" + ", ".join(f"{g.count} before sample {g.index}" for g in gaps[:5]) + (
            f", … {len(gaps) - 5} more gaps" if len(gaps) > 5 else "") + ")"
    dec = (f"{bad(st.crc_errors)} CRC errors, {bad(st.dropped)} dropped samples in {len(gaps)} gaps{_e(gtxt)}, "
           f"{bad(st.truncated)} truncated, {bad(st.malformed)} malformed, {st.duplicates} duplicate frames, "
           f"{st.skipped_bytes} bytes outside frames; flags: {bad(st.stale)} stale, {bad(st.alarm)} alarm, "
           f"{bad(st.saturated)} saturated samples")
    rows.append(("Decoding", dec))
    kind = "session directory" if S.cap.is_session else "bare byte dump"
    rows.append(("Capture", f"<code>{_e(S.cap.path)}</code> ({kind}, "
                            f"{st.bytes_in} bytes), sha256 <code>{_e(S.sha256)}</code>"))
    fit = S.fit
    if fit is not None:
        chi = (f", χ²/dof = {fit.chi2:.1f}/{fit.dof} = {fit.reduced_chi2:.2f}" if _finite(fit.reduced_chi2) else "")
        rows.append(("Fit", f"method {_e(fit.method)}, {fit.tracks_used} of {len(fit.tracks)} tracks used, residual "
                            f"(RMS over used tracks) {_num(fit.residual_before_deg, '.3f', '°')} before, "
                            f"{_num(fit.residual_after_deg, '.4f', '°')} after{chi}"))
    else:
        rows.append(("Fit", f'<span class="bad">no fit: {_e(S.st.no_fit)}</span>'))
    cv = S.meta.get("tool_version")
    rows.append(("Tool", f"benchtool {_e(__version__)}" + (f" (capture recorded with benchtool {_e(cv)})" if cv else "")
                 + (f", host {_e(S.meta['host'])}" if S.meta.get("host") else "")))
    return rows


def _param_values(src) -> list[tuple[str, str, float, float, float]]:
    """[(name, unit, value, sigma, display factor)] of a FitResult or a profile dict."""
    if isinstance(src, dict):
        g = src.get("gyro") or {}
        get = lambda k, shape: np.asarray(g.get(k, np.full(shape, np.nan)), float)  # noqa: E731
        b, bs = get("bias_dps", 3), get("bias_sigma_dps", 3)
        s, ss = get("scale", 3), get("scale_sigma", 3)
        c, cs = get("cross", (3, 3)), get("cross_sigma", (3, 3))
    else:
        b, bs, s, ss = src.bias_dps, src.bias_sigma_dps, src.scale, src.scale_sigma
        c, cs = np.asarray(src.cross), np.asarray(src.cross_sigma)
    out = [(f"bias {AXES[i]}", "°/s", float(b[i]), float(bs[i]), 1.0) for i in range(3)]
    out += [(f"scale {AXES[i]}", "ppm", float(s[i]), float(ss[i]), 1e6) for i in range(3)]
    out += [(f"cross {AXES[i]}{AXES[j]}", "ppm", float(c[i][j]), float(cs[i][j]), 1e6) for i, j in CROSS_IDX]
    return out


def _params_html(S: _Session) -> str:
    fit, prev = S.fit, S.previous
    parts = []
    if fit is None:
        parts.append(f'<p class="nofit" id="nofit">no fit: {_e(S.st.no_fit)}</p>')
    new = _param_values(fit) if fit is not None else None
    old = _param_values(prev) if prev is not None else None
    if new is None and old is None:
        parts.append(f'<p class="small">Previous profile: {_e(S.previous_where)}.</p>')
        return "".join(parts)
    ref = new or old
    head = ("<tr><th>parameter</th><th>unit</th><th>new ± 1σ</th><th>previous ± 1σ</th><th>change</th>"
            "<th>change / σ</th></tr>")
    body = []
    for k, (name, unit, _, _, fac) in enumerate(ref):
        fmt = ".4f" if unit == "°/s" else ".0f"
        sfmt = ".4f" if unit == "°/s" else ".0f"
        cells = [f"<td>{_e(name)}</td>", f"<td>{_e(unit)}</td>"]
        vals = []
        for src in (new, old):
            if src is None:
                cells.append("<td class='n'>—</td>")
                vals.append(None)
                continue
            _, _, v, s, _ = src[k]
            txt = _num(v * fac, "+" + fmt) + (f" ± {_num(s * fac, sfmt)}" if _finite(s) else " (no σ)")
            cells.append(f"<td class='n'>{txt}</td>")
            vals.append((v, s))
        if vals[0] is not None and vals[1] is not None and _finite(vals[1][0]):
            (v1, s1), (v0, s0) = vals
            d = v1 - v0
            sig = math.hypot(s1 if _finite(s1) else 0.0, s0 if _finite(s0) else 0.0)
            cells.append(f"<td class='n'>{_num(d * fac, '+' + fmt)}</td>")
            if sig > 0:
                z = d / sig
                cls = " bad" if abs(z) > SIGNIFICANT else ""
                cells.append(f"<td class='n{cls}'>{_num(z, '+.1f')}</td>")
            else:
                cells.append("<td class='n'>—</td>")
        else:
            cells += ["<td class='n'>—</td>", "<td class='n'>—</td>"]
        body.append("<tr>" + "".join(cells) + "</tr>")
    parts.append(f'<table id="parameters">{head}{"".join(body)}</table>')
    cap = ("Error model <code>ω_meas = (I + diag(scale) + cross) · ω_true + bias</code>; <code>cross ij</code> is "
           "the sensitivity of axis i to rate about axis j. σ of the change: the two 1σ in quadrature "
           f"(|change/σ| above {SIGNIFICANT:g} in red). Previous profile: {_e(S.previous_where)}.")
    if fit is not None:
        cap += f" New: this capture's {_e(fit.method)} fit at {fit.temperature_c:.2f} °C."
    parts.append(f'<p class="small">{cap}</p>')
    return "".join(parts)


def _tracks_html(S: _Session) -> str:
    if not S.tracks:
        why = S.st.seg_error or ("the capture holds no track" if S.st.segments is not None else S.st.no_fit)
        return f'<p class="missing" id="tracks">No track: {_e(why)}.</p>'
    head = ("<tr><th>track</th><th>status</th><th>time (s)</th><th>duration (s)</th><th>rotation (°)</th>"
            "<th>residual before (°)</th><th>residual after (°)</th><th>drift before (°/min)</th>"
            "<th>drift after (°/min)</th><th>peak |ω| (°/s)</th><th>spectrum</th></tr>")
    rows = []
    for tr in S.tracks:
        cls = "pass" if tr.used else "fail"
        chk = tr.check
        spec = "—" if chk is None else ("OK" if chk["ok"] else '<span class="bad">flagged</span>')
        span = f"{tr.t0:.1f}–{tr.t1:.1f}" if _finite(tr.t0) else "—"
        rows.append(
            f'<tr><td>{_e(tr.name)}</td><td class="{cls}">{_e(tr.status)}</td><td class="n">{span}</td>'
            f'<td class="n">{_num(tr.duration_s, ".2f")}</td><td class="n">{_num(tr.rotation_deg, ".1f")}</td>'
            f'<td class="n">{_num(tr.res_before, ".3f")}</td><td class="n">{_num(tr.res_after, ".3f")}</td>'
            f'<td class="n">{_num(tr.drift_before, ".2f")}</td><td class="n">{_num(tr.drift_after, ".3f")}</td>'
            f'<td class="n">{_num(tr.peak_dps, ".1f")}</td><td>{spec}</td></tr>')
    out = [f'<table id="tracks">{head}{"".join(rows)}</table>',
           '<p class="small">Rotation: angle of the calibrated (or, without a fit, bias-corrected) gyro rotation '
           'between the track\'s rests; residual: angle between the gyro rotation (raw rates before, calibrated '
           'after) and the reference rotation from gravity and the magnetic field at the rests; drift: residual per '
           'minute of integration (duration: from the end of the first rest to the start of the last).</p>']
    rej = [tr for tr in S.tracks if not tr.used and tr.reason]
    if rej:
        items = "".join(f"<li><b>{_e(tr.name)}</b>: {_e(tr.reason)}</li>" for tr in rej)
        out.append(f'<h3 id="rejected-title">Rejected tracks</h3><ul class="notes" id="rejected">{items}</ul>')
    if S.fit is None and S.tracks:
        why = S.st.seg_error or S.st.data_error or S.st.no_fit
        out.append(f'<p class="small">No fit ran ({_e(why)}): rotations are of the bias-corrected gyro, residuals '
                   'of the raw rates.</p>')
    flagged = [tr for tr in S.tracks if tr.flags]
    if flagged:
        items = "".join(f"<li><b>{_e(tr.name)}</b>: {_e('; '.join(tr.flags))}</li>" for tr in flagged)
        out.append(f'<ul class="notes" id="track-notes">{items}</ul>')
    sup = S.superseded()
    if sup:
        items = "".join(f"<li><b>{_e(s['step'])}</b> ({_e(s['outcome'])} at sample {_e(s['sample'])})"
                        f"{': ' + _e(s['reason']) if s['reason'] else ''}</li>" for s in sup)
        out.append('<h3>Track attempts the session did not keep</h3>'
                   f'<ul class="notes" id="superseded">{items}</ul>')
    return "".join(out)


def _noise_html(S: _Session) -> str:
    rep = S.noise_rep
    if rep is None:
        return f'<p class="missing" id="noise">No noise analysis: {_e(S.noise_error or "no static part")}.</p>'
    G = rep["gyro"]

    def row(label, f, ds=""):
        return (f"<tr><th scope='row'>{_e(label)}</th>" + "".join(f"<td class='n'>{f(G[a])}</td>" for a in AXES)
                + f"<td class='n'>{ds}</td></tr>")

    def bi(d, key, fmt, k=1.0):
        v = d[key]
        pre = "" if d["bias_instability_reached"] else "≤ "
        return pre + _num(None if v is None else k * v, fmt)

    def arw(d):
        lo, hi = d["arw_ci_deg_per_sqrt_hr"]
        return f"{_num(d['arw_deg_per_sqrt_hr'], '.3f')} [{_num(lo, '.2f')}, {_num(hi, '.2f')}]"

    sheet = bool(rep.get("datasheet"))  # False for an imported recording (another IMU)
    D = (lambda text: text) if sheet else (lambda text: "")  # noqa: E731
    ds = rep.get("datasheet") or sensors.default().datasheet()  # the figures of the capture's model
    rows = [
        row("mean (°/s)", lambda d: _num(d["mean_dps"], "+.4f")),
        row("σ per sample (°/s)", lambda d: _num(d["sigma_dps"], ".3f"), D(f"{ds['gyro_output_noise_dps_rms']:g} rms")),
        row("ARW (°/√hr) [68 % CI]", arw, D(f"{ds['arw_deg_per_sqrt_hr']:g}")),
        *([row("ARW / datasheet", lambda d: _num(d["vs_datasheet"]["arw_ratio"], ".2f"))] if sheet else []),
        row("bias instability, ADEV minimum (°/s)", lambda d: bi(d, "bias_instability_dps", ".4f"),
            D(f"{ds['bias_stability_dps']:g}")),
        row("bias instability (°/hr)", lambda d: bi(d, "bias_instability_deg_per_hr", ".1f"),
            D(f"{3600 * ds['bias_stability_dps']:.1f}")),
        row("at τ (s)", lambda d: _num(d["bias_instability_tau_s"], ".3g")
            + ("" if d["bias_instability_reached"] else " (not reached)")),
        row("rate random walk (°/hr/√hr)", lambda d: _num(d["rrw_deg_per_hr_per_sqrt_hr"], ".3g")
            if d["rrw_status"] == "ok" else "record too short"),
    ]
    head = ("<tr><th></th>" + "".join(f"<th>{a}</th>" for a in AXES)
            + ("<th>datasheet</th>" if sheet else "<th>datasheet (none: imported IMU)</th>") + "</tr>")
    txt = (f'<table id="noise">{head}{"".join(rows)}</table><p class="small">From {_e(rep["static_part"])}: '
           f'{rep["n_samples"]} samples, {rep["duration_s"]:.1f} s at {rep["rate_hz"]:.3f} Hz, '
           f'temperature {temp_range_text(rep)}. ≤: the Allan deviation does not rise '
           'again within the record, so the minimum is an upper bound. <code>benchtool noise CAPTURE</code> gives '
           'the accelerometer\'s figures too.</p>')
    return txt


def _figure_html(f: ReportFigure) -> str:
    if f.png is None:
        return (f'<figure id="{f.key}"><p class="missing" id="{f.key}-missing">{_e(f.title)}: not drawn '
                f'({_e(f.missing)}).</p></figure>')
    b64 = base64.b64encode(f.png).decode("ascii")
    return (f'<figure id="{f.key}"><img id="{f.key}-img" alt="{_e(f.title)}" src="data:image/png;base64,{b64}">'
            f'<figcaption><b>{_e(f.title)}.</b> {_e(f.caption)} <span class="small">(also '
            f'<a href="{_e(f.filename)}">{_e(f.filename)}</a>)</span></figcaption></figure>')


def _notes_html(S: _Session) -> str:
    items = []
    if S.fit is not None:
        items += [("fit", n) for n in S.fit.notes]
    elif S.st.segments is not None:
        items += [("segments", n) for n in S.st.segments.notes]
    items += [("warning", w) for w in S.st.warnings]
    if S.st.data_error:
        items.append(("warning", f"fit data: {S.st.data_error}"))
    items += [("capture", w) for w in S.cap.warnings]
    items += [("session", e.get("message")) for e in S.events if e.get("event") == "warning" and e.get("message")]
    if S.noise_rep is not None:
        items += [("noise", w) for w in S.noise_rep.get("warnings", [])]
    if not items:
        return '<p id="notes">None.</p>'
    li = "".join(f"<li><b>{_e(k)}</b>: {_e(v)}</li>" for k, v in items)
    return f'<ul class="notes" id="notes">{li}</ul>'


def _html(S: _Session, figs: list[ReportFigure]) -> str:
    F = {f.key: f for f in figs}
    for key in ("fig1", "fig2", "fig3", "allan", "temperature", "thermal"):
        F.setdefault(key, ReportFigure(key, "", key, "", None, "figures not drawn"))
    dev = S.meta.get("device") if isinstance(S.meta.get("device"), dict) else {}
    model = S.info.sensor.name if S.info is not None else (dev.get("model") or sensors.DEFAULT_NAME)
    outcome, _ = S.outcome
    oc = outcome or ("incomplete" if S.cap.is_session else "bare dump")
    title = f"Calibration report: {model} {S.serial or '(unknown serial)'}"
    res = ("no fit" if S.fit is None else
           f"{S.fit.method} fit, {S.fit.tracks_used} tracks, residual {S.fit.residual_before_deg:.2f}° → "
           f"{S.fit.residual_after_deg:.3f}°")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="sub">Outcome <span class="badge {_e(oc.split()[0])}">{_e(oc)}</span> · {_e(res)} · '
        f'benchtool {_e(__version__)}</p>',
        '<h2 id="session-title">Session</h2>', _kv(_header_rows(S), "header"),
        '<h2 id="parameters-title">Parameters ± 1σ against the previous profile</h2>', _params_html(S),
        '<h2 id="tracks-title">Tracks</h2>', _tracks_html(S),
        "<h2 id=\"paper-figures\">The paper's figures</h2>",
        _figure_html(F["fig1"]), _figure_html(F["fig2"]), _figure_html(F["fig3"]),
        '<h2 id="noise-title">Noise of the static capture</h2>', _noise_html(S), _figure_html(F["allan"]),
        '<h2 id="temperature-title">Temperature</h2>', _figure_html(F["temperature"]),
        '<h2 id="thermal-title">Bias vs temperature</h2>', _figure_html(F["thermal"]),
        '<h2 id="notes-title">Notes and warnings</h2>', _notes_html(S),
        f'<p class="small">Written by benchtool {_e(__version__)} <code>report</code>. Figures after '
        'Cviklovič et al., <i>Gyroscope calibration with the method of simulated identification</i>, '
        'Res. Agr. Eng. 59 (2013). The PNG files beside this file are the same figures.</p>',
        "</body></html>", "",
    ]
    return "\n".join(parts)
