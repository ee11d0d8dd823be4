"""``benchtool device write-offsets SERIAL --port fx3[:BOARD]|iio:deviceN``: put a unit's fitted biases
into the ADIS16405's own offset registers, check them, and record that the unit carries them.

1. From the profile: gyro ``bias_dps`` -> ``XGYRO_OFF``/``YGYRO_OFF``/``ZGYRO_OFF`` counts
   ``round(-b / w)`` with w = a quarter of the gyro output LSB (0.0125 °/s at ±300 °/s); the
   accelerometer's ``bias_g`` -> ``X/Y/ZACCL_OFF`` (3.33 mg); the magnetometer's hard iron ->
   ``X/Y/ZMAGN_HIF`` (0.5 mgauss; FX3 only: the kernel driver has no attribute for them). The part
   adds the registers to its outputs, so each count removes -w of bias. The registers already hold
   whatever an earlier write left (the profile's biases were measured with them in place): the counts
   are *added* to what is read.
2. Written over the FX3 board (register byte writes, low then high) or the IIO driver's
   ``in_*_calibbias`` attributes, each read back.
3. A short static capture (``--verify-s``, 5 s default; the unit must rest) measures the residual
   gyro bias: it should be the rounding remainder within the noise (sigma of the mean plus the
   datasheet's in-run bias instability); a larger one is reported and the command exits 1.
4. A new profile version: the biases become the remainders (what the registers could not take), and
   ``[device_offsets]`` records the registers, the amounts removed, the port and the residual, so
   that ``apply`` and later fits subtract only what is left (a capture recorded *after* the write
   shows only the remainder; one recorded before still holds the full bias: apply it with the
   earlier profile version, ``profile show --history``).
"""

from __future__ import annotations

import copy
import math
import sys
import threading
import time

import numpy as np

from . import BenchtoolError
from .capture import utc_now_iso
from .profiles import load_profile, save_profile
from . import sensors

AXES = "XYZ"


def _into_registers(values, lsb: float, register: str, deltas: dict) -> list:
    """Counts that cancel ``values`` (one per axis) in the X/Y/Z``register`` offset registers, added
    to ``deltas``; returns what the registers then remove (the values up to the rounding)."""
    counts = np.rint(-np.asarray(values, float) / lsb).astype(int)
    for i, a in enumerate(AXES):
        deltas[f"{a}{register}"] = int(counts[i])
    return (-counts * lsb).tolist()

def plan(profile: dict, *, range_dps: int = 300, mag: bool = True) -> tuple[dict, dict, list]:
    """(register deltas NAME -> counts, amounts removed in physical units, notes)."""
    s = sensors.find(profile.get("device", {}).get("model"))
    if s is None:
        d = sensors.DEFAULT_NAME
        raise BenchtoolError(f"the profile is for a {profile.get('device', {}).get('model')!r}, not an {d}: "
                             f"its offsets cannot go into {d} registers")
    notes = []
    deltas: dict = {}
    removed: dict = {}
    w = s.gyro_off_dps_per_lsb(range_dps)
    b = np.asarray(profile["gyro"]["bias_dps"], float)
    removed["gyro_bias_dps"] = _into_registers(b, w, "GYRO_OFF", deltas)
    acc = profile.get("accel")
    if isinstance(acc, dict) and "bias_g" in acc:
        ba = np.asarray(acc["bias_g"], float)
        removed["accel_bias_g"] = _into_registers(ba, s.offset_weight("ACCL_OFF"), "ACCL_OFF", deltas)
    else:
        notes.append("the profile has no accelerometer bias: XACCL_OFF..ZACCL_OFF left as they are")
    m = profile.get("mag")
    if isinstance(m, dict) and "hard_iron_gauss" in m:
        if mag:
            h = np.asarray(m["hard_iron_gauss"], float)
            removed["mag_hard_iron_gauss"] = _into_registers(h, s.offset_weight("MAGN_HIF"), "MAGN_HIF", deltas)
        else:
            notes.append("magnetometer hard iron not written: the IIO driver has no attribute for XMAGN_HIF..ZMAGN_HIF "
                         "(use the FX3 board)")
    return deltas, removed, notes


