"""The guided bench session in the terminal (Textual).

The app renders the engine's :class:`~benchtool.procedure.state.SessionState` and sends the
operator's keys back as commands; it never touches the device or the disk itself. The engine runs
in its own thread (the fit in a worker thread of its own) and calls :meth:`SessionApp.on_engine_state`
there; the app keeps only the newest state and posts one message at a time (coalescing), so a burst
of updates costs one redraw and the UI never blocks on I/O.

Keys (the footer shows those that apply): Space start, Enter continue, r redo / reconnect,
o override (with a reason), e extra track, i type the serial, x end as failed, q or Ctrl+C quit
(asks first; the capture is kept and the outcome recorded as aborted).
"""

from __future__ import annotations

import math
import os

import numpy as np
from rich.text import Text
from textual import events, on
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.css.query import NoMatches
from textual.message import Message
from textual.screen import ModalScreen
from textual.widgets import ContentSwitcher, Footer, Input, Static

from ..procedure.state import SessionState
from .widgets import AxisTable, BraillePlot, MeasurementList, Meter, StepsBar

try:  # the clock Textual stamps its events with (a key's ``time``)
    from textual._time import get_time as _event_clock
except ImportError:  # pragma: no cover
    from time import monotonic as _event_clock

AX = "xyz"
PANELS = ("connect", "identify", "warmup", "static", "attitude", "tracks", "fit", "save", "end")


def _light_terminal() -> bool:
    """COLORFGBG ("fg;bg") with a light background colour (7, 15) means a light terminal."""
    v = os.environ.get("COLORFGBG", "")
    try:
        return int(v.split(";")[-1]) in (7, 15)
    except ValueError:
        return False


def _short(path: str) -> str:
    """A path relative to the working directory when that is shorter."""
    if not path:
        return ""
    try:
        rel = os.path.relpath(path)
    except ValueError:
        return path
    return rel if len(rel) < len(path) else path


class StateChanged(Message):
    """The engine has a newer state (coalesced: at most one in the queue)."""


# --- modals --------------------------------------------------------------------------------------


class ConfirmScreen(ModalScreen[bool]):
    DEFAULT_CSS = """
    ConfirmScreen { align: center middle; }
    ConfirmScreen > Vertical { width: 64; height: auto; border: thick $error; background: $surface; padding: 1 2; }
    ConfirmScreen #q { color: $text; text-style: bold; }
    ConfirmScreen #d { color: $text-muted; margin-top: 1; }
    ConfirmScreen #k { color: $text; margin-top: 1; }
    """
    BINDINGS = [Binding("y", "yes", "Yes"), Binding("n,escape", "no", "No")]

    def __init__(self, question: str, detail: str = "", yes: str = "abort") -> None:
        super().__init__()
        self.question, self.detail, self.yes_label = question, detail, yes

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(self.question, id="q")
            if self.detail:
                yield Static(self.detail, id="d")
            yield Static(f"y: {self.yes_label}    n / Esc: go on with the session", id="k")

    def action_yes(self) -> None:
        self.dismiss(True)

    def action_no(self) -> None:
        self.dismiss(False)


class ReasonScreen(ModalScreen[str | None]):
    DEFAULT_CSS = """
    ReasonScreen { align: center middle; }
    ReasonScreen > Vertical { width: 70; height: auto; border: thick $warning; background: $surface; padding: 1 2; }
    ReasonScreen #q { color: $text; text-style: bold; }
    ReasonScreen #d { color: $text-muted; }
    ReasonScreen #d.-refused { color: $text-error; text-style: bold; }
    """
    BINDINGS = [Binding("escape", "cancel", "Cancel")]

    def __init__(self, question: str, detail: str = "") -> None:
        super().__init__()
        self.question, self.detail = question, detail

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(self.question, id="q")
            yield Static(self.detail or "The reason goes into the capture's record. Enter: confirm, Esc: cancel.",
                         id="d")
            yield Input(placeholder="reason", id="reason")

    def on_mount(self) -> None:
        self.query_one("#reason", Input).focus()

    @on(Input.Submitted, "#reason")
    def _submitted(self, ev: Input.Submitted) -> None:
        v = ev.value.strip()
        if v:
            self.dismiss(v)
        else:  # refused, and said so (not silently)
            d = self.query_one("#d", Static)
            d.update("A reason is needed: it goes into the capture's record. Type it, then Enter (Esc: cancel).")
            d.add_class("-refused")

    def action_cancel(self) -> None:
        self.dismiss(None)


