"""Step 6, Tracks: the hand-moved tracks, each judged (saturation, rotation, rests, field).
"""

from __future__ import annotations

import numpy as np

from .. import analysis as an
from ..measure import Limit, Measurement
from ..state import DONE, FAILED, INTERRUPTED, PENDING, READY, RUNNING
from .base import Step
from .monitor import StillMonitor


class TracksStep(Step):
    holds_hand = True
    key = "tracks"
    kind = "track"

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.k = 0
        self.extra_used = 0
        self.reports: list = []
        self.advice: dict | None = None
        self.win: dict | None = None
        self.peak = 0.0
        self.want_extra = False
        self.total_attempts = 0
        self._mag_pending = None
        self.poses: list = []  # the accepted tracks' end rests: [(where, mean specific force g)]

    @property
    def count(self) -> int:
        return self.p.tracks.count

    def extra_left(self) -> int:
        return max(0, self.p.tracks.extra_max - self.extra_used)

    def n_accepted(self) -> int:
        return len(self.e.accepted_tracks)

    def details(self) -> dict:
        # the attempt on screen: the one under way or just judged; while ready, the one to come
        shown = self.attempt + 1 if self.status in (READY, PENDING) else max(1, self.attempt)
        d = {"k": self.k, "count": self.count, "attempt": shown, "accepted": self.n_accepted(),
             "extra": self.k > self.count, "extra_left": self.extra_left(), "phase": self.phase,
             "total": max(self.count, self.k)}
        return {"track": d if self.status != PENDING else None, "track_reports": tuple(self.reports),
                "advice": self.advice, "peak_dps": self.peak}

    def plot_since_s(self) -> float | None:
        w = self.win
        if self.status == RUNNING and w is not None and w.get("t0_us") is not None:
            return self.e.rel_s(w["t0_us"]) - 0.5
        return None

    def plot_window_s(self) -> float:
        return self.p.tracks.duration_s + 1.0

    # --- transitions
    def begin(self) -> None:
        if self.k == 0:
            self.k = 1
        elif self.want_extra:
            self.want_extra = False
            self.extra_used += 1
            self.k += 1
        self.attempt = 0
        self._ready()

    def _ready(self) -> None:
        tp = self.p.tracks
        self.status = READY
        self.phase = "READY"
        self.countdown_s = None
        self.progress = None
        self.ms.clear()
        motion = tp.duration_s - 2 * tp.rest_s
        label = f"Track {self.k} of {self.count}" if self.k <= self.count else f"Extra track {self.k - self.count}"
        start = "" if self.e.auto else " Space: start."
        self.instruction = (f"{label}: hold still {tp.rest_s:g} s, move for {motion:g} s (large turns about "
                            f"all axes, under ±{self.e.gyro_range_dps:g} °/s), hold still {tp.rest_s:g} s.{start}")
        self.message = ""
        if self.e.auto:
            self.e.later(self.start_attempt)

    def commands(self) -> list:
        s = self.status
        if s == READY:
            return ["start"]
        if s == DONE:
            c = []
            if self.n_accepted() < self.count:
                c += ["start", "next"]
            elif self.extra_left():
                c.append("extra")
            return c
        if s == FAILED:
            return (["keep"] if self._mag_pending else []) + ["redo", "fail"]
        if s == INTERRUPTED:
            return ["redo"]
        return []

    def bar_status(self) -> str:
        """The steps bar: the tracks are done only when enough are accepted."""
        if self.status == DONE and self.n_accepted() < self.count:
            return RUNNING
        return self.status

    def can_next(self) -> bool:
        return self.status == DONE and self.n_accepted() >= self.count

    def command(self, name: str, kw: dict) -> bool:
        e = self.e
        if name == "start" and self.status == READY:
            e.event("input", action="start", step=f"track{self.k}")
            self.start_attempt()
            return True
        if name in ("next", "start") and self.status == DONE and self.n_accepted() < self.count:
            e.event("input", action=name, step=f"track{self.k}")
            self.k += 1
            self.attempt = 0
            self._ready()
            if name == "start":
                self.start_attempt()
            return True
        if name == "keep" and self.status == FAILED and self._mag_pending:
            self._keep()
            return True
        if name == "redo" and self.status in (FAILED, INTERRUPTED):
            e.event("input", action="redo", step=f"track{self.k}")
            self._mag_pending = None
            self.close_open_event("redo", "redo")
            self._ready()
            return True
        if name == "extra" and self.status == DONE and self.n_accepted() >= self.count and self.extra_left():
            e.event("input", action="extra", step=f"track{self.k + 1}")
            self.extra_used += 1
            self.k += 1
            self.attempt = 0
            self._ready()
            return True
        return super().command(name, kw)

    def redo(self) -> None:
        self._mag_pending = None
        self.close_open_event("redo", "redo")
        self._ready()

    def auto_failed(self, message: str) -> bool:
        if self.attempt < self.p.tracks.max_attempts:
            self.e.warn(f"track {self.k} rejected ({message}); redoing it ({self.attempt}/{self.p.tracks.max_attempts})",
                        record=False)
            self.close_open_event("redo", "redone (--auto)")
            self._ready()
            return True
        return False

    def interrupt(self, reason: str) -> None:
        if self.status == RUNNING:
            self.close_open_event("redo", reason)
            self.status = INTERRUPTED
            self.phase = ""
            self.countdown_s = None
            self.message = f"Track {self.k} interrupted: {reason}. It will be redone."

    def start_attempt(self) -> None:
        e = self.e
        tp = self.p.tracks
        if self.status != READY:
            return
        self.attempt += 1
        self.total_attempts += 1
        self._mag_pending = None
        self.peak = 0.0
        self.ms.clear()
        name = f"track{self.k}"
        motion_s = tp.duration_s - 2 * tp.rest_s
        w = {"name": name, "t0_us": None, "motion_at_us": None, "hand": None}
        if e.hand is not None:
            rec = e.hand.perform(rest_s=tp.rest_s, motion_s=motion_s)
            s = e.sensor_to_index(rec["start"])
            if s is not None:
                w.update(mode="index", start=max(s, e.n), hand=rec["kind"], motion_start=e.sensor_to_index(rec["motion_start"]),
                         motion_end=e.sensor_to_index(rec["motion_end"]), end=e.sensor_to_index(rec["end"]))
            else:
                w.update(mode="time", start=e.n, hand=rec["kind"])
        else:
            w.update(mode="time", start=e.n, wait_motion=e.auto)
            if e.auto:
                ref = e.static_mean_dps if e.static_mean_dps is not None else None
                w["mon"] = StillMonitor(self.p.rest, e.fs, ref)
        self.win = w
        self.status = RUNNING
        self.phase = "HOLD STILL"
        self.countdown_s = tp.duration_s
        self.progress = 0.0
        self.message = ""
        extra = {"hand": w["hand"]} if w["hand"] else {}
        self.open_event(name, w["start"], attempt=self.attempt, track=self.k, **extra)

    def on_data(self, i0: int, i1: int) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        w = self.win
        tp = self.p.tracks
        a = max(i0, w["start"])
        if a >= i1:
            self.phase = "HOLD STILL"
            return
        b = e.batch(a, i1)
        if w["t0_us"] is None:
            w["t0_us"] = int(b.t_us[0])
        g = np.abs(b.gyro_dps)
        if len(g):
            self.peak = max(self.peak, float(g.max()))
            # saturation: rejected at once (the rest of the motion cannot save the track)
            rng = float(e.gyro_range_dps)
            sat = Limit(high=rng * (1 - tp.saturation_margin), marginal_high=rng * (1 - tp.saturation_marginal))
            gmax = g.max(axis=1)
            over = np.flatnonzero(gmax > sat.high)
            if over.size and (w["mode"] != "index" or a + int(over[0]) < w["end"]):
                j = int(np.argmax(gmax))
                self._saturated(a + int(over[0]), a + j, float(gmax[j]), sat)
                return
        fs = e.fs
        if w["mode"] == "index":
            pos = (e.n - w["start"]) / fs
            t_rel = pos
            end_rel = (w["end"] - w["start"]) / fs
            if e.n >= w["end"]:
                self._evaluate(w["end"])
                return
        else:
            t_rel = (e.t_last_us - w["t0_us"]) * 1e-6
            end_rel = tp.duration_s
            if w.get("wait_motion"):
                if w["motion_at_us"] is None:
                    after = b[int(np.searchsorted(b.t_us, w["t0_us"] + tp.rest_s * 1e6)):]
                    if len(after) and w["mon"].feed(after) is not None:
                        w["motion_at_us"] = int(after.t_us[-1])
                    elif t_rel > tp.rest_s + tp.motion_timeout_s:
                        self.finish_fail(f"no motion within {tp.motion_timeout_s:g} s: move the sensor when told "
                                         "(track timed out)")
                        return
                if w["motion_at_us"] is None:
                    self.phase = "MOVE NOW" if t_rel >= tp.rest_s else "HOLD STILL"
                    self.countdown_s = None
                    self.message = "Waiting for motion…" if t_rel >= tp.rest_s else ""
                    return
                end_rel = (w["motion_at_us"] - w["t0_us"]) * 1e-6 + tp.duration_s - tp.rest_s
            if t_rel >= end_rel:
                end_idx = e.index_at_time(w["t0_us"] + end_rel * 1e6, w["start"])
                self._evaluate(end_idx)
                return
        self.countdown_s = max(0.0, end_rel - t_rel)
        self.progress = min(1.0, t_rel / end_rel) if end_rel > 0 else 1.0
        if t_rel < tp.rest_s:
            self._phase("HOLD STILL", "hold the sensor still in its start position.")
        elif t_rel < end_rel - tp.rest_s:
            self._phase("MOVE NOW", f"turn the sensor by large angles about all three axes, below "
                                    f"±{e.gyro_range_dps:g} °/s.")
        else:
            self._phase("HOLD STILL", "hold it still in its new position until the countdown ends.")

    def _saturated(self, i_over: int, i_peak: int, peak: float, sat: Limit) -> None:
        """Reject the attempt now: the rate went beyond the range's margin at sample ``i_over``
        (the peak seen so far: ``i_peak``)."""
        e = self.e
        w = self.win
        rng = float(e.gyro_range_dps)
        self.ms.add(Measurement.judge("peak_rate_dps", peak, "°/s", sat, label="peak rate", fmt=".1f",
                                      note=f"saturation: the gyro reaches its ±{rng:g} °/s range"))
        t_over = e.t_us_at(i_over)
        late_s = (e.t_last_us - t_over) * 1e-6 if t_over is not None and e.t_last_us is not None else 0.0
        fields = {"peak_dps": peak, "peak_sample": int(i_peak), "over_sample": int(i_over), "track": self.k,
                  "attempt": self.attempt, "rejected_after_s": round(late_s, 4)}
        if w.get("hand"):
            fields["hand"] = w["hand"]
        self.progress = None
        self.countdown_s = None
        # the record's sample: where the rate crossed the limit (sample time), not the end of the
        # batch that carried it (``rejected_after_s`` says how much later the rejection came)
        self._reject(an.saturation_reason(peak, rng, sat.describe("°/s")), i_over, float("nan"), peak, fields)

    def _phase(self, phase: str, what: str) -> None:
        if phase != self.phase or not self.instruction.endswith(what):
            self.phase = phase
            label = f"Track {self.k} of {self.count}" if self.k <= self.count else f"Extra track {self.k - self.count}"
            self.instruction = f"{label}, {phase.lower()}: {what}"

    def _evaluate(self, end_idx: int) -> None:
        e = self.e
        w = self.win
        name = w["name"]
        st = e.fit_static()
        track = an.step_dict(name, "track", w["start"], end_idx)
        self.phase = "CHECKING"
        if st is None:
            chk = an.TrackCheck(False, "no static capture to compare with", [], float("nan"), self.peak)
        else:
            b = e.batch(st["start"], end_idx)
            chk = an.check_track(b, st["start"], st, track, procedure=self.p, gyro_range_dps=e.gyro_range_dps,
                                 initial=e.initial_attitude, dropped=e.dropped_between(w["start"], end_idx),
                                 poses=self.earlier_poses())
        for m in chk.measurements:
            self.ms.add(m)
        self.progress = 1.0
        self.countdown_s = 0.0
        fields = {"rotation_deg": chk.rotation_deg, "peak_dps": chk.peak_dps, "track": self.k,
                  "attempt": self.attempt}
        if w.get("hand"):
            fields["hand"] = w["hand"]
        if chk.notes:
            fields["notes"] = list(chk.notes)
        if not chk.accepted:
            self._reject(chk.reason, end_idx, chk.rotation_deg, chk.peak_dps, fields)
            return
        magnetic, cost = self._magnetic(track, chk)
        if magnetic is None:
            self._accept(track, chk, end_idx, fields)
            return
        fields.update(magnetic=magnetic, cost=cost)
        if e.auto:  # nobody to move the magnet away: keep the track as gravity-only, say what it costs
            e.warn(f"track {self.k}: magnetic disturbance ({magnetic}); kept gravity-only: {cost}")
            self._accept(track, chk, end_idx, dict(fields, gravity_only=True, kept_by="auto"),
                         note=" Kept gravity-only.")
            return
        self._mag_pending = (track, chk, end_idx, dict(fields))
        self.reports.append({"name": name, "track": self.k, "attempt": self.attempt, "accepted": False,
                             "reason": f"magnetic disturbance: {magnetic}", "rotation_deg": chk.rotation_deg,
                             "peak_dps": chk.peak_dps, "hand": w.get("hand")})
        self.phase = "MAGNETIC DISTURBANCE"
        self.instruction = ("A magnet or iron near the bench? The field at this track's rests changed. "
                            "k: keep it gravity-only, r: redo it (move the magnet away first).")
        self.finish_fail(f"Track {self.k}: magnetic disturbance ({magnetic}). Gravity-only costs {cost}.",
                         sample=end_idx, **fields)
        self.phase = "MAGNETIC DISTURBANCE"

    def earlier_poses(self) -> list:
        """The session's rests so far as [(where, mean specific force g)], newest first: the accepted
        tracks' ends, then the static capture's (the attitude step's and track 1's start: one pose)."""
        sf = getattr(self.e, "static_field", None)
        static = [("the static capture was", np.asarray(sf[1], float))] if sf is not None else []
        return list(reversed(self.poses)) + static

    def _magnetic(self, track: dict, chk) -> tuple[str | None, str]:
        """A magnetic disturbance at the track's rests, and what keeping it gravity-only costs.
        Judged as the fit will: with the static capture, the attitude and every accepted track
        (the magnetometer self-calibrates on them). A single track's rests cannot be told from the
        magnetometer's own hard and soft iron (the field's magnitude changes with the attitude by
        as much), so track 1 alone counts only beyond the procedure's b_change_rel/dip limits."""
        e = self.e
        if chk.magnetic:
            why = chk.magnetic
        else:
            why = None
        fd = None
        try:
            st = e.fit_static()
            steps = [st] + ([e.attitude_step] if e.attitude_step else []) + list(e.accepted_tracks) + [track]
            last = max(int(s["end"]) for s in steps)
            _, fd = an.fit_data(e.batch(st["start"], last), steps, self.p.warmup.target_temp_c, st["start"])
            td = next(t for t in fd.tracks if t.name == track["step"])
            if why is None and td.gravity_only and td.magnetic and self.n_accepted() >= 1:
                why = td.magnetic
        except Exception:  # noqa: BLE001  (the track's own check has spoken; this is a refinement)
            fd = None
        if why is None:
            return None, ""
        cost = an.magnetic_cost(fd, track["step"]) if fd is not None else \
            "2 equations instead of 3 (its turn about the vertical is not measured)"
        return why, cost

    def _reject(self, reason: str, sample: int, rotation_deg: float, peak_dps: float, fields: dict) -> None:
        w = self.win
        self.reports.append({"name": w["name"], "track": self.k, "attempt": self.attempt, "accepted": False,
                             "reason": reason, "rotation_deg": rotation_deg, "peak_dps": peak_dps,
                             "hand": w.get("hand")})
        self.instruction = "The sensor may rest where it is; the redo starts from there."
        self.finish_fail(f"Track {self.k} rejected: {reason}." + self.keys(" r: redo the track."),
                         sample=sample, **fields)

    def _accept(self, track: dict, chk, end_idx: int, fields: dict, note: str = "") -> None:
        e = self.e
        self.reports.append({"name": track["step"], "track": self.k, "attempt": self.attempt, "accepted": True,
                             "reason": "", "rotation_deg": chk.rotation_deg, "peak_dps": chk.peak_dps,
                             "hand": self.win.get("hand"), "gravity_only": bool(fields.get("gravity_only")),
                             "note": chk.pose_note})
        if fields.get("gravity_only"):  # the choice goes with the track to the fit (as in its step_end)
            track.update(gravity_only=True, kept_by=fields.get("kept_by"))
        e.accepted_tracks.append(track)
        if chk.end_accel_g is not None:
            self.poses.append((f"track {self.k} ended", chk.end_accel_g))
        self._advise()
        n = self.n_accepted()
        adv = f" {self.advice['text'][0].upper()}{self.advice['text'][1:]}." if self.advice else ""
        head = f"Track {self.k} accepted: {chk.rotation_deg:.0f}° rotation, peak {chk.peak_dps:.0f} °/s.{note}"
        if n >= self.count:
            more = self.keys(f" e: an extra track ({self.extra_left()} allowed).") if self.extra_left() else ""
            msg = f"{head} {n} tracks{self.keys(': Enter to fit')}.{more}{adv}"
            self.instruction = "The tracks are done; the sensor may rest."
        else:
            msg = f"{head} {self.keys(f'Enter: track {self.k + 1}.')}{adv}"
            self.instruction = f"Leave the sensor as it is: track {self.k + 1} starts from this attitude."
        self.finish_ok(msg, sample=end_idx, **fields)
        if e.auto and n < self.count:
            self.k += 1
            self.attempt = 0
            e.later(self._ready)

    def _keep(self) -> None:
        """The operator keeps a magnetically disturbed track as gravity-only."""
        track, chk, end_idx, fields = self._mag_pending
        self._mag_pending = None
        self._fail_end = None  # not a failure after all
        if self.reports and not self.reports[-1]["accepted"]:
            self.reports.pop()
        self.e.event("input", action="keep_gravity_only", step=track["step"])
        self._accept(track, chk, end_idx, dict(fields, gravity_only=True, kept_by="operator"),
                     note=" Kept gravity-only.")

    def _advise(self) -> None:
        e = self.e
        st = e.fit_static()
        steps = [st] + ([e.attitude_step] if e.attitude_step else []) + list(e.accepted_tracks)
        try:
            last = max(int(s["end"]) for s in steps)
            b = e.batch(st["start"], last)
            _, fd = an.fit_data(b, steps, self.p.warmup.target_temp_c, st["start"])
            adv = an.advise(fd)
            self.advice = adv.to_dict()
            used = fd.used_tracks
            self.advice["equations"] = int(sum(2 if t.gravity_only else 3 for t in used))
            self.advice["tracks"] = len(used)
            self.advice["gravity_only"] = [t.name for t in used if t.gravity_only]
        except Exception as err:  # the advice is a help, never a reason to stop the session
            self.advice = {"sigmas": [], "undetermined": 12, "next_axis": None,
                           "text": f"no advice ({type(err).__name__}: {err})", "source": "none"}
