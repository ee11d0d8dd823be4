"""Steps 4 and 5, the still steps' common part: a still capture with motion detection.
"""

from __future__ import annotations

import numpy as np

from ..state import RUNNING
from .base import Step
from .monitor import StillMonitor


class StillStep(Step):
    """A still capture of ``duration_s`` with motion detection: motion restarts it (after the
    sensor is still again); after ``max_restarts`` restarts it fails."""

    overridable = True
    max_auto_redos = 1
    from_edge = True
    holds_hand = True

    def duration_s(self) -> float:
        """The capture's length: the ``duration_s`` of the procedure's section of this step."""
        return getattr(self.p, self.key).duration_s

    def begin(self) -> None:
        self.attempt += 1
        self.restarts = 0
        self._start()

    def _start(self) -> None:
        e = self.e
        self.ms.clear()
        self.status = RUNNING
        self.i_start: int | None = None
        self.t0_us = None
        self.waiting_still = False
        self._motion_reason = ""
        self.mon = StillMonitor(self.p.rest, e.fs, None)
        self.phase = "DO NOT TOUCH"
        self.countdown_s = self.duration_s()
        self.progress = 0.0

    def restart(self) -> None:
        self.restarts = 0
        self._start()

    def plot_since_s(self) -> float | None:
        if self.t0_us is None:
            return None
        return max(self.e.rel_s(self.t0_us) - 1.0, self.e.sample_time_s - 30.0)

    def plot_window_s(self) -> float:
        return self.duration_s() + 1.0

    def on_data(self, i0: int, i1: int) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        if self.waiting_still:
            self.mon.feed(e.batch(i0, i1), stop=False)
            need = self.p.rest.still_again_s
            run = self.mon.still_run_s
            self.progress = min(1.0, run / need)
            if run >= need:
                self.e.warn(f"{self.title}: still again for {run:.1f} s; restarting the capture "
                            f"({self.restarts}/{self.max_restarts_n()})", record=True)
                waited = self.mon
                self._start()
                self.mon.seed(waited)  # the resting reference: the still stretch just seen
                self.message = "Restarted after motion: still again. Do not touch the sensor."
            else:
                why = self.mon.last_reason if run == 0 else None
                self.message = (f"Motion detected ({self._motion_reason}). The capture restarts after "
                                f"{need:g} s still: still for {run:.1f} s" + (f" ({why})" if why else "") + ".")
            return
        if self.i_start is None:
            self.i_start = i0
            self.t0_us = e.t_us_at(i0)
            self.open_event(self.key, i0, attempt=self.attempt, restart=self.restarts)
            # the step after begins at a defined sample (a track: the hand starts there)
            self.hold_past(i0, self.duration_s())
        a = max(i0, self.i_start)
        b = e.batch(a, i1)
        t_end = self.t0_us + self.duration_s() * 1e6
        k = int(np.searchsorted(b.t_us, t_end))
        reason = self.mon.feed(b[:k])
        if reason is not None:
            self._motion(reason)
            return
        problem = self._live_check(b[:k])
        if problem is not None:
            self.close_open_event("redo", problem)
            self.finish_fail(problem + self.keys(" r: redo the step, o: override (with a reason)."), close=False)
            return
        self._live(b[:k])
        el = (min(e.t_last_us, t_end) - self.t0_us) * 1e-6
        self.countdown_s = max(0.0, self.duration_s() - el)
        self.progress = min(1.0, el / self.duration_s())
        if not self.message.startswith("Restarted"):
            self.message = ""
        if k < len(b):
            self._complete(a + k)

    def max_restarts_n(self) -> int:
        """Restarts after motion before the step fails: the static section's ``max_restarts``
        (every still step's)."""
        return self.p.static.max_restarts

    def _live_check(self, b) -> str | None:
        """A step's own live check on still data (a failure message, or None)."""
        return None

    def _live(self, b) -> None:
        """The still samples of this attempt as they arrive (a hook: the static step's live Allan)."""

    def _motion(self, reason: str) -> None:
        self.e.hand_release()  # the step waits for the sensor to be still again: let it stream
        self.restarts += 1
        msg = f"motion detected ({reason})"
        self.close_open_event("redo", msg)
        self.e.warn(f"{self.title}: {msg}; restarting")
        if self.restarts > self.max_restarts_n():
            self.finish_fail(f"{msg}: restarted {self.max_restarts_n()} times" + self.keys("; r to try again"), close=False)
            return
        self.waiting_still = True
        self._motion_reason = reason
        self.mon = StillMonitor(self.p.rest, self.e.fs, None)
        self.phase = "MOTION DETECTED"
        self.countdown_s = None
        self.progress = 0.0  # now: how long it has been still again (not the capture's share)
        self.message = (f"Motion detected ({reason}). The capture restarts after "
                        f"{self.p.rest.still_again_s:g} s still. Do not touch the sensor.")

    def _complete(self, i_end: int) -> None:
        raise NotImplementedError