# --- panels --------------------------------------------------------------------------------------


class Panel(Vertical):
    DEFAULT_CSS = """
    Panel { height: 1fr; padding: 0 1; }
    Panel .instr { color: $text; height: auto; max-height: 3; }
    Panel .msg { color: $text-accent; height: auto; max-height: 3; }
    Panel .msg.-bad { color: $text-error; text-style: bold; }
    Panel .head { color: $text; text-style: bold; height: 1; }
    Panel .muted { color: $text-muted; height: auto; }
    Panel BraillePlot { height: 1fr; min-height: 6; }
    """

    def compose(self) -> ComposeResult:
        yield Static("", classes="instr")
        yield from self.body()
        yield Static("", classes="msg")

    def body(self):
        return []

    def update_state(self, st: SessionState) -> None:
        self._set(".instr", st.instruction if st.step == self.id else "")
        msg = self.query_one(".msg", Static)
        text = st.message if st.step == self.id else ""
        msg.set_class(st.status == "failed", "-bad")
        self._set_w(msg, text)
        self.update_body(st)

    def update_body(self, st: SessionState) -> None:
        pass

    def _set(self, selector: str, text) -> None:
        self._set_w(self.query_one(selector, Static), text)

    @staticmethod
    def _set_w(w: Static, text) -> None:
        key = text.plain if isinstance(text, Text) else text
        if getattr(w, "_last", None) != key:
            w._last = key
            w.update(text)


class ConnectPanel(Panel):
    def body(self):
        yield Meter("measuring", id="c-meter")
        yield MeasurementList(id="c-ms")
        yield Static("", id="c-link", classes="muted")

    def update_body(self, st: SessionState) -> None:
        self.query_one("#c-meter", Meter).set(st.progress or 0.0, f"{(st.progress or 0) * 100:3.0f} %", 2.0, 2.0)
        if st.step == "connect":
            self.query_one("#c-ms", MeasurementList).set_measurements(st.measurements)
        L = st.link
        self._set("#c-link", f"{L.get('frames', 0)} frames, {L.get('crc_errors', 0)} CRC errors, "
                             f"{L.get('dropped', 0)} dropped on {L.get('label', '')}")


class IdentifyPanel(Panel):
    def body(self):
        yield MeasurementList(id="i-ms")
        yield Input(placeholder="unit serial number (letters, digits, . _ -)", id="serial")
        yield Static("", id="i-prof", classes="muted")

    def update_body(self, st: SessionState) -> None:
        if st.step == "identify":
            self.query_one("#i-ms", MeasurementList).set_measurements(st.measurements)
        inp = self.query_one("#serial", Input)
        inp.display = st.step == "identify" and st.status == "input"
        ex = st.existing_profile
        if ex:
            b = ex.get("bias_dps") or []
            s = ex.get("scale") or []
            txt = (f"Profile on file: {ex.get('created')} ({ex.get('method')}, {ex.get('versions')} versions)\n"
                   f"  bias {', '.join(f'{x:+.4f}' for x in b)} °/s\n"
                   f"  scale {', '.join(f'{x * 1e6:+.0f}' for x in s)} ppm")
        else:
            txt = "No profile on file for this unit." if st.serial else ""
        self._set("#i-prof", txt)


