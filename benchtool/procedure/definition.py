"""A procedure file (TOML, schema ``benchtool.procedure/1``): loading and validating it.

Every error is one line naming the file and the key, e.g.
``procedure p.toml: warmup.stability_window_s must be a number > 0, not "20"``.
Unknown keys are errors too (a misspelt limit must not be silently ignored).
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .. import BenchtoolError
from .measure import Limit

SCHEMA = "benchtool.procedure/1"
DEFAULT_NAME = "adis16405-simulated-identification.toml"
HAND_KINDS = ("normal", "saturating", "small", "none", "back")
FIT_METHODS = ("3d", "paper", "none")  # "none": no fit and no profile (e.g. a noise run)

# section -> {key: (kind, default)}; kind: "pos" number > 0, "nonneg" number >= 0, "num", "int+"
# int >= 1, "int0" int >= 0, "frac" 0 < x < 1, "str", "bool", "list[str]"; default None = required.
_SPEC: dict[str, dict[str, tuple]] = {
    "connect": {"timeout_s": ("pos", 10.0), "measure_s": ("pos", 2.0), "expected_prod_id": ("int0", 0x4015),
                "expected_range_dps": ("int+", 300)},
    "identify": {"require_serial": ("bool", True)},
    "warmup": {"target_temp_c": ("num", 34.0), "stability_window_s": ("pos", 20.0), "timeout_s": ("pos", 900.0),
               "stall_window_s": ("pos", 120.0), "stall_max_c": ("nonneg", 1.5)},
    "rest": {"window_s": ("pos", 0.2), "gyro_std_max_dps": ("pos", 2.0), "gyro_mean_dev_max_dps": ("pos", 0.6),
             "accel_std_max_g": ("pos", 0.03), "accel_mean_dev_max_g": ("pos", 0.006), "still_again_s": ("pos", 1.0)},
    "static": {"duration_s": ("pos", 30.0), "max_restarts": ("int0", 5)},
    "attitude": {"duration_s": ("pos", 3.0)},
    "tracks": {"count": ("int0", 3), "extra_max": ("int0", 2), "duration_s": ("pos", 15.0), "rest_s": ("pos", 2.5),
               "min_rest_s": ("pos", 1.0), "max_attempts": ("int+", 3), "motion_timeout_s": ("pos", 60.0),
               "saturation_margin": ("frac", 0.05), "saturation_marginal": ("frac", 0.10)},
    "fit": {"method": ("str", "3d"), "min_tracks": ("int+", 3), "prior": ("str", "auto")},
    "simulate": {"tracks": ("list[str]", [])},
}
# limits each section may define (name -> unit, for display); all optional
_LIMITS: dict[str, dict[str, str]] = {
    "connect": {"rate_error_ppm": "ppm", "crc_errors": "", "dropped_samples": ""},
    "warmup": {"temperature_c": "°C", "slope_c_per_min": "°C/min"},
    "static": {"gyro_mean_dps": "°/s", "gyro_sigma_dps": "°/s", "arw_deg_per_sqrt_hr": "°/√h",
               "temperature_c": "°C", "temp_slope_c_per_min": "°C/min"},
    "attitude": {"g_norm_g": "g", "b_norm_gauss": "gauss", "dip_deg": "°", "field_change_rel": ""},
    "tracks": {"dropped_samples": "", "rotation_deg": "°", "b_change_rel": "", "dip_change_deg": "°",
               "g_norm_g": "g", "new_pose_deg": "°"},
    "fit": {"drift_after_dpm": "°/min", "scale_sigma": "", "cross_sigma": ""},
}
_TOP = {"schema", "name", "title", "sensor"}
_FREE = {"noise", "thermal"}  # free-form tables for other tools (kept, not interpreted here)
_LIMIT_KEYS = ("low", "high", "marginal_low", "marginal_high")


@dataclass
class Section:
    """One section's parameters (attribute access) and its limits by name."""

    name: str
    values: dict
    limits: dict = field(default_factory=dict)

    def __getattr__(self, key):
        try:
            return self.__dict__["values"][key]
        except KeyError:
            raise AttributeError(f"procedure section [{self.__dict__.get('name')}] has no key {key!r}") from None

    def limit(self, name: str) -> Limit | None:
        return self.limits.get(name)


