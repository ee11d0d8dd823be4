"""Step 1, Connect: the link streams, PROD_ID and the gyro range are checked.
"""

from __future__ import annotations

from ..measure import MARGINAL, PASS, Measurement, first_failure
from ..state import RUNNING
from .base import Step


class ConnectStep(Step):
    key = "connect"
    overridable = True
    max_auto_redos = 2
    holds_hand = True  # the stream waits past the measurement for the warm-up to begin at its end

    def begin(self) -> None:
        e = self.e
        self.attempt += 1
        self.ms.clear()
        self.status = RUNNING
        self.t0_wall = e.wall()
        self.i_start = e.n
        self.t0_us = None
        self.dropped0 = e.dropped
        self.crc0 = getattr(e.link, "crc_errors", 0) if e.link is not None else 0
        self.progress = 0.0
        self.instruction = "Connect the bench bridge and power the sensor; benchtool only listens."
        self.message = f"Waiting for data from {e.source_label or 'the sensor'}…"
        self.open_event("connect", e.n, attempt=self.attempt)

    def on_data(self, i0: int, i1: int) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        if self.t0_us is None:
            self.i_start = i0
            self.t0_us = e.t_us_at(i0)
            self.hold_past(i0, self.p.connect.measure_s)
        span = (e.t_last_us - self.t0_us) * 1e-6
        n = e.n - self.i_start
        need = self.p.connect.measure_s
        self.progress = min(1.0, span / need) if need > 0 else 1.0
        self.message = f"{n} samples received" + ("" if e.info is not None else "; waiting for an INFO frame")
        if span >= need and e.info is not None and n >= 2:
            # measured up to the first sample at measure_s (not the end of the batch that carried
            # it): the connect step ends at a sample the data define
            i_end = min(e.n, max(self.i_start + 2, e.index_at_time(self.t0_us + need * 1e6, self.i_start) + 1))
            self._evaluate((e.t_us_at(i_end - 1) - self.t0_us) * 1e-6, i_end - self.i_start, i_end)

    def _evaluate(self, span: float, n: int, i_end: int | None = None) -> None:
        e = self.e
        c = self.p.connect
        lim = c.limits
        info = e.info
        ms = self.ms
        ms.clear()
        warn = info.sensor.check_prod_id(info.prod_id)
        ok = info.prod_id == c.expected_prod_id
        ms.add(Measurement.verdict("prod_id", f"0x{info.prod_id:04X}", PASS if ok else MARGINAL, label="PROD_ID",
                                   note="" if ok else (warn or f"expected 0x{c.expected_prod_id:04X}")))
        rng = info.gyro_range_dps
        ms.add(Measurement.verdict("gyro_range_dps", f"±{rng} °/s", PASS if rng == c.expected_range_dps else MARGINAL,
                                   label="gyro range (SENS_AVG)",
                                   note="" if rng == c.expected_range_dps else
                                   f"the procedure's limits assume ±{c.expected_range_dps} °/s"))
        ms.add(Measurement.info("firmware", info.firmware or "(none)", label="bridge firmware"))
        dropped = e.dropped - self.dropped0 if i_end is None else e.dropped_between(self.i_start, i_end - 1)
        rate = (n - 1 + dropped) / span
        nominal = float(info.nominal_rate_hz)
        ms.add(Measurement.info("nominal_rate_hz", nominal, "Hz", label="nominal rate", fmt=".1f"))
        ms.add(Measurement.info("rate_hz", rate, "Hz", label="measured rate", fmt=".2f"))
        ms.add(Measurement.judge("rate_error_ppm", (rate / nominal - 1.0) * 1e6, "ppm", lim.get("rate_error_ppm"),
                                 label="rate error", fmt=".0f"))
        crc = (getattr(e.link, "crc_errors", 0) if e.link is not None else 0) - self.crc0
        ms.add(Measurement.judge("crc_errors", int(crc), "", lim.get("crc_errors"), label="CRC errors"))
        ms.add(Measurement.judge("dropped_samples", int(dropped), "", lim.get("dropped_samples"),
                                 label="dropped samples"))
        bad = first_failure(ms)
        dev = info.to_dict()
        e.update_meta(connect={"measurements": [m.to_dict() for m in ms]})
        if bad is not None:
            self.finish_fail(f"{bad.label}: {bad.value_text()} (limit {bad.limit_text()})", device=dev, sample=i_end)
        else:
            self.finish_ok(f"{info.sensor.name} on {e.source_label or 'the link'}: {rate:.1f} Hz, ±{rng} °/s", device=dev,
                           sample=i_end)

    def on_tick(self) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        c = self.p.connect
        if e.wall() - self.t0_wall > c.timeout_s:
            if e.n == self.i_start:
                msg = (f"no data from {e.source_label or 'the sensor'} within {c.timeout_s:g} s: is the bridge "
                       "connected, powered and streaming?")
            elif e.info is None:
                msg = f"no INFO frame within {c.timeout_s:g} s: cannot check PROD_ID and the gyro range"
            else:
                msg = f"fewer than {c.measure_s:g} s of samples within {c.timeout_s:g} s"
            self.finish_fail(msg)