class WarmupPanel(Panel):
    def body(self):
        yield Static("", id="w-read", classes="head")
        yield Meter("to target", id="w-meter")
        yield BraillePlot(id="w-plot")
        yield BraillePlot(id="w-bias")
        yield MeasurementList(id="w-ms")

    def update_body(self, st: SessionState) -> None:
        T = st.temp_c
        tgt = st.target_temp_c
        slope = next((m for m in st.measurements if m.name == "slope_c_per_min"), None) if st.step == "warmup" else None
        s = f"{T:6.2f} °C" if T is not None else "  --.-- °C"
        s += f"  → target {tgt:g} °C"
        if slope is not None:
            s += f"   slope {slope.value:+.3f} °C/min"
        self._set("#w-read", s)
        p = st.progress if (st.step == "warmup" and st.progress is not None) else (1.0 if st.step != "warmup" else 0.0)
        self.query_one("#w-meter", Meter).set(p, f"{p * 100:3.0f} %", 2.0, 2.0)
        ser = st.temp
        plot = self.query_one("#w-plot", BraillePlot)
        if len(ser):
            t, v = ser.t_s, ser.values
            x1 = float(t[-1])
            x0 = max(float(t[0]), x1 - 300.0)
            sel = t >= x0
            lo = min(float(v[sel].min()), tgt - 1.0)
            hi = max(float(v[sel].max()), tgt + 0.5)
            plot.set_data([(t[sel], v[sel], 0)], (x0, max(x1, x0 + 10.0)), (math.floor(lo), math.ceil(hi)),
                          [(tgt, "target")], title=f"temperature °C, last {min(300.0, x1 - x0):.0f} s",
                          legend=[("— target", 11)])
        bt = st.bias_temp
        if st.step == "warmup" and len(bt) >= 12:
            # the bias vs temperature, growing live (5 s means, each axis from its first): the thermal
            # model's data, which the replay fits into the profile's [gyro.thermal]
            k = 10
            n = len(bt) // k * k
            T = bt.t_s[:n].reshape(-1, k).mean(axis=1)
            g = bt.values[:n].reshape(-1, k, 3).mean(axis=1)
            g = g - g[0]
            lo, hi = float(g.min()), float(g.max())
            pad = max(0.02, 0.1 * (hi - lo))
            t0, t1 = float(T.min()), float(T.max())
            self.query_one("#w-bias", BraillePlot).set_data(
                [(T, g[:, i], i) for i in range(3)], (t0, max(t1, t0 + 1.0)), (lo - pad, hi + pad), [],
                title=f"bias change vs temperature (°/s), {t0:.1f}..{t1:.1f} °C", legend=[("x", 0), ("y", 1), ("z", 2)])
        if st.step == "warmup":
            self.query_one("#w-ms", MeasurementList).set_measurements(st.measurements)


def _gyro_plot(plot: BraillePlot, st: SessionState, title: str, rng: float | None = None) -> None:
    g = st.gyro
    if len(g):
        t, v = g.t_s, g.values
        x1 = float(t[-1])
        # a step's own window grows from the left (its start at the left edge); a longer stretch
        # scrolls (the newest sample at the right edge)
        x0 = float(t[0]) if x1 - float(t[0]) < st.gyro_window_s else x1 - st.gyro_window_s
        sel = t >= x0
        if rng is None:
            m = float(np.abs(v[sel]).max()) if sel.any() else 1.0
            rng = max(5.0, m * 1.2)
            hl = []
        else:
            hl = [(st.gyro_range_dps, "limit"), (-st.gyro_range_dps, "limit")]
        plot.set_data([(t[sel], v[sel, i], i) for i in range(3)], (x0, x0 + st.gyro_window_s), (-rng, rng), hl,
                      title=title, legend=[("x", 0), ("y", 1), ("z", 2)] + ([("┄ range", 10)] if hl else []))
    else:
        plot.set_data([], (0, 1), (-1, 1), title=title)


class StaticPanel(Panel):
    # two plots, the per-axis table and up to three lines of message in the 20 rows of an 80x24
    # terminal's panel: the plots give way first (never the message)
    DEFAULT_CSS = """
    StaticPanel BraillePlot { min-height: 4; }
    """

    def body(self):
        yield Static("", id="s-phase", classes="head")
        yield Meter("captured", id="s-meter")
        yield BraillePlot(id="s-plot")
        al = BraillePlot(id="s-allan")
        al.display = False
        yield al
        yield AxisTable(id="s-table")

    def update_body(self, st: SessionState) -> None:
        mine = st.step == "static"
        if mine:
            cd = st.countdown_s
            ph = st.phase or ""
            self._set("#s-phase", f"{ph}" + (f"   {cd:5.1f} s left" if cd is not None and st.status == "running" else ""))
            p = st.progress or 0.0
            if ph == "MOTION DETECTED":  # the bar: how long it has been still again, not a stale share
                self.query_one("#s-meter", Meter).set(p, f"{p * 100:3.0f} % of the still time", 2.0, 2.0,
                                                      label="still again")
            else:
                self.query_one("#s-meter", Meter).set(p, f"{p * 100:3.0f} %", 2.0, 2.0, label="captured")
            _gyro_plot(self.query_one("#s-plot", BraillePlot), st, "gyro °/s (do not touch)")
            # the growing Allan curve while it records, where the terminal has room for it (at
            # 80x24 the gyro plot and the step's messages keep the space they had)
            al = self.query_one("#s-allan", BraillePlot)
            show = st.status == "running" and st.allan is not None and self.app.size.height >= ALLAN_MIN_ROWS
            if al.display != show:
                al.display = show
            if show:
                _allan_plot(al, st.allan)
            self.query_one("#s-table", AxisTable).set_measurements(st.measurements)


