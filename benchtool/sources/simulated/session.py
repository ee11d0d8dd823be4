"""Simulated sessions: the paper-style and many-pose schedules, dropped frames, and held-out motion
of the same unit."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from ... import protocol
from ...sensors.model import DeviceInfo
from .physics import REFERENCE_TEMP_C, SimErrors
from .truth import SimTruth, _R_list
from .sensor import SimulatedADIS16405


# --- paper-style sessions --------------------------------------------------------------------

@dataclass
class SimSession:
    """A simulated session: the wire bytes, the step schedule (sample indices) and the truth."""

    data: bytes
    steps: list  # [{"step", "kind", "start", "end"}] sample indices, end exclusive
    truth: SimTruth
    info: DeviceInfo
    step_bytes: list  # [(byte_start, byte_end)] per step, for writing events between bytes
    # the sensor as the session left it (its clocks, temperature, noise and bias-wander state): a
    # later stretch of the same run of the unit (:func:`held_out_motion` ``continued=True``)
    sensor: SimulatedADIS16405 | None = field(default=None, repr=False, compare=False)

    @property
    def n_samples(self) -> int:
        return self.steps[-1]["end"] if self.steps else 0

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.truth.sample_rate_hz

    def decode(self) -> protocol.DecodedCapture:
        return protocol.decode_bytes(self.data)


def session_plan(tracks: int = 3, *, warmup_s: float = 120.0, static_s: float = 30.0, attitude_s: float = 3.0,
                 track_s: float = 15.0, track_rest_s: float = 2.5, final_s: float = 5.0,
                 saturating=(), returns_to_start=(), pauses: int = 0, pause_s: float = 1.5) -> list[dict]:
    """The paper-style schedule: [{"step", "kind", "duration_s", and for tracks "track": kwargs}].

    ``saturating`` / ``returns_to_start``: 1-based track numbers that are deliberately bad.
    ``pauses`` / ``pause_s``: still pauses of the hand inside every track's motion.
    """
    plan = [
        {"step": "warmup", "kind": "warmup", "duration_s": warmup_s},
        {"step": "static", "kind": "static", "duration_s": static_s},
        {"step": "attitude", "kind": "attitude", "duration_s": attitude_s},
    ]
    for i in range(1, tracks + 1):
        kw = {"motion_s": track_s - 2 * track_rest_s, "rest_s": track_rest_s, "name": f"track{i}",
              "saturating": i in set(saturating), "returns_to_start": i in set(returns_to_start)}
        if pauses:
            kw.update(pauses=int(pauses), pause_s=float(pause_s))
        plan.append({"step": f"track{i}", "kind": "track", "duration_s": track_s, "track": kw})
    if final_s > 0:
        plan.append({"step": "final", "kind": "rest", "duration_s": final_s})
    return plan


def queue_plan(sim: SimulatedADIS16405, plan: list[dict]) -> list[dict]:
    """Queue a plan on the sensor's hand; returns the steps with true start/end times and samples."""
    out = []
    for st in plan:
        t0 = sim.queue_end_s
        if st["kind"] == "track":
            sim.start_track(**st["track"])
        else:
            sim.hold_still(st["duration_s"])
        t1 = sim.queue_end_s
        out.append({"step": st["step"], "kind": st["kind"], "t_start_s": t0, "t_end_s": t1,
                    "start": sim.sample_at(t0), "end": sim.sample_at(t1)})
    return out