class _Mean:
    """Collects the gyro samples of the verification capture."""

    def __init__(self) -> None:
        self.parts: list = []
        self.n = 0
        self.lock = threading.Lock()

    def __call__(self, upd) -> None:
        for b in getattr(upd, "batches", None) or ([upd.batch] if getattr(upd, "batch", None) is not None else []):
            if len(b):
                with self.lock:
                    self.parts.append(np.asarray(b.gyro_dps, float))
                    self.n += len(b)

    def gyro(self) -> np.ndarray:
        with self.lock:
            return np.concatenate(self.parts) if self.parts else np.zeros((0, 3))


def run_source(port: str, options: dict, verify_s: float, rate_hz_hint: float = 819.2):
    """Open the port with the register deltas, stream ``verify_s`` seconds (by sample count), stop."""
    from .sources import open_source

    col = _Mean()
    src = open_source(port, on_batch=col, **options)
    src.start()
    want = max(8, int(verify_s * rate_hz_hint))
    t0 = time.monotonic()
    deadline = t0 + max(10.0, 4 * verify_s)
    while col.n < want and time.monotonic() < deadline:
        if not getattr(src, "running", True) and col.n == 0 and time.monotonic() - t0 > 1.0:
            break
        time.sleep(0.02)
    if getattr(src, "running", False):
        src.stop()
    try:
        src.join()
    except Exception:  # noqa: BLE001 - the status says what went wrong
        pass
    return src, col.gyro()[:want]


def residual(gyro_dps: np.ndarray, expected_dps: np.ndarray, bias_stability_dps: float | None = None) -> dict:
    n = len(gyro_dps)
    mean = gyro_dps.mean(axis=0)
    sem = gyro_dps.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full(3, np.inf)
    bs = sensors.default().bias_stability_dps if bias_stability_dps is None else bias_stability_dps
    allow = 3.0 * np.sqrt(sem ** 2 + bs ** 2)
    off = np.abs(mean - expected_dps)
    return {"samples": n, "mean_dps": mean.tolist(), "expected_dps": expected_dps.tolist(),
            "sigma_of_mean_dps": sem.tolist(), "allowed_dps": allow.tolist(), "ok": bool(np.all(off <= allow))}


