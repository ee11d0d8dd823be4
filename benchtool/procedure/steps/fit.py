"""Step 7, Fit: the calibration fit in a worker thread (and the warm-up's thermal model).
"""

from __future__ import annotations

import threading

from ... import BenchtoolError
from .. import analysis as an
from ..measure import first_failure
from ..state import DONE, FAILED, RUNNING
from .base import Step


def _thermal_fit(batch, steps):
    """The warm-up's thermal model (gyro, accel, notes) for the session's profile, fitted in the
    fit's worker (as replay fits it); never a reason to fail the fit."""
    from ... import thermal

    try:
        return thermal.fit_own(batch, steps)
    except Exception as x:  # noqa: BLE001 - a bug in the thermal fit must not lose the calibration
        return None, None, [f"no thermal model from the warm-up: {type(x).__name__}: {x}"]


class FitStep(Step):
    key = "fit"
    overridable = True
    holds_hand = True  # (sample-exact) an extra track the fit asks for starts where the last one ended

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.result = None
        self.details_table: dict | None = None
        self._job = 0
        self._edge: int | None = None

    def begin(self) -> None:
        e = self.e
        self.attempt += 1
        self.ms.clear()
        self.result = None
        self.details_table = None
        self.status = RUNNING
        self.phase = "FITTING"
        self.instruction = "The sensor may rest; the fit runs in a worker."
        self.message = f"Fitting {len(e.accepted_tracks)} tracks ({self.p.fit.method})…"
        self._edge = self.edge_sample()
        self.open_event("fit", self._edge, attempt=self.attempt)
        steps = [s for s in (e.warmup_step, e.static_step, e.attitude_step) if s] + list(e.accepted_tracks)
        last = max(int(s["end"]) for s in steps) if steps else e.n
        batch, drops = e.batch_held(0, last)  # without the head of a long static step (released)
        if drops:
            from ...replay import _remap

            steps = [dict(s, **{k: _remap(s[k], drops) for k in ("start", "end", "start_sample", "end_sample")
                                if k in s}) for s in steps]
        self._job += 1
        job = self._job
        kw = dict(method=self.p.fit.method, target_temp_c=self.p.warmup.target_temp_c,
                  min_tracks=self.p.fit.min_tracks, prior=self.p.fit.prior)
        e.emit(force=True)

        extra_left = e.step("tracks").extra_left()

        def work() -> None:
            try:
                short = an.fit_shortfall(batch, steps, target_temp_c=kw["target_temp_c"], min_tracks=kw["min_tracks"],
                                         extra_left=extra_left, auto=e.auto)
                if short is not None:
                    raise BenchtoolError(short)
                res, err = an.analyse_session(batch, steps, **kw), None
                res.thermal = _thermal_fit(batch, steps)
            except BenchtoolError as x:
                res, err = None, str(x)
            except Exception as x:  # a bug in the fit: report it, keep the session
                res, err = None, f"fit failed: {type(x).__name__}: {x}"
            e.post(lambda: self._done(job, res, err))

        if e.threaded:
            threading.Thread(target=work, name="fit-worker", daemon=True).start()
        else:
            work()

    def _done(self, job: int, res, err) -> None:
        if job != self._job or self.status != RUNNING:
            return
        e = self.e
        if err is not None:
            short = an.readable_fit_error(err)
            if short != err:
                e.event("warning", message=f"fit: {err}", step="fit")
            self.instruction = "The accepted tracks are kept: an extra track adds to them."
            self.finish_fail(short, sample=self._end_sample())
            return
        self.result = res
        e.analysis = res
        fr = res.fit
        for m in an.fit_measurements(fr, self.p):
            self.ms.add(m)
        self.details_table = an.fit_table(fr)
        self.instruction = ("Bias, scale and cross-coupling ± 1σ; each track's drift before and after the "
                            "calibration.")
        self.details_table["warnings"] = list(getattr(res, "warnings", []) or [])
        from ... import thermal

        th = getattr(res, "thermal", None)
        self.details_table["thermal"] = thermal.summary(th[0]) if th else None
        if th and th[2] and th[0] is None:
            self.details_table["thermal_note"] = th[2][0]
        e.update_meta(result={k: v for k, v in self.details_table.items() if k != "notes"})
        bad = first_failure(self.ms)
        pa = self.details_table.get("prior_advice")
        extra = e.step("tracks").extra_left()
        if bad is not None:
            lim = f" (limit {bad.limit_text()})" if bad.limit_text() else ""
            msg = f"{bad.label}: {bad.value_text()}{lim}"
            if pa:
                msg += f"; {pa}" + (self.keys(" (e: extra track)") if extra else "")
            self.finish_fail(msg + ".", sample=self._end_sample())
        else:
            msg = (f"Fit {fr.method}: residual {fr.residual_before_deg:.2f}° → {fr.residual_after_deg:.3f}° "
                   f"({fr.tracks_used} tracks).")
            if pa:
                msg += f" {pa[:1].upper()}{pa[1:]}" + (self.keys(" (e: extra track)") if extra else "") + "."
            self.finish_ok(msg + self.keys(" Enter: save."), sample=self._end_sample())

    def _end_sample(self) -> int | None:
        """(sample-exact) The fit's end in the record: its start (it takes no samples; the worker's
        wall time is not sample time). Else None: the sample of the result's arrival."""
        return self._edge if self.e.sample_exact and self._edge is not None else None

    def commands(self) -> list:
        c = []
        tracks = self.e.step("tracks")
        if self.status == DONE and tracks.extra_left() and (self.details_table or {}).get("prior_set"):
            c.append("extra")
        if self.status == FAILED:
            if tracks.extra_left():
                c.append("extra")
            if self.result is not None:
                c.append("override")
            c += ["redo", "fail"]
        return c

    def command(self, name: str, kw: dict) -> bool:
        if name == "extra" and self.status in (FAILED, DONE) and "extra" in self.commands():
            self.e.event("input", action="extra", step="fit")
            self.close_open_event("redo", "an extra track first")
            self.e.step("tracks").want_extra = True
            self.e.goto("tracks")
            return True
        return super().command(name, kw)

    def auto_failed(self, message: str) -> bool:
        tracks = self.e.step("tracks")
        if tracks.extra_left():
            self.e.warn(f"fit failed ({message}); adding an extra track")
            self.close_open_event("redo", "an extra track first")
            tracks.want_extra = True
            self.e.goto("tracks")
            return True
        return False
