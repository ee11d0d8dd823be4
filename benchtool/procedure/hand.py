"""The simulated operator's hand, as the engine drives it with ``--simulate``.

The engine asks the hand to perform a track attempt when the operator (or ``--auto``) starts it;
the simulated sensor queues rest, motion, rest from its current time. The hand answers with the
attempt's sample indices in the *sensor's* count; the engine maps them to its own (received)
sample count with the stream's sequence numbers (:meth:`Engine._sensor_to_index`).

``sync=True`` (``--auto``: nobody's reaction time to model; the live tests: an operator whose
reaction time is the host's speed): the hand acts at the samples the session defines, not whenever
the wall clock has got to. The session says where its next decision falls
(:meth:`SimulatedHand.hold_at`: the end of the still step or track it is judging) and the pty
simulator waits there (:meth:`PtySimulator.hold_at`) until the session moves on, however long that
takes; the attempt the session then starts begins exactly at that sample, and the simulator waits
again at the attempt's end (:attr:`Engine.sample_exact`: every step starts where the last ended).
So the same seed gives the same session, sample for sample, however the batches arrive and however
slowly the operator answers. Without sync (a person at ``benchtool session --simulate``) the sensor
streams on while they think, as a real one does, and a track starts where the stream has got to.
"""

from __future__ import annotations

from .definition import HAND_KINDS


class SimulatedHand:
    """Wraps a :class:`~benchtool.sources.simulated.PtySimulator` (or a bare
    :class:`~benchtool.sources.simulated.SimulatedADIS16405`). ``plan``: the kinds of the successive
    track attempts ("normal", "saturating", "small", "none", "back": undoes the previous track's
    motion, ending where it started); after the plan, "normal"."""

    def __init__(self, sim, plan=(), *, sync: bool = False) -> None:
        self.sync = bool(sync)
        self.sensor = getattr(sim, "sensor", sim)
        self.plan = list(plan)
        for k in self.plan:
            if k not in HAND_KINDS:
                raise ValueError(f"unknown hand kind {k!r}")
        self.attempts = 0
        self.history: list = []
        self.attach(sim)

    def attach(self, sim) -> None:
        """Act through ``sim`` (a reconnect brings a new simulator for the same sensor). (sync) It
        streams nothing past its next sample until the session asks for more (the connect step's
        first sample sets the first hold): from the first sample on, the stream never runs ahead
        of the session's decisions, however long the host takes to make them."""
        self.sim = sim
        self.hold_at(int(self.sensor.samples) + 1)

    @property
    def seq0(self) -> int:
        return int(self.sensor.seq0)

    @property
    def sensor_samples(self) -> int:
        """Samples the sensor has generated (its next sample's index)."""
        return int(self.sensor.samples)

    def sensor_index(self, seq: int, t_us: int) -> int:
        """The sensor's sample index of a received sample (its u16 ``seq`` and u32 bridge ``t_us``).

        The bridge's clock gives the index to within a sample or two, unambiguously for 71 minutes
        back (u32 us); the sequence number (u16) then gives it exactly. (Counting back from the
        sensor's generated samples alone is ambiguous as soon as the received stream lags them by
        65536 samples, 80 s of sample time: a second of wall time at --speed 80.)"""
        sen = self.sensor
        K = int(sen.samples)
        per_us = float(sen.sample_rate_bridge_hz) * 1e-6
        t_K = int(sen.bridge_t0_us) + (K / per_us if per_us > 0 else 0.0)  # bridge time of sample K, unwrapped
        behind_us = (int(round(t_K)) - int(t_us)) % (1 << 32)
        k_est = K - int(round(behind_us * per_us))
        d = (int(seq) - self.seq0 - k_est) % 65536
        if d >= 32768:
            d -= 65536
        return k_est + d

    def _holds(self) -> bool:
        return self.sync and hasattr(self.sim, "hold_at")

    def hold_at(self, k: int | None) -> None:
        """(sync) The session's next decision falls at sensor sample ``k``: the simulator waits
        there (None: it runs freely)."""
        if self._holds():
            self.sim.hold_at(k)

    def release(self) -> None:
        self.hold_at(None)

    def next_kind(self) -> str:
        return self.plan[self.attempts] if self.attempts < len(self.plan) else "normal"

    def perform(self, *, rest_s: float, motion_s: float, kind: str | None = None) -> dict:
        """Queue one track attempt; returns {"kind", "start", "motion_start", "motion_end", "end"}
        (sensor sample indices) and the truth record under "truth" (None for "none")."""
        kind = kind or self.next_kind()
        self.attempts += 1
        sim = self.sim
        lock = getattr(sim, "_lock", None)
        if lock is None:
            return self._perform(kind, rest_s, motion_s)
        with lock:  # (sync) start at the hold, wait at the attempt's end: one step for the writer
            hold = sim.hold if self._holds() else None
            sen = self.sensor
            if hold is not None and sen.queue_end_s < hold / sen.sample_rate_hz:
                sen.hold_still(hold / sen.sample_rate_hz - sen.queue_end_s)  # the writer is not there yet
            rec = self._perform(kind, rest_s, motion_s)
            if self._holds():
                sim.hold_at(rec["end"])
            return rec

    def _perform(self, kind: str, rest_s: float, motion_s: float) -> dict:
        sim = self.sim
        if kind == "none":
            sen = self.sensor
            lock = getattr(sim, "_lock", None)
            if lock is not None:
                with lock:
                    t0 = sen.queue_end_s
                    t1 = sen.hold_still(2 * rest_s + motion_s)
            else:
                t0 = sen.queue_end_s
                t1 = sen.hold_still(2 * rest_s + motion_s)
            rec = {"kind": kind, "start": sen.sample_at(t0), "motion_start": sen.sample_at(t0 + rest_s),
                   "motion_end": sen.sample_at(t1 - rest_s), "end": sen.sample_at(t1), "truth": None}
        else:
            prev = self.sensor.tracks[-1] if kind == "back" and self.sensor.tracks else None
            tr = sim.start_track(motion_s=motion_s, rest_s=rest_s, saturating=(kind == "saturating"),
                                 returns_to_start=(kind == "small"), reverse_of=prev)
            rec = {"kind": kind, "start": tr.start, "motion_start": tr.motion_start, "motion_end": tr.motion_end,
                   "end": tr.end, "truth": tr}
        self.history.append(rec)
        return rec

    def busy(self) -> bool:
        return bool(self.sim.busy)