def write_offsets(profiles_dir, serial: str, port: str, *, verify_s: float = 5.0, options: dict | None = None,
                  rate_hz_hint: float = 819.2, save: bool = True) -> dict:
    p = load_profile(profiles_dir, serial)
    kind = port.split(":", 1)[0]
    if kind not in ("fx3", "iio"):
        raise BenchtoolError(f"--port {port}: write-offsets needs register access: fx3[:BOARD_SERIAL] or iio:deviceN")
    s = sensors.find(p.get("device", {}).get("model")) or sensors.default()
    rng = p.get("device", {}).get("gyro_range_dps", 300)
    rng = int(rng) if rng in s.gyro_dps_per_lsb else s.default_range_dps
    deltas, removed, notes = plan(p, range_dps=rng, mag=(kind == "fx3"))
    opts = dict(options or {})
    opts["register_deltas" if kind == "fx3" else "calibbias_deltas"] = deltas
    src, gyro = run_source(port, opts, verify_s, rate_hz_hint)
    regs = getattr(src, "offset_registers", {}) or {}
    if len(regs) != len(deltas):
        msg = getattr(src, "message", None) or getattr(src, "error", None) or "the source stopped before writing"
        raise BenchtoolError(f"{port}: the offsets were not written ({msg})")
    info = getattr(src, "device_info", None)
    if info is not None and info.gyro_range_dps != rng:
        notes.append(f"the unit is set to ±{info.gyro_range_dps} °/s, the profile says ±{rng} °/s")
    if len(gyro) < 8:
        raise BenchtoolError(f"{port}: the offsets were written and read back, but the verification capture got "
                             f"{len(gyro)} samples; check the stream (benchtool session --port {port})")
    b = np.asarray(p["gyro"]["bias_dps"], float)
    remainder = b - np.asarray(removed["gyro_bias_dps"])  # what the registers' resolution could not take
    res = residual(gyro, remainder, s.bias_stability_dps)
    q = copy.deepcopy(p)
    for k in ("created", "tool_version"):
        q.pop(k, None)
    q["gyro"]["bias_dps"] = remainder.tolist()
    if "accel_bias_g" in removed:
        q["accel"]["bias_g"] = (np.asarray(p["accel"]["bias_g"]) - np.asarray(removed["accel_bias_g"])).tolist()
    if "mag_hard_iron_gauss" in removed:
        q["mag"]["hard_iron_gauss"] = (np.asarray(p["mag"]["hard_iron_gauss"])
                                       - np.asarray(removed["mag_hard_iron_gauss"])).tolist()
    prev = p.get("device_offsets", {}) if isinstance(p.get("device_offsets"), dict) else {}
    total = {k: (np.asarray(prev.get(f"{k}_in_device", [0, 0, 0]), float) + np.asarray(v)).tolist()
             for k, v in removed.items()}  # what the registers now remove, over every write benchtool made
    q["device_offsets"] = {
        "written": utc_now_iso(), "port": port,
        "meaning": "the unit's offset registers carry these corrections (added to its outputs); the biases in this "
                   "profile are what remains after them",
        "registers": {k: int(v["readback"]) for k, v in regs.items()},
        "registers_before": {k: int(v["before"]) for k, v in regs.items()},
        **{f"{k}_in_device": v for k, v in total.items()},
        "verify_s": float(verify_s), "verify_samples": int(res["samples"]),
        "residual_gyro_dps": res["mean_dps"], "residual_sigma_dps": res["sigma_of_mean_dps"],
        "residual_ok": res["ok"], "notes": notes,
    }
    path = save_profile(profiles_dir, q) if save else None
    return {"profile": q, "path": path, "registers": regs, "removed": removed, "residual": res, "notes": notes}


def cli_device(args) -> int:
    if args.action != "write-offsets":
        raise BenchtoolError(f"unknown device action {args.action!r}")
    opts = {}
    for kv in getattr(args, "source_option", None) or []:
        if "=" not in kv:
            raise BenchtoolError(f"--source-option {kv!r} is not KEY=VALUE")
        k, v = kv.split("=", 1)
        opts[k.strip()] = v.strip()
    if getattr(args, "fx3_firmware", None):
        opts["firmware"] = args.fx3_firmware
    if not (args.verify_s > 0 and math.isfinite(args.verify_s)):
        raise BenchtoolError(f"--verify-s must be a positive number of seconds, not {args.verify_s}")
    print(f"writing the offsets of {args.serial} into the ADIS16405 on {args.port}; keep the unit still "
          f"for the {args.verify_s:g} s check")
    r = write_offsets(args.profiles, args.serial, args.port, verify_s=args.verify_s, options=opts)
    for name, v in r["registers"].items():
        unit = "°/s" if "GYRO" in name else ("g" if "ACCL" in name else "gauss")
        w = sensors.default().offset_weight(name, 300)
        print(f"  {name:10s} {v['before']:+6d} -> {v['written']:+6d} counts (read back {v['readback']:+d}; "
              f"{v['written'] * w:+.5f} {unit})")
    res = r["residual"]
    print("residual gyro bias over " + f"{res['samples']} samples: "
          + ", ".join(f"{a} {m:+.4f} °/s (expected {e:+.4f} ± {s:.4f})"
                      for a, m, e, s in zip(AXES, res["mean_dps"], res["expected_dps"], res["allowed_dps"])))
    for n in r["notes"]:
        print(f"note: {n}")
    print(f"profile written: {r['path']} (biases now the remainders; [device_offsets] records the registers)")
    if not res["ok"]:
        print("benchtool device: the residual bias is larger than the rounding and noise allow: was the unit still? "
              "Run benchtool replay on a new session to refit.", file=sys.stderr)
        return 1
    return 0