ALLAN_MIN_ROWS = 32  # terminal rows from which the static panel also shows the live Allan curve


def _allan_plot(plot: BraillePlot, allan: dict | None) -> None:
    """The static capture's Allan deviation as it grows (log-log: decades of tau and of °/s)."""
    title = "Allan deviation, log10 °/s vs log10 τ (s): grows while it records"
    if not allan or not len(allan["tau_s"]):
        plot.set_data([], (0, 1), (-1, 1), title=title + " (waiting for data)")
        return
    lt = np.log10(allan["tau_s"])
    with np.errstate(divide="ignore", invalid="ignore"):
        ld = np.log10(allan["adev_dps"])
    ok = np.isfinite(ld)
    if not ok.any():
        plot.set_data([], (0, 1), (-1, 1), title=title)
        return
    y0, y1 = math.floor(float(ld[ok].min()) * 2) / 2, math.ceil(float(ld[ok].max()) * 2) / 2
    x0 = math.floor(float(lt[0]))
    x1 = max(math.ceil(float(lt[-1])), x0 + 2)
    tmax = allan["tau_s"][-1]
    plot.set_data([(lt, ld[:, i], i) for i in range(ld.shape[1])], (x0, x1), (y0, y1),
                  title=f"{title}, τ to {tmax:.3g} s", legend=[("x", 0), ("y", 1), ("z", 2)])


class AttitudePanel(Panel):
    def body(self):
        yield Static("", id="a-phase", classes="head")
        yield MeasurementList(id="a-ms")

    def update_body(self, st: SessionState) -> None:
        if st.step == "attitude":
            cd = st.countdown_s
            self._set("#a-phase", (st.phase or "") + (f"   {cd:4.1f} s left" if cd is not None and st.status == "running" else ""))
            self.query_one("#a-ms", MeasurementList).set_measurements(st.measurements)


def advice_text(adv: dict | None) -> str:
    """Two lines: the σ the tracks so far give scale and cross-coupling (or which of them the tracks
    cannot determine yet, and why), and the next motion that helps most."""
    if not adv or not adv.get("sigmas"):
        return (adv or {}).get("text", "") if adv else ""
    sig = adv["sigmas"]
    nxt = adv.get("text") or ""
    nxt = f"{nxt[:1].upper()}{nxt[1:]}"
    scale = [s[1] for s in sig[3:6]]
    cross = [s[1] for s in sig[6:]]
    und = [lab for lab, s, _ in sig[3:] if s is None]
    if und:
        eq, n = adv.get("equations"), adv.get("tracks")
        have = (f"{n} track{'s give' if n != 1 else ' gives'} {eq} of 9 equations" if eq is not None and n
                else "too few tracks")
        if len(und) == 9:
            head = f"Scale/cross not yet determined: {have}."
        else:
            names = ", ".join(und) if len(und) <= 3 else f"{len(und)} of the 9 scale/cross terms"
            head = f"Not yet determined: {names} ({have})."
        return f"{head}\n{nxt}"
    return (f"σ so far: scale x {scale[0] * 1e6:.0f}, y {scale[1] * 1e6:.0f}, z {scale[2] * 1e6:.0f} ppm; "
            f"cross ≤ {max(cross) * 1e6:.0f} ppm\n{nxt}")


