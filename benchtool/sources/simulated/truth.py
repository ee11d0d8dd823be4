"""Truth records of a simulated unit: per track, per sample and for the whole session."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ... import sensors
from .quat import _q2R, _qconj, _qlog, _qmul
from .physics import (FIRMWARE, GYRO_CLIP_FACTOR, JITTER_US, LATENCY_US, REFERENCE_TEMP_C, SimErrors,
                      TEMP_NOISE_C)
from .hand import _Bumps


# --- truth records ---------------------------------------------------------------------------

def _R_list(q: np.ndarray) -> list:
    return _q2R(q).tolist()


@dataclass
class TrackTruth:
    """One queued hand-moved track: rest, motion, rest (times in true sensor seconds)."""

    name: str
    index: int  # 1-based count of tracks queued on this sensor
    t_start_s: float
    t_motion_start_s: float
    t_motion_end_s: float
    t_end_s: float
    start: int  # sample indices: first sample at or after each time
    motion_start: int
    motion_end: int
    end: int
    q_start: np.ndarray
    q_end: np.ndarray
    peak_rate_dps: np.ndarray
    saturating: bool
    returns_to_start: bool
    bumps: _Bumps = field(repr=False)

    @property
    def R_start(self) -> np.ndarray:
        return _q2R(self.q_start)

    @property
    def R_end(self) -> np.ndarray:
        return _q2R(self.q_end)

    @property
    def rotation_vector_deg(self) -> np.ndarray:
        """Rotation from the start rest to the end rest, in the start body frame:
        ``R_end = R_start @ exp([rotation_vector]x)``."""
        return np.degrees(_qlog(_qmul(_qconj(self.q_start), self.q_end)))

    @property
    def angle_deg(self) -> float:
        return float(np.linalg.norm(self.rotation_vector_deg))

    def to_dict(self) -> dict:
        return {
            "step": self.name,
            "index": self.index,
            "start": self.start,
            "motion_start": self.motion_start,
            "motion_end": self.motion_end,
            "end": self.end,
            "t_start_s": self.t_start_s,
            "t_motion_start_s": self.t_motion_start_s,
            "t_motion_end_s": self.t_motion_end_s,
            "t_end_s": self.t_end_s,
            "rotation_vector_deg": self.rotation_vector_deg.tolist(),
            "angle_deg": self.angle_deg,
            "R_start": _R_list(self.q_start),
            "R_end": _R_list(self.q_end),
            "peak_rate_dps": self.peak_rate_dps.tolist(),
            "saturating": bool(self.saturating),
            "returns_to_start": bool(self.returns_to_start),
            "bump_axes": self.bumps.axes.tolist(),
            "bump_angles_deg": np.degrees(self.bumps.theta).tolist(),
            "bump_start_s": (self.bumps.start + (self.t_motion_start_s - self.t_start_s)).tolist(),
            "bump_duration_s": self.bumps.dur.tolist(),
        }


@dataclass
class SampleTruth:
    """True state at each generated sample (from ``advance(n, return_truth=True)``)."""

    index: np.ndarray  # (n,) sample index
    t_s: np.ndarray  # (n,) true time since power-on (sensor time base, s)
    rate_dps: np.ndarray  # (n, 3) true body rate
    quat: np.ndarray  # (n, 4) attitude [w, x, y, z], body -> world
    specific_force_g: np.ndarray  # (n, 3) body frame
    mag_body_gauss: np.ndarray  # (n, 3) true field in the body frame
    temp_c: np.ndarray  # (n,) true (die) temperature
    gyro_bias_dps: np.ndarray  # (n, 3) bias34 + curve(T_die) + hysteresis + wander (thermal_sim)
    gyro_g_dps: np.ndarray  # (n, 3) G f
    temp_read_c: np.ndarray  # (n,) the reading's (lagged) temperature before noise and quantisation
    gyro_wander_dps: np.ndarray  # (n, 3) the bias wander alone

    @property
    def R(self) -> np.ndarray:
        return _q2R(self.quat)

    @classmethod
    def concat(cls, parts: list["SampleTruth"]) -> "SampleTruth":
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__))


@dataclass
class SimTruth:
    """Everything the simulator knows about the unit and the session (``to_dict`` for TOML)."""

    seed: int
    serial: str
    errors: SimErrors
    range_dps: int
    nominal_rate_hz: float
    sample_rate_hz: float
    sample_rate_bridge_hz: float
    bridge_t0_us: int
    seq0: int
    gyro_noise_dps: float
    accel_noise_g: float
    mag_noise_gauss: float
    bias_wander_sigma_dps: float
    bias_wander_tau_s: float
    ambient_c: float
    start_temp_c: float
    target_temp_c: float
    warmup_tau_s: float
    lever_arm_m: np.ndarray
    mag_field_world_gauss: np.ndarray
    mag_dip_deg: float
    supply_v: float
    q_initial: np.ndarray
    vibration_deg: float
    vibration_hz: float
    tracks: list = field(default_factory=list)  # [TrackTruth]
    steps: list = field(default_factory=list)  # [dict] (filled by simulate_session)
    thermal: dict = field(default_factory=dict)  # ThermalPhysics.to_dict() + the heater programme
    sensor_model: object = None  # the SensorModel simulated (None: the default, the ADIS16405)

    def to_dict(self) -> dict:
        e = self.errors
        s = self.sensor_model or sensors.default()
        d = {
            "model": s.name,
            "simulator": FIRMWARE,
            "seed": int(self.seed),
            "serial": self.serial,
            "convention": "w_meas = (I + diag(scale) + cross) w_true + bias_dps + tempco (T - 34) + wander"
                          " + G f + noise; R body->world, world x north y west z up",
            "gyro": {
                "range_dps": int(self.range_dps),
                "lsb_dps": s.gyro_dps_per_lsb[self.range_dps],
                "clip_dps": self.range_dps * GYRO_CLIP_FACTOR,
                "reference_temp_c": REFERENCE_TEMP_C,
                "bias_dps": e.gyro_bias_dps.tolist(),
                "tempco_dps_per_c": e.gyro_tempco_dps_per_c.tolist(),
                "scale": e.gyro_scale.tolist(),
                "cross": e.gyro_cross.tolist(),
                "g_sensitivity_dps_per_g": e.gyro_g_sensitivity_dps_per_g.tolist(),
                "arw_deg_per_sqrt_hr": s.arw_deg_per_sqrt_hr,
                "noise_density_dps_per_sqrt_hz": s.arw_deg_per_sqrt_hr / 60.0,
                "noise_dps": self.gyro_noise_dps,
                "bias_wander_sigma_dps": self.bias_wander_sigma_dps,
                "bias_wander_tau_s": self.bias_wander_tau_s,
            },
            "accel": {
                "lsb_g": s.accel_g_per_lsb,
                "bias_g": e.accel_bias_g.tolist(),
                "scale": e.accel_scale.tolist(),
                "cross": e.accel_cross.tolist(),
                "noise_g": self.accel_noise_g,
                "lever_arm_m": self.lever_arm_m.tolist(),
            },
            "mag": {
                "lsb_gauss": s.mag_gauss_per_lsb,
                "field_gauss": float(np.linalg.norm(self.mag_field_world_gauss)),
                "dip_deg": self.mag_dip_deg,
                "field_world_gauss": self.mag_field_world_gauss.tolist(),
                "hard_iron_gauss": e.mag_hard_iron_gauss.tolist(),
                "soft_iron": e.mag_soft_iron.tolist(),
                "noise_gauss": self.mag_noise_gauss,
            },
            "temperature": {
                "ambient_c": self.ambient_c,
                "start_c": self.start_temp_c,
                "target_c": self.target_temp_c,
                "tau_s": self.warmup_tau_s,
                "sensor_noise_c": TEMP_NOISE_C,
            },
            "clock": {
                "nominal_rate_hz": self.nominal_rate_hz,
                "sample_rate_hz": self.sample_rate_hz,
                "sensor_ppm": e.sensor_clock_ppm,
                "bridge_ppm": e.bridge_clock_ppm,
                "sample_rate_bridge_hz": self.sample_rate_bridge_hz,
                "bridge_t0_us": int(self.bridge_t0_us),
                "jitter_us": JITTER_US,
                "latency_us": LATENCY_US,
                "seq0": int(self.seq0),
            },
            "supply": {"supply_v": self.supply_v, "aux_v": 0.0},
            "motion": {
                "R_initial": _R_list(self.q_initial),
                "vibration_deg": self.vibration_deg,
                "vibration_hz": self.vibration_hz,
            },
        }
        if self.tracks:
            d["tracks"] = [t.to_dict() for t in self.tracks]
        if self.steps:
            d["steps"] = [dict(s) for s in self.steps]
        if self.thermal:
            d["thermal"] = dict(self.thermal)
        return d
