"""What is in a capture: :func:`summarize` (``benchtool inspect --json``), :func:`format_summary`
(the table ``benchtool inspect`` prints) and ``benchtool inspect`` itself."""

from __future__ import annotations

import json
import math

import numpy as np

from . import protocol
from .capture import Capture, _is_index, _json_default, open_capture, steps_from_events
from . import sensors


# --- inspect ---------------------------------------------------------------------------------

def _r(x: float, nd: int = 4) -> float | None:
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _facts_in_memory(d: protocol.DecodedCapture) -> dict:
    st, b = d.stats, d.batch
    n = len(b)
    t = b.t_us
    dt = np.diff(t) if n >= 2 else np.zeros(0)
    return {"stats": st, "n": n, "t_first": int(t[0]) if n else 0, "t_last": int(t[-1]) if n else 0,
            "median_us": float(np.median(dt)) if dt.size else None, "info": d.info, "infos": d.infos,
            "temp": ((float(b.temp_c.min()), float(b.temp_c.max()), float(b.temp_c[0]), float(b.temp_c[-1]))
                     if n else None)}


def _facts_streamed(cap: "Capture") -> dict:
    """What :func:`summarize` needs, from one chunked pass (memory independent of the length)."""
    from . import stream

    hist = stream.DtHistogram()
    n, t_first, t_last = 0, 0, 0
    tmin = tmax = tfirst = tlast = None
    with stream.progress(cap.size_bytes, f"reading {cap.raw_path.name}") as bar:
        sd = stream.StreamDecode(cap.raw_path, on_bytes=bar.update)
        for b in sd:
            t = b.t_us
            if n == 0:
                t_first = int(t[0])
                tfirst = int(b.temp_lsb[0])
            t_last = int(t[-1])
            hist.add(t)
            tl = b.temp_lsb
            lo, hi = int(tl.min()), int(tl.max())
            tmin = lo if tmin is None else min(tmin, lo)
            tmax = hi if tmax is None else max(tmax, hi)
            tlast = int(tl[-1])
            n += len(b)
    c = (sd.info.sensor if sd.infos else sensors.default()).temp_c  # TEMP_OUT counts -> °C
    return {"stats": sd.stats, "n": n, "t_first": t_first, "t_last": t_last, "median_us": hist.median(),
            "info": sd.info if sd.infos else None, "infos": sd.infos,
            "temp": (c(tmin), c(tmax), c(tfirst), c(tlast)) if n else None}


def summarize(cap: Capture) -> dict:
    """What is in a capture, as a JSON-ready dict (``benchtool inspect --json``). A wire capture
    not yet decoded is read in chunks (bounded memory, any length)."""
    if cap._decoded is not None or cap.is_imported:
        f = _facts_in_memory(cap.decoded)
    else:
        f = _facts_streamed(cap)
    st, n = f["stats"], f["n"]
    duration_s = float(f["t_last"] - f["t_first"]) * 1e-6 if n >= 2 else 0.0
    intervals = n - 1 + st.dropped if n >= 2 else 0
    rate_hz = intervals / duration_s if duration_s > 0 else None
    median_us = f["median_us"]
    info = f["info"]
    nominal = info.nominal_rate_hz if info is not None else None
    device, changes = _device(info, f["infos"])
    s: dict = {
        "path": str(cap.path),
        "kind": cap.kind,
        "bytes": int(st.bytes_in),
        "sha256": cap.sha256(),
        "frames": int(st.frames),
        "info_frames": int(st.info_frames),
        "duration_s": _r(duration_s, 6),
        "rate_hz": _r(rate_hz, 3) if rate_hz is not None else None,
        "rate_median_hz": _r(1e6 / median_us, 3) if median_us else None,
        "frame_interval_us": {"median": _r(median_us, 1), "mean": _r(duration_s * 1e6 / intervals, 1)}
        if median_us else None,
        "nominal_rate_hz": _r(nominal, 4) if nominal is not None else None,
        "rate_error_ppm": _r((rate_hz / nominal - 1.0) * 1e6, 1) if rate_hz and nominal else None,
        "crc_errors": int(st.crc_errors),
        "dropped": int(st.dropped),
        "gaps": [g.to_dict() for g in st.gaps],
        "duplicates": int(st.duplicates),
        "truncated": int(st.truncated),
        "malformed": int(st.malformed),
        "other_frames": int(st.other_frames),
        "skipped_bytes": int(st.skipped_bytes),
        "stale": int(st.stale),
        "alarm": int(st.alarm),
        "saturated": int(st.saturated),
        "device": device,
        "device_changes": changes,
        "temperature_c": ({"min": _r(f["temp"][0]), "max": _r(f["temp"][1]),
                           "first": _r(f["temp"][2]), "last": _r(f["temp"][3])} if n else None),
        "warnings": list(cap.warnings),
    }
    if cap.is_imported:
        _add_imported(s, cap, n)
    if cap.is_session:
        _add_session(s, cap, n)
    return s