class TrackPanel(Panel):
    DEFAULT_CSS = """
    TrackPanel #t-phase { height: 1; text-style: bold; padding: 0 1; background: $boost; color: $text; }
    TrackPanel #t-phase.-move { background: $warning-muted; color: $text; }
    TrackPanel #t-phase.-still { background: $primary-muted; color: $text; }
    TrackPanel #t-phase.-bad { background: $error-muted; color: $text; }
    TrackPanel #t-phase.-ok { background: $success-muted; color: $text; }
    TrackPanel #t-plot { height: 1fr; min-height: 6; }
    TrackPanel #t-reports { height: auto; max-height: 4; color: $text; }
    TrackPanel #t-advice { height: auto; max-height: 3; color: $text-muted; }
    """

    def compose(self) -> ComposeResult:
        yield Static("", id="t-head", classes="head")
        yield Static("", id="t-phase")
        yield Static("", classes="instr")
        yield BraillePlot(id="t-plot")
        yield Meter("saturation", id="t-meter")
        yield Static("", id="t-reports")
        yield Static("", id="t-advice")
        yield Static("", classes="msg")

    def update_body(self, st: SessionState) -> None:
        tr = st.track or {}
        k, n = tr.get("k", 0), tr.get("count", 0)
        label = f"Track {k} of {n}" if k <= n else f"Extra track {k - n}"
        self._set("#t-head", f"{label}  ·  attempt {tr.get('attempt', 0)}  ·  accepted {tr.get('accepted', 0)}/{n}")
        ph = self.query_one("#t-phase", Static)
        phase = st.phase if st.step == "tracks" else ""
        cd = st.countdown_s
        ph_text = phase or ("ACCEPTED" if st.status == "done" else ("REJECTED" if st.status == "failed" else ""))
        if st.status == "failed" and "keep" in st.commands:
            ph_text = "MAGNETIC DISTURBANCE: k keep gravity-only · r redo"
        if st.status == "running" and cd is not None:
            ph_text += f"   {cd:4.1f} s"
        ph.set_class(phase == "MOVE NOW", "-move")
        ph.set_class(phase in ("HOLD STILL",), "-still")
        ph.set_class(st.status == "failed", "-bad")
        ph.set_class(st.status == "done", "-ok")
        self._set_w(ph, ph_text)
        _gyro_plot(self.query_one("#t-plot", BraillePlot), st, "rate °/s", rng=st.gyro_range_dps * 1.1)
        rng = max(st.gyro_range_dps, 1.0)
        peak = st.peak_dps if st.step == "tracks" else 0.0
        self.query_one("#t-meter", Meter).set(peak / rng, f"{peak:5.0f} / {rng:.0f} °/s", 0.90, 0.95)
        lines = []
        for r in list(st.track_reports)[-3:]:
            mark = "✓" if r["accepted"] else "✗"
            if r["accepted"]:
                go = ", gravity-only" if r.get("gravity_only") else ""
                lines.append(f"{mark} track {r['track']} #{r['attempt']}: {r['rotation_deg']:.0f}° rotation, "
                             f"peak {r['peak_dps']:.0f} °/s{go}")
            else:
                lines.append(f"{mark} track {r['track']} #{r['attempt']}: {r['reason']}")
        if st.track_reports and st.track_reports[-1].get("note"):  # the last track repeats a pose
            lines.append(f"  {st.track_reports[-1]['note']}")
        self._set("#t-reports", "\n".join(lines))
        self._set("#t-advice", advice_text(st.advice))


class FitPanel(Panel):
    DEFAULT_CSS = """
    FitPanel #f-cols { height: auto; }
    FitPanel #f-params { width: 40; height: auto; }
    FitPanel #f-tracks { width: 1fr; height: auto; }
    """

    def body(self):
        with Horizontal(id="f-cols"):
            yield Static("", id="f-params")
            with Vertical(id="f-tracks"):
                yield Static("", id="f-tr")
                yield MeasurementList(id="f-ms", max_rows=5, show_limits=False)

    def update_body(self, st: SessionState) -> None:
        fit = st.fit
        if not fit:
            self._set("#f-params", "")
            self._set("#f-tr", "")
            if st.step == "fit":
                self.query_one("#f-ms", MeasurementList).set_measurements(st.measurements)
            return
        t = Text(no_wrap=True)
        t.append(f"{'parameter':<9}{'value':>11} ± {'1σ':<8}\n", "bold")
        any_prior = False
        for r in fit["rows"]:
            v, s, u = r["value"], r["sigma"], r["unit"]
            mark = " P" if r.get("prior_set") else ""
            any_prior = any_prior or bool(mark)
            if u == "°/s":
                t.append(f"{r['param']:<9}{v:>+11.4f} ± {s:<7.4f} °/s{mark}\n")
            else:
                t.append(f"{r['param']:<9}{v:>+11.0f} ± {s:<7.0f} ppm{mark}\n")
        if any_prior:
            t.append("P: set by the prior, not the data", "italic")
        self._set("#f-params", t)
        u = Text(no_wrap=True)
        u.append(f"{'track':<7}{'rot°':>5} {'before':>8} {'after':>8}\n", "bold")
        for tr in fit["tracks"]:
            if tr["used"]:
                u.append(f"{tr['name']:<7}{tr['rotation_deg']:>5.0f} {tr['drift_before_dpm']:>8.2f} "
                         f"{tr['drift_after_dpm']:>8.3f}{' g' if tr.get('gravity_only') else ''}\n")
            else:
                u.append(f"{tr['name']:<7} not used\n")
        u.append("  (drift, °/min)\n")
        u.append(f"residual {fit['residual_before_deg']:.2f}° → {fit['residual_after_deg']:.3f}° (rms)\n")
        th = fit.get("thermal")
        if th:  # the bias(T) model from the warm-up, saved in the profile's [gyro.thermal]
            u.append(f"bias(T) {th['t_min_c']:.1f}..{th['t_max_c']:.1f} °C, order {th['order']}\n")
            if th.get("short"):
                u.append(f"  warning: span {th['span_c']:.1f} °C < 10 °C\n", "bold")
        elif fit.get("thermal_note"):
            u.append("bias(T) none from the warm-up\n")
        self._set("#f-tr", u)
        if st.step == "fit":
            self.query_one("#f-ms", MeasurementList).set_measurements(
                [m for m in st.measurements if m.outcome != "info"])


