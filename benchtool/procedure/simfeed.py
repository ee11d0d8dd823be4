"""A deterministic in-process source: the simulated ADIS16405's wire bytes, recorded into a
capture and decoded into the same :class:`~benchtool.sources.serial_source.SourceUpdate` s a
serial source posts, in fixed chunks of sample time. No thread, no pty, no wall clock: the same
seed gives the same session byte for byte (tests and screenshots drive the engine with it).
"""

from __future__ import annotations

from .. import protocol
from ..sources.serial_source import LinkStats, SourceUpdate


class SimFeed:
    def __init__(self, sensor, capture=None, *, chunk_s: float = 0.25, port: str = "simulated") -> None:
        self.sensor = sensor
        self.capture = capture
        self.port = port
        self.chunk_n = max(1, int(round(chunk_s * sensor.sample_rate_hz)))
        self.decoder = protocol.Decoder()
        self.bytes = 0
        self.updates = 0
        if capture is not None and capture.samples is None:
            capture.samples = 0

    def step(self, n: int | None = None) -> SourceUpdate:
        """Generate the next chunk (``n`` samples), record it and decode it."""
        data = self.sensor.read(self.chunk_n if n is None else int(n))
        if self.capture is not None:
            self.capture.write(data)
        self.bytes += len(data)
        dec = self.decoder.feed(data)
        st = self.decoder.stats
        if self.capture is not None:
            self.capture.samples = st.frames
        fs = self.sensor.sample_rate_hz
        stats = LinkStats(port=self.port, status="streaming", bytes=self.bytes, **st.frame_counts(), rate_hz=fs,
                          elapsed_s=st.frames / fs, idle_s=0.0)
        self.updates += 1
        return SourceUpdate(dec.batch, list(dec.infos), list(dec.gaps), "streaming", stats)

    def run(self, engine, *, until=None, max_s: float = 3600.0, commands=None) -> int:
        """Feed ``engine`` chunk by chunk (synchronously) until ``until(engine)`` is true, the session
        ends, or ``max_s`` of sample time. ``commands(engine)`` is called after every chunk (the
        test's operator). Returns the number of chunks fed."""
        engine.begin()
        k = 0
        limit = int(max_s * self.sensor.sample_rate_hz / self.chunk_n) + 1
        while k < limit and not engine.finished.is_set():
            if until is not None and until(engine):
                break
            engine.handle_update(self.step())
            engine.tick()
            if commands is not None:
                commands(engine)
            k += 1
        return k
