"""The base of every step: status, measurements, operator commands, events and the finish.
"""

from __future__ import annotations

import math

from ..measure import FAIL, PASS, MeasurementSet, worst
from ..state import DONE, FAILED, INTERRUPTED, PENDING, RUNNING, STEP_TITLES


class Step:
    key = ""
    kind = ""
    overridable = False
    interruptible = True
    max_auto_redos = 0
    from_edge = False  # sample-exact: starts at the sample where the previous step ended (Engine._goto)
    holds_hand = False  # sample-exact: the simulated hand waits for this step's decisions (Engine.hand_hold)

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        cls.kind = cls.__dict__.get("kind", cls.key)  # the events' step kind: the key unless the class says

    def __init__(self, engine) -> None:
        self.e = engine
        self.p = engine.p
        self.status = PENDING
        self.outcome: str | None = None
        self.overridden: str | None = None
        self.ms = MeasurementSet()
        self.message = ""
        self.instruction = ""
        self.phase = ""
        self.countdown_s: float | None = None
        self.progress: float | None = None
        self.attempt = 0
        self.auto_redos = 0
        self._open: str | None = None
        self._fail_end: dict | None = None

    @property
    def title(self) -> str:
        return STEP_TITLES[self.key]

    def edge_sample(self) -> int:
        """Where a step that takes no samples of its own (the fit, the save) starts and ends: when
        the session is sample-exact (:attr:`Engine.sample_exact`) the sample where the previous step
        ended (:attr:`Engine.edge`), not the end of the batch being processed; else the sample of
        the operator's command."""
        e = self.e
        return int(e.edge) if e.sample_exact and e.edge is not None and e.edge <= e.n else int(e.n)

    def hold_past(self, i0: int, duration_s: float) -> None:
        """(sample-exact, simulated hand) The sensor waits just past ``duration_s`` of samples from
        sample ``i0``, this step's end (:meth:`Engine.hand_hold`): from the nominal rate, with room
        for the clocks' tolerance."""
        e = self.e
        rate = float(e.info.nominal_rate_hz) if e.info is not None else e.fs
        e.hand_hold(i0 + int(math.ceil(duration_s * rate * 1.01)) + 8)

    def keys(self, text: str) -> str:
        """An operator's key hint, left out in --auto (nobody to press it)."""
        return "" if self.e.auto else text

    def outcome_label(self) -> str | None:
        return "overridden" if self.overridden else self.outcome

    def bar_status(self) -> str:
        """The status the steps bar shows."""
        return self.status

    # plots
    def plot_since_s(self) -> float | None:
        return None

    def plot_window_s(self) -> float:
        return 10.0

    def details(self) -> dict:
        return {}

    # transitions
    def begin(self) -> None:
        raise NotImplementedError

    def on_data(self, i0: int, i1: int) -> None:
        pass

    def on_tick(self) -> None:
        pass

    def can_next(self) -> bool:
        return self.status == DONE

    def commands(self) -> list:
        c = []
        if self.status in (FAILED, INTERRUPTED):
            c.append("redo")
        if self.overridable and self.status == FAILED:
            c.append("override")
        if self.status == FAILED:
            c.append("fail")
        return c

    def command(self, name: str, kw: dict) -> bool:
        if name == "redo" and self.status in (FAILED, INTERRUPTED):
            self.e.event("input", action="redo", step=self.key)
            self.redo()
            return True
        if name == "override" and "override" in self.commands():
            reason = str(kw.get("reason") or "").strip()
            if not reason:
                self.message = "An override needs a reason (it goes into the record)."
                return True
            self.override(reason)
            return True
        return False

    def redo(self) -> None:
        """The step again: a failed attempt's redo starts where it ended when the session is
        sample-exact (the stream waits there: no later sample would come), an interrupted one's
        with the data that come next (a reconnect's new stream)."""
        failed = self.status == FAILED
        self.close_open_event("redo", "redo")
        self.restart()
        if failed:
            self.e.from_edge(self)

    def restart(self) -> None:
        """A new attempt of the step (:meth:`redo`)."""
        self.begin()

    def override(self, reason: str) -> None:
        self.overridden = reason
        self.e.record_override(self, reason)
        self.close_open_event("pass", reason="overridden by the operator", override=reason)
        self.status = DONE
        self.message = f"Overridden: {reason}"
        self.e.log_step(self, "overridden", self.message)
        self.e.step_done(self)

    def interrupt(self, reason: str) -> None:
        if self.status == RUNNING and self.interruptible:
            self.close_open_event("redo", reason)
            self.status = INTERRUPTED
            self.phase = ""
            self.countdown_s = None
            self.message = f"Interrupted: {reason}. The step will be redone."

    def auto_failed(self, message: str) -> bool:
        """In --auto, called when the step failed: retry (True) or give up (False)."""
        if self.auto_redos < self.max_auto_redos:
            self.auto_redos += 1
            self.e.warn(f"{self.title}: {message}; retrying ({self.auto_redos}/{self.max_auto_redos})")
            self.redo()
            return True
        return False

    # events
    def open_event(self, name: str, sample: int, **kw) -> None:
        self.close_open_event("redo", "restarted")
        self.e.event("step_start", step=name, kind=self.kind, sample=int(sample), **kw)
        self._open = name

    def close_open_event(self, outcome: str, reason: str | None = None, sample: int | None = None, **kw) -> None:
        """Write the open step's ``step_end``. A failed attempt's end (its sample, reason and
        measurements) is kept until the operator decides: ``redo`` (the attempt is superseded),
        ``pass`` (overridden) or ``fail`` (the session ends there)."""
        if self._open is None:
            return
        pend = self._fail_end or {}
        self._fail_end = None
        if sample is None:
            sample = pend.get("sample")
        fields = {"step": self._open, "kind": self.kind, "sample": int(self.e.n if sample is None else sample),
                  "outcome": outcome}
        if pend.get("reason") and outcome != "pass":
            fields["reason"] = pend["reason"]
            if reason and reason != pend["reason"]:
                fields["then"] = reason
        elif reason:
            fields["reason"] = reason
        if pend:
            fields["result"] = "fail"
        elif len(self.ms):
            fields["result"] = worst(self.ms)
        if len(self.ms):
            fields["measurements"] = [m.to_dict() for m in self.ms]
        for k, v in pend.items():
            if k not in ("sample", "reason"):
                fields.setdefault(k, v)
        fields.update(kw)
        self._open = None
        self.e.event("step_end", **fields)

    def _mark_end(self, sample: int | None) -> None:
        """Where the step (or attempt) ended: the next step, or a redo, starts there (sample-exact)."""
        if sample is not None or self.from_edge:
            self.e.edge = int(self.e.n if sample is None else sample)

    def finish_ok(self, message: str, sample: int | None = None, **kw) -> None:
        self._mark_end(sample)
        self.outcome = worst(self.ms) if len(self.ms) else PASS
        self.status = DONE
        self.phase = ""
        self.countdown_s = None
        self.message = message
        self.close_open_event("pass", sample=sample, **kw)
        self.e.log_step(self, self.outcome, message)
        self.e.step_done(self)

    def finish_fail(self, message: str, sample: int | None = None, close: bool = True, **kw) -> None:
        self._mark_end(sample)
        self.outcome = FAIL
        self.status = FAILED
        self.phase = ""
        self.countdown_s = None
        self.message = message
        if close and self._open is not None:  # closed when the operator decides (see close_open_event)
            self._fail_end = {"sample": self.e.n if sample is None else int(sample), "reason": message, **kw}
        self.e.log_step(self, FAIL, message)
        self.e.step_failed(self, message)
