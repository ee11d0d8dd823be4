"""Step 2, Identify: the unit's serial number (from the device or typed by the operator).
"""

from __future__ import annotations

from ... import BenchtoolError
from ..measure import MARGINAL, PASS, Measurement
from ..state import DONE, INPUT
from .base import Step


class IdentifyStep(Step):
    key = "identify"
    holds_hand = True  # the connect step's hold stays: the warm-up begins where the connect ended

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.existing: dict | None = None

    def begin(self) -> None:
        from ...profiles import serial_problem

        e = self.e
        self.attempt += 1
        self.ms.clear()
        self.open_event("identify", self.edge_sample())
        given = e.serial_given
        bridge = (e.info.serial if e.info is not None else "") or ""
        self.status = INPUT
        self.instruction = "Type or scan the unit's serial number, then press Enter."
        if given:
            note = f"the bridge reports {bridge}" if bridge and bridge != given else ""
            self._set(given, "command line", note)
            return
        refused = None
        if bridge:
            refused = serial_problem(bridge)
            if refused is None:
                self._set(bridge, "bridge")
                return
            shown = bridge if len(bridge) <= 40 else bridge[:40] + "…"
            self.message = (f"The bridge reports serial {shown!r}, refused: {refused}. "
                            f"Type or scan the unit's serial number.")
        else:
            self.message = "The bridge does not report a serial number."
        if self.e.auto:
            if refused:
                self.finish_fail(f"the bridge reports serial {bridge[:40]!r}, refused ({refused}); pass --serial S")
            else:
                self.finish_fail("no serial number: the bridge reports none; pass --serial S")

    def commands(self) -> list:
        return ["serial"] if self.status in (INPUT, DONE) else super().commands()

    def command(self, name: str, kw: dict) -> bool:
        if name == "serial" and self.status in (INPUT, DONE):
            value = str(kw.get("value") or "").strip()
            try:
                self._set(value, "operator")
            except BenchtoolError as err:
                self.message = str(err)
            return True
        return super().command(name, kw)

    def _set(self, serial: str, source: str, note: str = "") -> None:
        from ...profiles import history, load_profile, validate_serial

        e = self.e
        validate_serial(serial)
        was_done = self.status == DONE
        e.serial = serial
        e.update_meta(serial=serial, serial_source=source)
        e.event("input", action="serial", step="identify", serial=serial, source=source)
        self.ms.clear()
        self.ms.add(Measurement.verdict("serial", serial, MARGINAL if note else PASS, label=f"serial ({source})",
                                        note=note))
        self.existing = None
        try:
            prof = load_profile(e.profiles_dir, serial)
        except BenchtoolError:
            prof = None
        if prof is not None:
            g = prof.get("gyro", {})
            try:
                versions = len(history(e.profiles_dir, serial))
            except BenchtoolError:
                versions = 0
            self.existing = {"created": prof.get("created"), "method": prof.get("fit", {}).get("method"),
                             "temperature_c": prof.get("conditions", {}).get("temperature_c"),
                             "bias_dps": g.get("bias_dps"), "scale": g.get("scale"), "cross": g.get("cross"),
                             "residual_after_deg": prof.get("fit", {}).get("residual_after_deg"),
                             "versions": versions, "profile": prof}
            self.ms.add(Measurement.info("existing_profile", str(prof.get("created")), label="existing profile",
                                         note=f"{versions} version(s) on file; this session adds one"))
        else:
            self.ms.add(Measurement.info("existing_profile", "none", label="existing profile",
                                         note="the first calibration of this unit"))
        msg = f"Unit {serial}" + (f" ({note})" if note else "")
        if was_done:
            self.message = msg
            e.changed(force=True)
            return
        self.finish_ok(msg)