def _device(info, infos: list) -> tuple:
    """The INFO frame's device as a dict (with a PROD_ID warning if any) and the changes of the
    device settings later INFO frames show: (device or None, [changes])."""
    device = None
    if info is not None:
        device = info.to_dict()
        warn = info.sensor.check_prod_id(info.prod_id)
        if warn:
            device["prod_id_warning"] = warn
    changes, prev = [], info
    for idx, inf in infos[1:]:
        if inf != prev:
            changes.append({"sample": idx, **inf.to_dict()})
        prev = inf
    return device, changes


def _add_imported(s: dict, cap: Capture, n: int) -> None:
    """An imported recording's part of the summary: its unit, sources and mapping."""
    m = cap.meta if isinstance(cap.meta, dict) else {}
    s["imported"] = {"model": m.get("model"), "serial": m.get("serial"), "sources": m.get("sources", []),
                     "mapping": m.get("mapping"), "has_mag": m.get("has_mag"), "has_temp": m.get("has_temp"),
                     "gyro_range_dps": m.get("gyro_range_dps")}
    if n and not np.isfinite(cap.decoded.batch.temp_c).any():
        s["temperature_c"] = None


def _add_session(s: dict, cap: Capture, n: int) -> None:
    """A session directory's part of the summary: its metadata, steps and outcome, with the
    warnings of steps past the data and of a session that never closed."""
    meta = cap.meta
    end_ev = next((e for e in reversed(cap.events) if e.get("event") == "end"), None)
    outcome = meta.get("outcome") or (end_ev or {}).get("outcome")
    s["session"] = {
        "meta": meta,
        "events": len(cap.events),
        "steps": steps_from_events(cap.events),
        "outcome": outcome,
        "complete": outcome is not None,
        "warnings": [e.get("message") for e in cap.events if e.get("event") == "warning"],
    }
    beyond = [st for st in s["session"]["steps"]
              if any(_is_index(st.get(k)) and st[k] > n for k in ("start", "end"))]
    if beyond:
        s["warnings"].append(f"the samples end at {n}, before the events: {len(beyond)} step(s) reach past the "
                             f"data (a truncated raw.bin?); a replay uses the data up to sample {n}")
    if outcome is None:
        s["warnings"].append("no outcome recorded: the session ended without closing (crash, kill or unplug); "
                             "everything up to the last flush is kept")


def _fmt(x, unit: str, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f} {unit}"


def format_summary(s: dict) -> str:
    """The readable table ``benchtool inspect`` prints (units in every figure)."""
    rows: list[tuple[str, str]] = []
    add = lambda k, v: rows.append((k, v))  # noqa: E731
    kinds = {"session": "session directory", "dump": "bare byte dump",
             "imported": "imported recording: physical units, no wire frames"}
    add("capture", f"{s['path']} ({kinds.get(s['kind'], s['kind'])})")
    imp = s.get("imported")
    if imp is not None:
        add("size", f"{s['bytes']} B of samples")
    else:
        add("size", f"{s['bytes']} B ({s['skipped_bytes']} B outside frames)")
    add("sha256", s["sha256"])
    _device_rows(s, add)
    add("frames", f"{s['frames']} samples" + ("" if imp is not None else f", {s['info_frames']} INFO frames"))
    add("duration", _fmt(s["duration_s"], "s"))
    add("rate", _rate_text(s))
    _integrity_rows(s, add)
    tc = s.get("temperature_c")
    if tc:
        add("temperature", f"{tc['min']:.2f} °C to {tc['max']:.2f} °C (first {tc['first']:.2f} °C, last {tc['last']:.2f} °C)")
    ses = s.get("session")
    if ses:
        _session_rows(ses, add)
    for w in s.get("warnings", []):
        add("warning", w)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _device_rows(s: dict, add) -> None:
    """The unit: an imported recording's (model, serial, sources), the INFO frame's, or none."""
    imp = s.get("imported")
    dev = s.get("device")
    if imp is not None:
        rng = imp.get("gyro_range_dps")
        add("device", f"{imp.get('model') or '(model unknown)'} serial {imp.get('serial') or '(none)'}, "
                      f"gyro range {'±%g °/s' % rng if isinstance(rng, (int, float)) else 'unknown'}, "
                      f"{'with' if imp.get('has_mag') else 'no'} magnetometer, "
                      f"{'with' if imp.get('has_temp') else 'no'} temperature")
        for src in imp.get("sources") or []:
            if isinstance(src, dict):
                add("source", f"{src.get('path')} ({src.get('role', 'data')}, sha256 {src.get('sha256')})")
    elif dev:
        add("device", f"{dev['model']} serial {dev['serial'] or '(none)'}, firmware {dev['firmware'] or '(none)'}, "
                      f"PROD_ID 0x{dev['prod_id']:04X}, range ±{dev['gyro_range_dps']} °/s, "
                      f"nominal {dev['nominal_rate_hz']:.4f} Hz")
        if dev.get("prod_id_warning"):
            add("warning", dev["prod_id_warning"])
    else:
        add("device", "no INFO frame (scales assume ±300 °/s)")
    for c in s.get("device_changes", []):
        add("warning", f"device settings change at sample {c['sample']}: SENS_AVG 0x{c['sens_avg']:04X}, "
                       f"SMPL_PRD 0x{c['smpl_prd']:04X}, serial {c['serial']}")


