"""Session variants: the shapes real benches and operators make (:data:`VARIANTS`).

Every variant is a shape overlaid on one of the bench's own procedures: its base schedule is the
default procedure's track count (``procedures/adis16405-simulated-identification.toml``,
``[tracks] count``, read from the file: :func:`base_tracks`), what the product asks of an
operator, except ``paper`` (the paper procedure's 3 tracks, ``procedures/adis16405-paper.toml``:
the paper's shape reproduced) and ``few-tracks`` (5-7: an operator who stops early);
``many-tracks`` is more than the procedure asks (10-14). The other shape parameters (rests,
pauses, rates, drops, warm-ups, errors) are the variant's own.

Why the base matters (bench/bench_variants.py): a held-out minute of motion integrated with the
fitted parameters, against the true parameters' on the same samples, aggregated over seeds 0-4,
is at 1.10-1.37x on the default procedure's tracks (their covariances expect 1.13-1.38; over
seeds 0-14 1.12-1.21 for hard-iron, misaligned, dropouts and worst-case, 1.35-1.36 for the 1 s
rests of short-rests, bench/bench_variants.py says why); on the paper's 3 tracks scale and cross are not determined well enough: 3.05x
(the covariance expects 3.76), few-tracks 1.53x (1.53).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from ... import BenchtoolError
from ...sensors import adis16405 as adis
from .quat import _rng
from .physics import REFERENCE_TEMP_C, SimErrors
from .sensor import SimulatedADIS16405
from .session import SimSession, simulate_session


# --- session variants: the shapes real benches and operators make -----------------------------

# SMPL_PRD values for every rate the ADIS16405 runs at on its fast time base: 819.2, 546.1, 409.6,
# 204.8 and 102.4 Hz
SMPL_PRD_RATES = (0x01, 0x02, 0x03, 0x07, 0x0F)


DEFAULT_PROCEDURE = "adis16405-simulated-identification.toml"  # benchtool's own: the variants' base
PAPER_PROCEDURE = "adis16405-paper.toml"  # the paper's: the "paper" variant's base


@functools.lru_cache(maxsize=None)
def procedure_tracks(name: str = DEFAULT_PROCEDURE) -> int:
    """``[tracks] count`` of the project's procedure file ``name`` (``procedures/``, beside the
    package: the project's own copy, whatever the current directory)."""
    from ...procedure.definition import default_procedure_path, load_procedure

    path = Path(__file__).resolve().parents[3] / "procedures" / name
    if name == DEFAULT_PROCEDURE and not path.is_file():
        path = default_procedure_path()
    return int(load_procedure(path).sections["tracks"].count)


def base_tracks(name: str) -> int:
    """The track count variant ``name`` is built on when it sets none itself: the paper
    procedure's for ``paper``, the default procedure's for every other."""
    return procedure_tracks(PAPER_PROCEDURE if name == "paper" else DEFAULT_PROCEDURE)


def _var_rng(name: str, seed: int) -> np.random.Generator:
    import zlib

    return _rng(seed, 8, zlib.crc32(name.encode()))


def _v_paper(r, seed):
    return {}


def _v_warmup(r, seed):
    w = float(r.uniform(60.0, 600.0))
    return {"warmup_s": w, "sensor": {"warmup_tau_s": w * float(r.uniform(0.2, 0.35)), "smpl_prd": 0x03}}


def _v_stalled(r, seed):
    return {"warmup_s": 240.0, "sensor": {"warmup_tau_s": 50.0,
                                          "target_temp_c": REFERENCE_TEMP_C - float(r.uniform(0.5, 1.0))}}


def _v_short_rests(r, seed):
    return {"track_rest_s": 1.0, "attitude_s": 1.0, "final_s": 1.0, "track_s": 12.0}


def _v_long_tracks(r, seed):
    return {"track_s": 25.0, "pauses": int(r.integers(1, 3)), "pause_s": float(r.uniform(1.0, 2.0))}


def _v_few_tracks(r, seed):
    return {"tracks": int(r.integers(5, 8))}


def _v_many_tracks(r, seed):
    return {"tracks": int(r.integers(10, 15))}


def _v_rates(r, seed):
    return {"sensor": {"smpl_prd": SMPL_PRD_RATES[seed % len(SMPL_PRD_RATES)]}}


def _v_hard_iron(r, seed):
    return {"errors": {"hard_iron_max_gauss": 0.1}}


def _v_misaligned(r, seed):
    return {"errors": {"gyro_to_accel_deg": adis.GYRO_TO_ACCEL_ALIGNMENT_DEG}}


def _v_dropouts(r, seed):
    fs = adis.nominal_rate_hz(0x01)
    return {"drops": [("static", float(r.uniform(0.3, 0.7)), int(1.5 * fs)),
                                   ("track2", 0.5, int(r.integers(10, 60)))]}