def simulate_session(seed: int = 0, tracks: int = 3, serial: str | None = None, *,
                     errors: SimErrors | None = None, saturating=(), returns_to_start=(),
                     warmup_s: float = 120.0, static_s: float = 30.0, attitude_s: float = 3.0,
                     track_s: float = 15.0, track_rest_s: float = 2.5, final_s: float = 5.0,
                     pauses: int = 0, pause_s: float = 1.5, drops=(), plan: list | None = None,
                     magnets=(), **sensor_kw) -> SimSession:
    """A paper-style session from power-on: warm-up (ambient -> 34 degC), static capture, attitude
    rest, ``tracks`` hand-moved tracks (rest, ~10 s motion, rest), final rest. Defaults: 203 s,
    about 166k samples. ``saturating`` / ``returns_to_start``: 1-based track numbers to make bad.
    ``pauses`` / ``pause_s``: the hand stops inside every track's motion (see
    :meth:`SimulatedADIS16405.start_track`). ``drops``: ``[(step, fraction, n_samples)]``: the
    link loses ``n_samples`` consecutive sample frames starting at ``fraction`` (0..1) of that
    step (a burst of drops, or a gap when long); the sensor keeps sampling, so seq and the
    timestamps show the hole, and the steps' sample indices count the frames received.
    ``magnets``: ``[(step name or true time s, field_world_gauss (3,), duration_s or None)]``: a
    magnet put near the bench at that step's start, for good when the duration is None
    (:meth:`SimulatedADIS16405.place_magnet`). Extra keyword arguments go to :class:`SimulatedADIS16405`."""
    sim = SimulatedADIS16405(seed, errors, serial=serial, **sensor_kw)
    if plan is None:  # else a caller's own schedule (e.g. a heater sweep's, sources/thermal_sessions.py)
        plan = session_plan(tracks, warmup_s=warmup_s, static_s=static_s, attitude_s=attitude_s, track_s=track_s,
                            track_rest_s=track_rest_s, final_s=final_s, saturating=saturating,
                            returns_to_start=returns_to_start, pauses=pauses, pause_s=pause_s)
    sched = queue_plan(sim, plan)
    for where, field_w, dur in magnets:  # a magnet near the bench: from a step's start (or a time), for dur_s or good
        st = next((x for x in sched if x["step"] == where), None) if isinstance(where, str) else None
        if isinstance(where, str) and st is None:
            raise ValueError(f"magnets: no step {where!r} in the session")
        sim.place_magnet(field_w, st["t_start_s"] if st is not None else float(where), dur)
    drop_at = {}
    for name, frac, cnt in drops:
        st = next((x for x in sched if x["step"] == name), None)
        if st is None:
            raise ValueError(f"drops: no step {name!r} in the session")
        k0 = st["start"] + int(round(float(frac) * (st["end"] - st["start"])))
        drop_at.setdefault(name, []).append((k0, k0 + int(cnt)))
    pieces, steps, step_bytes, truth_steps = [], [], [], []
    pos = 0
    kept = 0  # sample frames the host received so far (the index the events use)
    for st in sched:
        n = st["end"] - st["start"]
        assert sim.samples == st["start"]
        data, ends, is_sample, tr = sim.read_frames(n, return_truth=True)
        k_start = kept
        if st["step"] in drop_at:
            data, nlost = _drop_frames(data, ends, is_sample, st["start"], drop_at[st["step"]])
        else:
            nlost = 0
        kept += n - nlost
        pieces.append(data)
        step_bytes.append((pos, pos + len(data)))
        pos += len(data)
        steps.append({"step": st["step"], "kind": st["kind"], "start": k_start, "end": kept})
        ts = dict(steps[-1])
        ts.update(t_start_s=st["t_start_s"], t_end_s=st["t_end_s"])
        if nlost:
            ts.update(dropped=nlost, sensor_start=st["start"], sensor_end=st["end"])
        if n:
            ts.update(temp_c_mean=float(tr.temp_c.mean()), temp_c_end=float(tr.temp_c[-1]),
                      gyro_bias_mean_dps=(tr.gyro_bias_dps + tr.gyro_g_dps).mean(axis=0).tolist(),
                      max_rate_dps=float(np.abs(tr.rate_dps).max()),
                      R_start=_R_list(tr.quat[0]), R_end=_R_list(tr.quat[-1]))
        truth_steps.append(ts)
    truth = sim.truth()
    truth.steps = truth_steps
    return SimSession(b"".join(pieces), steps, truth, sim.info, step_bytes, sensor=sim)


def _drop_frames(data: bytes, ends: np.ndarray, is_sample: np.ndarray, k_first: int, spans) -> tuple[bytes, int]:
    """``data`` without the SAMPLE frames whose sample index (``k_first`` for the first) falls in
    any ``[k0, k1)`` of ``spans``; INFO frames stay. Returns (bytes, number of frames removed)."""
    starts = np.concatenate([[0], ends[:-1]])
    kidx = k_first + np.cumsum(is_sample) - 1
    lose = np.zeros(len(ends), bool)
    for k0, k1 in spans:
        lose |= is_sample & (kidx >= k0) & (kidx < k1)
    if not lose.any():
        return data, 0
    keep = np.repeat(~lose, (ends - starts).astype(np.int64))
    return np.frombuffer(data, np.uint8)[keep].tobytes(), int(lose.sum())


