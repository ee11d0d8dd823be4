"""Step 5, Attitude: the initial attitude from gravity and the magnetic field at rest.
"""

from __future__ import annotations

import math

import numpy as np

from ... import attitude as att
from .. import analysis as an
from ..measure import FAIL, Limit, Measurement, first_failure
from .still import StillStep


class AttitudeStep(StillStep):
    key = "attitude"

    def begin(self) -> None:
        super().begin()
        self.instruction = "Keep the sensor still: gravity and the magnetic field give the start attitude."

    def _field_limit(self) -> Limit:
        return self.p.attitude.limits.get("field_change_rel") or Limit(high=0.02, marginal_high=0.01)

    def _reference_field(self, b):
        """The static capture's field when the sensor is still in the static capture's pose (its
        gravity agrees), else the field at this step's first window (a restart after motion may
        have left it in another pose)."""
        ref = getattr(self.e, "static_field", None)
        acc = b.accel_g.mean(axis=0)
        if ref is not None and float(np.abs(acc - ref[1]).max()) <= 0.01:
            return ref[0], "the static capture"
        if getattr(self, "_own_ref", None) is None:
            self._own_ref = b.mag_gauss.mean(axis=0)
        return self._own_ref, "the step's start"

    def _start(self) -> None:
        super()._start()
        self._own_ref = None

    def _live_check(self, b) -> str | None:
        if len(b) < 8:
            return None
        ref, where = self._reference_field(b)
        m = b.mag_gauss.mean(axis=0)
        n0 = float(np.linalg.norm(ref))
        if not n0 > 0.05:  # no magnetometer (or no field): nothing to compare
            return None
        d = float(np.linalg.norm(m - ref))
        rel = d / n0
        lim = self._field_limit()
        self.ms.add(Measurement.judge("field_change_rel", rel, "", lim, label=f"field change since {where}",
                                      fmt=".3f", note="magnetic disturbance"))
        if lim.check(rel) == FAIL:
            self.phase = "MAGNETIC DISTURBANCE"
            return (f"Magnetic disturbance: the field changed by {rel * 100:.0f} % ({d * 1000:.0f} mgauss) since "
                    f"{where}, the sensor still: a magnet or iron near the bench? Move it away.")
        return None

    def _complete(self, i_end: int) -> None:
        e = self.e
        b = e.batch(self.i_start, i_end)
        lim = self.p.attitude.limits
        a = b.accel_g
        m = b.mag_gauss
        n = len(b)
        am, mm = a.mean(axis=0), m.mean(axis=0)
        sa = float(a.std(axis=0, ddof=1).mean() / math.sqrt(n))
        sm = float(m.std(axis=0, ddof=1).mean() / math.sqrt(n))
        ra = att.rest_attitude(am, mm, sa, sm)
        R = ra.R
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, R[2, 2]))))
        heading = math.degrees(math.atan2(-R[1, 0], R[0, 0])) % 360.0
        self.ms.add(Measurement.info("gravity_g", am.tolist(), "g", label="gravity vector", fmt=".3f"))
        self.ms.add(Measurement.info("field_gauss", mm.tolist(), "gauss", label="magnetic vector", fmt=".3f"))
        self.ms.add(Measurement.judge("g_norm_g", ra.g_norm_g, "g", lim.get("g_norm_g"), label="|g|", fmt=".4f"))
        self.ms.add(Measurement.judge("b_norm_gauss", ra.b_norm_gauss, "gauss", lim.get("b_norm_gauss"), label="|B|",
                                      fmt=".4f"))
        self.ms.add(Measurement.judge("dip_deg", ra.dip_deg, "°", lim.get("dip_deg"), label="dip", fmt=".2f"))
        self.ms.add(Measurement.info("tilt_deg", tilt, "°", label="tilt (z from up)", fmt=".1f"))
        self.ms.add(Measurement.info("heading_deg", heading, "°", label="heading (x from north)", fmt=".1f"))
        info = {"g_norm_g": ra.g_norm_g, "b_norm_gauss": ra.b_norm_gauss, "dip_deg": ra.dip_deg,
                "gravity_g": am.tolist(), "field_gauss": mm.tolist(), "tilt_deg": tilt, "heading_deg": heading}
        self._result = (info, an.step_dict("attitude", "attitude", self.i_start, i_end))
        bad = first_failure(self.ms)
        if bad is not None:
            self.finish_fail(f"{bad.label}: {bad.value_text()} (limit {bad.limit_text()})", sample=i_end)
            return
        e.initial_attitude = info
        e.attitude_step = an.step_dict("attitude", "attitude", self.i_start, i_end)
        e.update_meta(attitude=info)
        self.finish_ok(f"|g| {ra.g_norm_g:.3f} g, |B| {ra.b_norm_gauss:.3f} gauss, dip {ra.dip_deg:.1f}°",
                       sample=i_end)

    def override(self, reason: str) -> None:
        res = getattr(self, "_result", None)
        if res is not None:
            self.e.initial_attitude, self.e.attitude_step = res
        super().override(reason)