@dataclass
class Procedure:
    """A validated procedure. Sections: connect, identify, warmup, rest, static, attitude, tracks,
    fit, simulate (attribute access, e.g. ``p.warmup.target_temp_c``, ``p.warmup.limit("temperature_c")``)."""

    name: str
    title: str
    sensor: str
    sections: dict
    path: str | None = None
    raw: dict = field(default_factory=dict, repr=False)
    extra: dict = field(default_factory=dict, repr=False)  # free-form tables (e.g. [noise])

    @property
    def has_tracks(self) -> bool:
        return self.sections["tracks"].count > 0

    @property
    def has_fit(self) -> bool:
        return self.sections["fit"].method != "none"

    def __getattr__(self, key):
        secs = self.__dict__.get("sections", {})
        if key in secs:
            return secs[key]
        raise AttributeError(key)

    @property
    def step_keys(self) -> list:
        """The steps this procedure runs, in order."""
        keys = ["connect", "identify", "warmup", "static"]
        if self.has_tracks:
            keys += ["attitude", "tracks"]
        if self.has_fit:
            keys.append("fit")
        return keys + ["save"]

    def to_dict(self) -> dict:
        """The procedure as a plain dict (what meta.json records)."""
        out = {"schema": SCHEMA, "name": self.name, "title": self.title, "sensor": self.sensor}
        for sname, sec in self.sections.items():
            d = dict(sec.values)
            if sec.limits:
                d["limits"] = {k: v.to_dict() for k, v in sec.limits.items()}
            out[sname] = d
        out.update(copy.deepcopy(self.extra))
        return out

    def replace(self, **sections) -> "Procedure":
        """A copy with some values changed: ``p.replace(static={"duration_s": 5.0})`` (validated)."""
        raw = copy.deepcopy(self.raw)
        for sname, vals in sections.items():
            sec = raw.setdefault(sname, {})
            for k, v in vals.items():
                if k == "limits":
                    sec.setdefault("limits", {}).update(v)
                else:
                    sec[k] = v
        return from_dict(raw, self.path or "<procedure>")


def default_procedure_path() -> Path:
    """``procedures/adis16405-simulated-identification.toml``: in the current directory if there,
    else beside the installed package (the project's own copy)."""
    here = Path("procedures") / DEFAULT_NAME
    if here.is_file():
        return here
    return Path(__file__).resolve().parent.parent.parent / "procedures" / DEFAULT_NAME