def _rate_text(s: dict) -> str:
    """The sample rate: mean, from the median interval, against the nominal rate."""
    rate = _fmt(s["rate_hz"], "Hz") + " mean" if s["rate_hz"] is not None else "n/a (fewer than 2 samples)"
    if s.get("rate_median_hz") is not None:
        rate += f", {s['rate_median_hz']:.3f} Hz from the median interval ({s['frame_interval_us']['median']:.1f} µs)"
    if s.get("nominal_rate_hz") is not None:
        rate += f"; nominal {s['nominal_rate_hz']:.4f} Hz"
        if s.get("rate_error_ppm") is not None:
            rate += f" ({s['rate_error_ppm']:+.0f} ppm)"
    return rate


def _integrity_rows(s: dict, add) -> None:
    """Dropped samples and gaps, CRC errors, other frame faults and the sample flags."""
    imp = s.get("imported")
    gaps = s["gaps"]
    drop = f"{s['dropped']} samples in {len(gaps)} gaps"
    if gaps:
        shown = ", ".join(f"{g['count']} from seq {g['first_missing_seq']} (before sample {g['index']})" for g in gaps[:5])
        drop += ": " + shown + (f", … {len(gaps) - 5} more gaps" if len(gaps) > 5 else "")
    if imp is not None:
        add("dropped", f"{s['dropped']} samples missing (timestamp steps longer than 1.5 sample periods)")
    else:
        add("dropped", drop)
        add("crc errors", f"{s['crc_errors']} frames")
    other = []
    for k in ("truncated", "malformed", "duplicates", "other_frames"):
        if s[k]:
            other.append(f"{s[k]} {k.replace('_', ' ')}")
    if other:
        add("other", ", ".join(other) + " (frames)")
    if imp is not None:
        add("flags", f"{s['saturated']} saturated (samples)")
    else:
        add("flags", f"{s['stale']} stale, {s['alarm']} alarm, {s['saturated']} saturated (samples)")


def _session_rows(ses: dict, add) -> None:
    """A session's procedure, unit, times, outcome, steps and warnings."""
    m = ses["meta"]
    add("procedure", f"{m.get('procedure') or '(none)'}, unit serial {m.get('serial') or '(unknown)'}")
    add("started", f"{m.get('started', '?')} on {m.get('host', '?')}")
    add("ended", f"{m.get('ended') or '(not recorded)'}, outcome {ses['outcome'] or '(none: incomplete)'}")
    add("events", f"{ses['events']} events, {len(ses['steps'])} steps")
    for st in ses["steps"][:50]:
        span = f"samples {st['start_sample']}–{st['end_sample']}"
        add("  step", f"{st['step']} ({st['kind']}): {span}, {st['outcome'] or 'unfinished'}")
    if len(ses["steps"]) > 50:
        add("  step", f"… {len(ses['steps']) - 50} more steps")
    for w in ses["warnings"]:
        add("warning", str(w))


def cli_inspect(args) -> int:
    cap = open_capture(args.capture)
    s = summarize(cap)
    if getattr(args, "json", False):
        print(json.dumps(s, indent=2, ensure_ascii=False, default=_json_default))
    else:
        print(format_summary(s))
    return 0