class SavePanel(Panel):
    def body(self):
        yield Static("", id="v-head")
        with VerticalScroll(id="v-scroll"):
            yield Static("", id="v-diff", classes="muted")

    def update_body(self, st: SessionState) -> None:
        sv = st.save or {}
        if not sv:
            return
        prof = sv.get("profile") or f"{sv.get('profiles_dir')}/{sv.get('serial')}/current.toml (not yet saved)"
        head = (f"profile  {prof}\ncapture  {sv.get('capture')}\n"
                f"previous {sv.get('previous') or 'none: the first profile of this unit'}")
        self._set("#v-head", head)
        diff = sv.get("diff") or []
        self._set("#v-diff", ("changes:\n  " + "\n  ".join(diff)) if diff else "")


class EndPanel(Panel):
    DEFAULT_CSS = """
    EndPanel #e-outcome { text-style: bold; height: 1; padding: 0 1; }
    EndPanel #e-outcome.-pass { background: $success-muted; color: $text; }
    EndPanel #e-outcome.-fail { background: $error-muted; color: $text; }
    EndPanel #e-outcome.-aborted { background: $warning-muted; color: $text; }
    """

    def body(self):
        yield Static("", id="e-outcome")
        yield Static("", id="e-detail", classes="muted")

    def update_state(self, st: SessionState) -> None:
        o = st.outcome or ""
        w = self.query_one("#e-outcome", Static)
        for k in ("pass", "fail", "aborted"):
            w.set_class(o == k, f"-{k}")
        self._set_w(w, f"SESSION {o.upper()}" if o else "")
        self._set(".msg", st.message)
        sv = st.save or {}
        lines = []
        if sv.get("profile"):
            lines.append(f"profile  {sv['profile']}")
        lines.append(f"capture  {st.capture_path} (kept)")
        lines.append("Enter or q: quit")
        self._set("#e-detail", "\n".join(lines))


# --- the app -------------------------------------------------------------------------------------