def load_procedure(path: str | Path | None = None) -> Procedure:
    """Read and validate a procedure file (default: :func:`default_procedure_path`)."""
    p = Path(path) if path is not None else default_procedure_path()
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise BenchtoolError(f"procedure {p}: no such file") from None
    except IsADirectoryError:
        raise BenchtoolError(f"procedure {p}: is a directory, not a TOML file") from None
    except OSError as e:
        raise BenchtoolError(f"procedure {p}: cannot read it: {e.strerror or e}") from None
    try:
        raw = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise BenchtoolError(f"procedure {p}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise BenchtoolError(f"procedure {p}: not valid TOML: {e}") from None
    return from_dict(raw, str(p))


def loads_procedure(text: str, where: str = "<string>") -> Procedure:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BenchtoolError(f"procedure {where}: not valid TOML: {e}") from None
    return from_dict(raw, where)


def _type_name(v) -> str:
    return {str: "a string", bool: "a boolean", int: "an integer", float: "a number", list: "a list",
            dict: "a table"}.get(type(v), type(v).__name__)


def _value(where: str, key: str, kind: str, v):
    def bad(what: str):
        raise BenchtoolError(f"procedure {where}: {key} must be {what}, not {v!r}")

    isnum = isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind in ("pos", "nonneg", "num", "frac"):
        if not isnum or not math.isfinite(float(v)):
            bad({"pos": "a number > 0", "nonneg": "a number >= 0", "num": "a number",
                 "frac": "a fraction between 0 and 1"}[kind])
        x = float(v)
        if kind == "pos" and not x > 0:
            bad("a number > 0")
        if kind == "nonneg" and x < 0:
            bad("a number >= 0")
        if kind == "frac" and not 0 < x < 1:
            bad("a fraction between 0 and 1")
        return x
    if kind in ("int+", "int0"):
        if not isinstance(v, int) or isinstance(v, bool):
            bad("an integer >= 1" if kind == "int+" else "an integer >= 0")
        if v < (1 if kind == "int+" else 0):
            bad("an integer >= 1" if kind == "int+" else "an integer >= 0")
        return int(v)
    if kind == "str":
        if not isinstance(v, str) or not v:
            bad("a non-empty string")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            bad("true or false")
        return v
    if kind == "list[str]":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            bad("a list of strings")
        return list(v)
    raise AssertionError(kind)


def _limit(where: str, key: str, v) -> Limit:
    if not isinstance(v, dict):
        raise BenchtoolError(f"procedure {where}: {key} must be a table like {{ low = 1.0, high = 2.0 }}, "
                             f"not {_type_name(v)}")
    extra = sorted(set(v) - set(_LIMIT_KEYS))
    if extra:
        raise BenchtoolError(f"procedure {where}: {key} has unknown key {extra[0]!r} "
                             f"(a limit has {', '.join(_LIMIT_KEYS)})")
    vals = {}
    for k in _LIMIT_KEYS:
        if k in v:
            x = v[k]
            if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(float(x)):
                raise BenchtoolError(f"procedure {where}: {key}.{k} must be a finite number, not {x!r}")
            vals[k] = float(x)
    if not vals:
        raise BenchtoolError(f"procedure {where}: {key} sets no bound (give low and/or high)")
    if "low" not in vals and "high" not in vals:
        raise BenchtoolError(f"procedure {where}: {key} has marginal bounds but no low or high")
    lo, hi = vals.get("low", -math.inf), vals.get("high", math.inf)
    mlo, mhi = vals.get("marginal_low", lo), vals.get("marginal_high", hi)
    if not lo <= hi:
        raise BenchtoolError(f"procedure {where}: {key}: low {lo:g} is above high {hi:g}")
    if not (lo <= mlo <= hi and lo <= mhi <= hi and mlo <= mhi):
        raise BenchtoolError(f"procedure {where}: {key}: the marginal bounds must lie inside [low, high] "
                             f"with marginal_low <= marginal_high")
    return Limit(vals.get("low"), vals.get("high"), vals.get("marginal_low"), vals.get("marginal_high"))


def from_dict(raw: dict, where: str = "<procedure>") -> Procedure:
    """Validate a parsed procedure; :class:`BenchtoolError` (one line) naming the first problem."""
    if not isinstance(raw, dict):
        raise BenchtoolError(f"procedure {where}: not a TOML table")
    schema = raw.get("schema")
    if schema != SCHEMA:
        raise BenchtoolError(f"procedure {where}: schema must be {SCHEMA!r}, not {schema!r}")
    for k in raw:
        if k not in _TOP and k not in _SPEC and k not in _FREE:
            raise BenchtoolError(f"procedure {where}: unknown section or key {k!r} "
                                 f"(sections: {', '.join(_SPEC)})")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise BenchtoolError(f"procedure {where}: name must be a non-empty string")
    title = raw.get("title", name)
    sensor = raw.get("sensor", "ADIS16405")
    if not isinstance(title, str) or not isinstance(sensor, str):
        raise BenchtoolError(f"procedure {where}: title and sensor must be strings")
    sections = {}
    for sname, spec in _SPEC.items():
        sec = raw.get(sname, {})
        if not isinstance(sec, dict):
            raise BenchtoolError(f"procedure {where}: [{sname}] must be a table, not {_type_name(sec)}")
        allowed_limits = _LIMITS.get(sname, {})
        for k in sec:
            if k == "limits" and allowed_limits:
                continue
            if k not in spec:
                raise BenchtoolError(f"procedure {where}: unknown key {sname}.{k} "
                                     f"(known: {', '.join(list(spec) + (['limits'] if allowed_limits else []))})")
        values = {}
        for k, (kind, default) in spec.items():
            if k in sec:
                values[k] = _value(where, f"{sname}.{k}", kind, sec[k])
            else:
                values[k] = copy.deepcopy(default)
        limits = {}
        lim_raw = sec.get("limits", {})
        if not isinstance(lim_raw, dict):
            raise BenchtoolError(f"procedure {where}: {sname}.limits must be a table")
        for k, v in lim_raw.items():
            if k not in allowed_limits:
                raise BenchtoolError(f"procedure {where}: unknown limit {sname}.limits.{k} "
                                     f"(known: {', '.join(allowed_limits)})")
            limits[k] = _limit(where, f"{sname}.limits.{k}", v)
        sections[sname] = Section(sname, values, limits)
    # cross-checks
    tr = sections["tracks"]
    if 2 * tr.rest_s >= tr.duration_s:
        raise BenchtoolError(f"procedure {where}: tracks.duration_s ({tr.duration_s:g} s) must be longer than "
                             f"twice tracks.rest_s ({tr.rest_s:g} s): the sensor must move in between")
    if tr.min_rest_s > tr.rest_s:
        raise BenchtoolError(f"procedure {where}: tracks.min_rest_s ({tr.min_rest_s:g} s) exceeds tracks.rest_s "
                             f"({tr.rest_s:g} s)")
    if tr.saturation_marginal < tr.saturation_margin:
        raise BenchtoolError(f"procedure {where}: tracks.saturation_marginal must be >= tracks.saturation_margin")
    fit = sections["fit"]
    if fit.method not in FIT_METHODS:
        raise BenchtoolError(f"procedure {where}: fit.method must be one of {', '.join(FIT_METHODS)}, "
                             f"not {fit.method!r}")
    from ..replay import PRIORS

    if fit.prior not in PRIORS:
        raise BenchtoolError(f"procedure {where}: fit.prior must be one of {', '.join(PRIORS)}, not {fit.prior!r}")
    for k in sections["simulate"].tracks:
        if k not in HAND_KINDS:
            raise BenchtoolError(f"procedure {where}: simulate.tracks: unknown kind {k!r} "
                                 f"(one of {', '.join(HAND_KINDS)})")
    wl = sections["warmup"].limit("temperature_c")
    tgt = sections["warmup"].target_temp_c
    if wl is not None and wl.check(tgt) == "fail":
        raise BenchtoolError(f"procedure {where}: warmup.limits.temperature_c does not contain the target "
                             f"{tgt:g} °C")
    if sections["rest"].window_s * 5 > sections["static"].duration_s:
        raise BenchtoolError(f"procedure {where}: static.duration_s must be at least 5 rest windows")
    for k in _FREE:
        if k in raw and not isinstance(raw[k], dict):
            raise BenchtoolError(f"procedure {where}: [{k}] must be a table")
    if fit.method != "none" and sections["tracks"].count < 1:
        raise BenchtoolError(f"procedure {where}: tracks.count = 0 needs fit.method = \"none\" (a fit needs tracks)")
    if fit.method != "none" and fit.min_tracks > sections["tracks"].count + sections["tracks"].extra_max:
        raise BenchtoolError(f"procedure {where}: fit.min_tracks ({fit.min_tracks}) exceeds tracks.count + "
                             f"tracks.extra_max")
    proc = Procedure(name, title, sensor, sections, where, copy.deepcopy(raw))
    proc.extra = {k: copy.deepcopy(raw[k]) for k in _FREE if k in raw}
    return proc
