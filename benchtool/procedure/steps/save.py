"""Step 8, Save: the profile written for the unit's serial number.
"""

from __future__ import annotations

import hashlib

from ... import BenchtoolError
from .. import analysis as an
from ..measure import PASS
from ..state import DONE, FAILED, PENDING, READY, RUNNING
from .base import Step


class SaveStep(Step):
    key = "save"

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.profile: dict | None = None
        self.diff: list = []
        self.previous: str | None = None
        self.saved_path: str | None = None
        self._edge: int | None = None

    def details(self) -> dict | None:
        if self.status == PENDING:
            return None
        return {"profile": self.saved_path, "diff": list(self.diff), "previous": self.previous,
                "capture": str(self.e.capture.path) if self.e.capture is not None else "",
                "serial": self.e.serial, "saved": self.saved_path is not None,
                "profiles_dir": str(self.e.profiles_dir)}

    def begin(self) -> None:
        from ...profiles import diff_profiles, load_profile

        e = self.e
        self.status = RUNNING
        self.phase = ""
        self.message = "Closing the capture…"
        self._edge = self.edge_sample()
        self.open_event("save", self._edge)
        e.stop_source()
        if e.analysis is None:  # a procedure without a fit (e.g. a noise run): no profile
            hint = self.p.extra.get("noise", {}).get("analysis") if isinstance(self.p.extra.get("noise"), dict) else None
            cw = e.capture
            where = str(cw.path) if cw is not None else "(no capture)"
            self.outcome = PASS
            self.status = DONE
            self.message = f"Capture {where} complete" + (f": analyse it with `{hint} {where}`." if hint else ".")
            self.close_open_event("pass", sample=self._edge if e.sample_exact else None)
            e.finish("pass")
            return
        sha = ""
        cw = e.capture
        if cw is not None:
            try:
                cw.sync()
            except (OSError, ValueError):
                pass
            h = hashlib.sha256()
            with open(cw.raw_path, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
            sha = h.hexdigest()
        else:
            sha = "0" * 64
        try:
            prof = an.build_profile(e.analysis, e.serial, sha, e.info,
                                    capture_path=str(cw.path.resolve()) if cw is not None else None, frames=e.n)
        except (BenchtoolError, KeyError, TypeError, ValueError) as err:
            self.finish_fail(f"cannot build the profile: {err}")
            return
        try:
            old = load_profile(e.profiles_dir, e.serial)
        except BenchtoolError:
            old = None
        th = getattr(e.analysis, "thermal", None)
        if th is not None:  # the bias(T) model from this session's warm-up (or the unit's wider one)
            from ... import thermal

            try:
                prof, _ = thermal.for_profile(prof, None, None, old, own=th)
            except (BenchtoolError, KeyError, TypeError, ValueError) as err:
                e.warn(f"the profile is saved without a thermal model: {err}")
        prof["session"] = {"outcome": "pass", "procedure": self.p.name,
                           "capture": str(cw.path) if cw is not None else "",
                           "overrides": [{"step": o["step"], "reason": o["reason"]} for o in e.overrides],
                           "auto": bool(e.auto)}
        self.profile = prof
        if old is not None:
            self.previous = str(old.get("created"))
            self.diff = [d for d in diff_profiles(old, prof)
                         if not d.split(":")[0] in ("created", "tool_version")]
        else:
            self.previous = None
            self.diff = []
        self.status = READY
        where = f"{e.profiles_dir}/{e.serial}/current.toml"
        self.instruction = f"Enter: save the profile as {where} (the previous one stays in its history)."
        self.message = ("No earlier profile for this unit." if old is None else
                        f"{len(self.diff)} values change from the profile of {self.previous}.")
        if e.auto:
            e.later(self.save)

    def commands(self) -> list:
        if self.status == READY:
            return ["next"]  # Enter: save (nothing to start here)
        if self.status == FAILED:
            return ["redo", "fail"]
        return []

    def command(self, name: str, kw: dict) -> bool:
        if name in ("start", "next") and self.status == READY:
            self.e.event("input", action="save", step="save")
            self.save()
            return True
        if name == "redo" and self.status == FAILED and self.profile is not None:
            self.status = READY
            self.save()
            return True
        return super().command(name, kw)

    def save(self) -> None:
        from ...profiles import save_profile

        e = self.e
        if self.status != READY:
            return
        try:
            path = save_profile(e.profiles_dir, self.profile)
        except BenchtoolError as err:
            self.finish_fail(f"cannot save the profile: {err}", close=False)
            return
        self.saved_path = str(path)
        e.profile_path = path
        e.profile = self.profile
        e.update_meta(profile=str(path))
        self.outcome = PASS
        self.status = DONE
        self.message = f"Saved {path}."
        self.close_open_event("pass", sample=self._edge if e.sample_exact else None, profile=str(path))
        e.finish("pass")