def _v_worst(r, seed):
    prd = SMPL_PRD_RATES[int(r.integers(0, len(SMPL_PRD_RATES)))]
    fs = adis.nominal_rate_hz(prd)
    w = float(r.uniform(120.0, 600.0))
    return {"warmup_s": w, "track_s": 25.0, "track_rest_s": 1.0, "attitude_s": 1.0, "final_s": 1.0,
            "pauses": 1, "pause_s": float(r.uniform(1.0, 2.0)),
            "drops": [("static", 0.5, int(1.5 * fs)), ("track3", 0.5, int(r.integers(10, 60)))],
            "sensor": {"smpl_prd": prd, "warmup_tau_s": w * float(r.uniform(0.2, 0.35)),
                       "target_temp_c": REFERENCE_TEMP_C - float(r.uniform(0.5, 1.0))},
            "errors": {"hard_iron_max_gauss": 0.1, "gyro_to_accel_deg": adis.GYRO_TO_ACCEL_ALIGNMENT_DEG}}


# name -> (what it makes, parameters from (rng, seed)); each seed draws its own values in the ranges.
# Every one but "paper", "few-tracks" and "many-tracks" runs the default procedure's tracks
# (base_tracks); otherwise the simulator's defaults: 2 min warm-up (tau 25 s), 30 s static, tracks
# of 15 s (2.5 s rests), 819.2 Hz.
VARIANTS = {
    "paper": ("the paper procedure's shape: 2 min warm-up (tau 25 s), 30 s static, its 3 tracks of 15 s, "
              "819.2 Hz", _v_paper),
    "warmup": ("a warm-up of 1-10 min approaching 34 °C slowly (tau 0.2-0.35 of it), 409.6 Hz", _v_warmup),
    "stalled-heater": ("the heater stalls 0.5-1 °C short of 34 °C", _v_stalled),
    "short-rests": ("1 s rests around 10 s motions", _v_short_rests),
    "long-tracks": ("25 s tracks with 1-2 still pauses of 1-2 s inside the motion", _v_long_tracks),
    "few-tracks": ("5-7 tracks: an operator who stops before the default procedure's count", _v_few_tracks),
    "many-tracks": ("10-14 tracks: more than the default procedure asks", _v_many_tracks),
    "rates": ("every SMPL_PRD rate: 819.2, 546.1, 409.6, 204.8, 102.4 Hz (by seed)", _v_rates),
    "hard-iron": ("hard iron up to 100 mgauss per axis", _v_hard_iron),
    "misaligned": (f"gyro-to-accelerometer misalignment anywhere inside "
                   f"{adis.GYRO_TO_ACCEL_ALIGNMENT_DEG:g}° (both triads' axis-to-frame)", _v_misaligned),
    "dropouts": ("a 1.5 s gap in the static capture and a burst of drops in track 2", _v_dropouts),
    "worst-case": ("all of the above at once: slow 2-10 min warm-up stalling short, 1 s rests, tracks of 25 s "
                   "with pauses, a random rate, hard iron, misalignment, a gap and a burst", _v_worst),
}


def variant_kwargs(name: str, seed: int) -> dict:
    """Keyword arguments of :func:`simulate_session` for variant ``name`` and ``seed`` (``errors``
    already a :class:`SimErrors`; ``tracks`` the variant's own, else :func:`base_tracks`)."""
    if name not in VARIANTS:
        raise BenchtoolError(f"unknown simulator variant {name!r} (choose from {', '.join(VARIANTS)})")
    spec = dict(VARIANTS[name][1](_var_rng(name, seed), int(seed)))
    spec.setdefault("tracks", base_tracks(name))
    sensor = spec.pop("sensor", {})
    ekw = spec.pop("errors", {})
    spec["errors"] = SimErrors.random(seed, **ekw)
    spec.update(sensor)
    return spec


def simulate_variant(name: str, seed: int = 0, serial: str | None = None, **over) -> SimSession:
    """A session of variant ``name`` (see :data:`VARIANTS`); ``over`` overrides its keywords."""
    kw = variant_kwargs(name, seed)
    kw.update(over)
    return simulate_session(seed, serial=serial, **kw)


def variant_unit(name: str, seed: int = 0, **over) -> SimulatedADIS16405:
    """The sensor of variant ``name`` (its error set, rate, heater; see :data:`VARIANTS`) without
    the session's shape (warm-up length, rests, tracks, drops: a guided session's procedure and
    hand decide those): the unit a live or headless guided session on that variant meets."""
    import inspect

    keys = set(inspect.signature(SimulatedADIS16405.__init__).parameters) - {"self", "seed", "errors"}
    kw = variant_kwargs(name, seed)
    kw.update(over)
    return SimulatedADIS16405(seed, kw["errors"], **{k: v for k, v in kw.items() if k in keys})