def simulate_many_pose(seed: int = 0, tracks: int = 30, serial: str | None = None, *, rest_s: float = 1.0,
                       motion_s: float = 3.0, static_s: float = 20.0, final_s: float = 2.0,
                       errors: SimErrors | None = None, **sensor_kw) -> SimSession:
    """A many-pose session (as imu_tk's users record): the unit already warm (34 degC, no warm-up
    step), a ``static_s`` static capture, then ``tracks`` short tracks, each a ``rest_s`` rest, a
    ``motion_s`` hand motion to a new orientation and a ``rest_s`` rest (so consecutive tracks share
    a ``2 rest_s`` still pose), and a final rest. Defaults: 30 tracks, 31 poses, 172 s. Extra keyword
    arguments go to :class:`SimulatedADIS16405` (e.g. ``nominal_rate_hz``, ``mag_field_gauss``)."""
    sensor_kw.setdefault("start_temp_c", REFERENCE_TEMP_C)
    return simulate_session(seed, tracks, serial, errors=errors, warmup_s=0.0, static_s=static_s, attitude_s=0.0,
                            track_s=motion_s + 2 * rest_s, track_rest_s=rest_s, final_s=final_s, **sensor_kw)


@dataclass
class HeldOut:
    """A stretch of motion of a simulated unit that no calibration saw: decoded samples and the
    true attitude at each (see :func:`held_out_motion`)."""

    t_s: np.ndarray  # (n,) bridge timestamps, s
    gyro_dps: np.ndarray  # (n, 3) as decoded
    quat: np.ndarray  # (n, 4) true attitude, body -> world
    temp_c: np.ndarray  # (n,) true temperature
    rate_dps: np.ndarray  # (n, 3) true body rate
    bias_dps: np.ndarray | None = None  # (n, 3) the true gyro bias at each sample: b(T) + wander + G f
    wander_dps: np.ndarray | None = None  # (n, 3) the bias wander alone


def held_out_motion(ses: SimSession, seed: int = 0, duration_s: float = 60.0, motion_s: float = 10.0,
                    rest_s: float = 2.5, continued: bool = False) -> HeldOut:
    """``duration_s`` of hand motion (tracks of ``motion_s`` between ``rest_s`` rests, drawn from
    ``seed`` and the session's own seed, never those of the session) by the same unit as ``ses``:
    its error set, rate, range, field and heater, starting warm at the session's last temperature;
    a fresh noise and bias-wander realisation (a later use of the unit).

    ``continued=True``: the same run of the unit instead, right after the session's last sample
    (a copy of the sensor as the session left it: its attitude, temperature, clocks, and its noise
    and bias-wander state carried on); the motion's profiles are still drawn from ``seed``, never
    the session's."""
    tr = ses.truth
    if continued:
        if ses.sensor is None:
            raise ValueError("continued=True needs the session's sensor (simulate_session keeps it)")
        sen = copy.deepcopy(ses.sensor)
        k0 = sen.samples
        per = motion_s + 2 * rest_s
        for j in range(max(1, int(round(duration_s / per)))):
            sen.start_track(motion_s=motion_s, rest_s=rest_s, seed=tr.seed + 7919 * (int(seed) + 1) + 104729 * (j + 1))
        n = sen.sample_at(sen.queue_end_s) - k0
        data, _, _, truth = sen.read_frames(n, return_truth=True)
        b = protocol.decode_bytes(data).batch
        return HeldOut(np.asarray(b.t_s, float), np.asarray(b.gyro_dps, float), truth.quat, truth.temp_c,
                       truth.rate_dps, truth.gyro_bias_dps + truth.gyro_g_dps, truth.gyro_wander_dps)
    sen = SimulatedADIS16405(tr.seed + 7919 * (int(seed) + 1), tr.errors, serial=tr.serial, range_dps=tr.range_dps,
                             smpl_prd=ses.info.smpl_prd, start_temp_c=float(ses.truth.steps[-1].get("temp_c_end", tr.target_temp_c))
                             if ses.truth.steps else tr.target_temp_c, target_temp_c=tr.target_temp_c,
                             warmup_tau_s=tr.warmup_tau_s, mag_dip_deg=tr.mag_dip_deg,
                             mag_field_gauss=float(np.linalg.norm(tr.mag_field_world_gauss)),
                             bias_wander_sigma_dps=tr.bias_wander_sigma_dps,
                             nominal_rate_hz=None if abs(tr.nominal_rate_hz - ses.info.nominal_rate_hz) < 1e-6
                             else tr.nominal_rate_hz, model=tr.sensor_model)
    per = motion_s + 2 * rest_s
    for _ in range(max(1, int(round(duration_s / per)))):
        sen.start_track(motion_s=motion_s, rest_s=rest_s)
    n = sen.sample_at(sen.queue_end_s)
    data, _, _, truth = sen.read_frames(n, return_truth=True)
    b = protocol.decode_bytes(data).batch
    return HeldOut(np.asarray(b.t_s, float), np.asarray(b.gyro_dps, float), truth.quat, truth.temp_c, truth.rate_dps,
                   truth.gyro_bias_dps + truth.gyro_g_dps, truth.gyro_wander_dps)