class SessionApp(App):
    """The session UI. ``engine``: a :class:`~benchtool.procedure.Engine` not yet started (the
    app starts its thread when mounted). ``state``: show this one state instead (no engine; for
    screenshots)."""

    TITLE = "benchtool session"
    AUTO_FOCUS = None  # keys go to the app's bindings; the serial input takes focus only when asked
    CSS = """
    Screen { layout: vertical; }
    #top { height: 1; background: $primary-muted; color: $text; padding: 0 1; }
    #banner { height: auto; max-height: 4; display: none; background: $error-muted; color: $text; padding: 0 1; }
    #banner.-shown { display: block; }
    #switcher { height: 1fr; }
    #status { height: 1; color: $text-muted; padding: 0 1; }
    """
    BINDINGS = [
        Binding("space", "start", "Start"),
        Binding("enter", "next", "Continue"),
        Binding("r", "redo", "Redo"),
        Binding("o", "override", "Override"),
        Binding("e", "extra", "Extra track"),
        Binding("k", "keep", "Keep gravity-only"),
        Binding("i", "serial", "Serial"),
        Binding("x", "fail", "End as failed"),
        Binding("q", "quit_session", "Quit"),
        Binding("ctrl+c", "quit_session", "Quit", show=False, priority=True),
        Binding("ctrl+q", "quit_session", "Quit", show=False, priority=True),
    ]

    def __init__(self, engine=None, *, state: SessionState | None = None, simulated: bool = False,
                 speed: float = 1.0, exit_when_finished: bool = False) -> None:
        super().__init__()
        self.engine = engine
        self.simulated = simulated
        self.speed = speed
        self.exit_when_finished = exit_when_finished
        self._latest: SessionState | None = state if state is not None else (engine.latest if engine else None)
        self._posted = False
        self._commands: tuple = ()
        self._quitting = False
        self._end_at: float | None = None  # when the end screen had been drawn (Textual's clock)
        self._input_at = float("-inf")  # when the newest key or click was typed (its event's time)
        self._main = None
        self.ui_updates = 0  # states rendered (the bench counts them)
        if _light_terminal():
            self.theme = "textual-light"

    # --- layout
    def compose(self) -> ComposeResult:
        yield Static("", id="top")
        yield StepsBar(id="steps")
        yield Static("", id="banner")
        with ContentSwitcher(initial="connect", id="switcher"):
            yield ConnectPanel(id="connect")
            yield IdentifyPanel(id="identify")
            yield WarmupPanel(id="warmup")
            yield StaticPanel(id="static")
            yield AttitudePanel(id="attitude")
            yield TrackPanel(id="tracks")
            yield FitPanel(id="fit")
            yield SavePanel(id="save")
            yield EndPanel(id="end")
        yield Static("", id="status")
        yield Footer()

    def _q(self, selector: str, expect=None):
        """Query the main screen (a modal may be on top)."""
        return self._main.query_one(selector, expect) if expect is not None else self._main.query_one(selector)

    def on_mount(self) -> None:
        self._main = self.screen
        if self._latest is not None:
            self.render_state(self._latest)
        if self.engine is not None:
            self.engine.on_state = self.on_engine_state
            if not self.engine.threaded and self.engine._thread is None and not self.engine.finished.is_set():
                self.engine.start()

    # --- engine -> UI (engine thread)
    def on_engine_state(self, st: SessionState) -> None:
        self._latest = st
        if not self._posted:
            self._posted = True
            self.post_message(StateChanged())

    def on_state_changed(self, _: StateChanged) -> None:
        self._posted = False
        st = self._latest
        if st is not None:
            self.render_state(st)

    def render_state(self, st: SessionState) -> None:
        if self._main is None or not self.is_running:
            return
        try:
            self._render(st)
        except NoMatches:  # a state that arrives while the app shuts down: nothing left to draw
            if self.is_running and not self._exit_renders_started():
                raise

    def _exit_renders_started(self) -> bool:
        return bool(getattr(self, "_exit_renderables", None)) or self._quitting or \
            (self._latest is not None and self._latest.finished)

    def _render(self, st: SessionState) -> None:
        self.ui_updates += 1
        dev = st.device or {}
        src = f"simulated {self.speed:g}×" if self.simulated else (st.link.get("label") or "")
        top = f"benchtool session · {dev.get('model', 'ADIS16405')} {st.serial or dev.get('serial') or ''} · {src}"
        top += f" · t {st.sample_time_s:.1f} s"
        self._set("#top", top)
        self._q("#steps", StepsBar).set_steps(st.steps, st.step)
        banner = self._q("#banner", Static)
        problem = st.link_problem
        banner.set_class(bool(problem), "-shown")
        self._set("#banner", problem or "")
        key = st.step if st.step in PANELS else "end"
        sw = self._q("#switcher", ContentSwitcher)
        if sw.current != key:
            sw.current = key
            if isinstance(self.focused, Input) and self.focused.id == "serial":
                self.set_focus(None)
        if key == "identify" and st.status == "input" and self.focused is None and self.engine is not None:
            self.call_after_refresh(self._focus_serial)
        panel = self._q(f"#{key}")
        panel.update_state(st)
        L = st.link
        rate = L.get("rate_hz")
        status = L.get("status", "--")
        if status == "stopped" and st.step in ("save", "end"):
            status = "recording complete"  # the session closed the capture, nothing went wrong
        stat = (f"{status} · {rate:.1f} Hz" if rate and status == "streaming" else status)
        stat += (f" · {L.get('crc_errors', 0)} CRC · {L.get('session_dropped', 0)} dropped · "
                 f"{st.samples} samples · {_short(st.capture_path)}")
        self._set("#status", stat)
        if st.commands != self._commands:
            self._commands = st.commands
            self.refresh_bindings()
        if st.finished and self._end_at is None:
            self._end_at = _event_clock()  # the end screen from here on (drawn at the next refresh)
        if st.finished and (self._quitting or self.exit_when_finished):
            self.exit(st.outcome)

    async def on_event(self, event) -> None:
        if isinstance(event, (events.Key, events.MouseDown, events.Click)):
            self._input_at = max(self._input_at, event.time)  # the time the terminal gave it
        await super().on_event(event)

    def _at_end(self) -> bool:
        """The session is over and the key (or click) being handled was typed once the app had
        rendered its end screen. A key typed before (the Enter that saved, pressed twice; a key the app
        takes only after the session ended: Textual hands a key to the screen and back before its
        binding runs, and a loaded host is slower still) was meant for the screen before: it does
        not dismiss the end screen unseen."""
        return (self._latest is not None and self._latest.finished and self._end_at is not None
                and self._input_at >= self._end_at)

    def _set(self, selector: str, text) -> None:
        Panel._set_w(self._q(selector, Static), text)

    def _focus_serial(self) -> None:
        try:
            self._q("#serial", Input).focus()
        except Exception:
            pass

    # --- keys
    def _cmds(self) -> tuple:
        return self._latest.commands if self._latest is not None else ()

    def check_action(self, action: str, parameters) -> bool | None:
        c = self._cmds()
        fin = self._at_end()
        if action == "start":
            return "start" in c
        if action == "next":
            return "next" in c or "start" in c or fin
        if action == "redo":
            return "redo" in c or "reconnect" in c
        if action in ("override", "extra", "fail", "keep"):
            return action in c
        if action == "serial":
            return "serial" in c
        return True

    def _send(self, name: str, **kw) -> None:
        if self.engine is not None:
            self.engine.command(name, **kw)

    def action_start(self) -> None:
        if "start" in self._cmds():
            self._send("start")

    def action_next(self) -> None:
        c = self._cmds()
        if self._at_end():
            self.exit(self._latest.outcome)
        elif "next" in c:
            self._send("next")
        elif "start" in c:
            self._send("start")

    def action_redo(self) -> None:
        c = self._cmds()
        if "reconnect" in c:
            self._send("reconnect")
        elif "redo" in c:
            self._send("redo")

    def action_override(self) -> None:
        if "override" not in self._cmds():
            return
        st = self._latest

        def done(reason: str | None) -> None:
            if reason:
                self._send("override", reason=reason)

        self.push_screen(ReasonScreen(f"Override the {st.title} step?", ""), done)

    def action_extra(self) -> None:
        if "extra" in self._cmds():
            self._send("extra")

    def action_keep(self) -> None:
        if "keep" in self._cmds():
            self._send("keep")

    async def action_quit(self) -> None:
        """Quit from anywhere (the command palette's Quit too): asks first, like q."""
        self.action_quit_session()

    def action_serial(self) -> None:
        if "serial" in self._cmds():
            inp = self._q("#serial", Input)
            inp.display = True
            inp.focus()

    @on(Input.Submitted, "#serial")
    def _serial_submitted(self, ev: Input.Submitted) -> None:
        v = ev.value.strip()
        if v:
            self._send("serial", value=v)
            ev.input.value = ""
            self.set_focus(None)

    def action_fail(self) -> None:
        if "fail" not in self._cmds():
            return

        def done(yes: bool | None) -> None:
            if yes:
                self._send("fail", reason="ended as failed by the operator")

        self.push_screen(ConfirmScreen("End the session as failed?", self._kept(), yes="end as failed"), done)

    def _kept(self) -> str:
        path = self._latest.capture_path if self._latest is not None else ""
        return f"The capture so far is kept ({path}) and the outcome recorded in it."

    def action_quit_session(self) -> None:
        st = self._latest
        if st is not None and st.finished and not self._at_end():
            return  # typed before the end screen was drawn (see _at_end)
        if st is None or st.finished or self.engine is None:
            self.exit(st.outcome if st is not None else None)
            return
        if isinstance(self.screen, ConfirmScreen):
            return

        def done(yes: bool | None) -> None:
            if yes:
                self._quitting = True
                self._send("abort", reason="quit by the operator")

        self.push_screen(ConfirmScreen("Abort the session?", self._kept() + " Its outcome: aborted.",
                                       yes="abort the session"), done)

