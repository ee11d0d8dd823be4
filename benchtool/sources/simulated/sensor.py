"""The simulated ADIS16405 behind a bench bridge, with an operator's hand (:class:`SimulatedADIS16405`)."""

from __future__ import annotations

import math

import numpy as np

from ... import protocol
from ... import sensors
from ...sensors.model import DeviceInfo, SensorModel
from ..thermal_sim import HeaterProgram, ThermalPhysics, ThermalState
from .quat import _R2q, _q2R, _qconj, _qexp, _qmul, _rng, _rot_to_body, _rot_vec
from .physics import (BIAS_WANDER_TAU_S, CHUNK_SAMPLES, FIRMWARE, G0, GYRO_CLIP_FACTOR,
                      JITTER_US, LATENCY_US, MAG_DIP_DEG, MAG_FIELD_GAUSS, REFERENCE_TEMP_C, SUPPLY_NOISE_V,
                      SimErrors, TEMP_NOISE_C, TEMP_TAU_S, _UP)
from .hand import _Bumps, _Motion, _Segment, _plan_track
from .truth import SampleTruth, SimTruth, TrackTruth


# --- the sensor ------------------------------------------------------------------------------

class SimulatedADIS16405:
    """A stateful simulated ADIS16405 behind a bench bridge, with an operator's hand.

    ``advance(n)`` returns the next ``n`` samples as ``(seq, t_us, words)`` arrays (vectorised);
    ``read(n)`` the same as wire bytes, INFO frames included. The hand is a queue: each command
    starts when the previous queued one ends (or at the next sample if the queue is idle).

    ``model``: the sensor model simulated (its burst layout, scales, sample clock, PROD_ID and noise
    figures; default the ADIS16405), so a second model's captures come from the same physics.
    """

    def __init__(self, seed: int = 0, errors: SimErrors | None = None, *, serial: str | None = None,
                 range_dps: int = 300, smpl_prd: int = 0x0001, ambient_c: float | None = None,
                 start_temp_c: float | None = None, target_temp_c: float = REFERENCE_TEMP_C,
                 warmup_tau_s: float = TEMP_TAU_S, attitude: np.ndarray | None = None,
                 lever_arm_m: np.ndarray | None = None, mag_dip_deg: float = MAG_DIP_DEG,
                 mag_field_gauss: float = MAG_FIELD_GAUSS, bridge_t0_us: int | None = None, seq0: int = 0,
                 vibration_deg: float = 0.0, vibration_hz: float = 9.0,
                 bias_wander_sigma_dps: float | None = None,
                 bias_wander_tau_s: float = BIAS_WANDER_TAU_S, firmware: str = FIRMWARE,
                 info_period: int | None = None, nominal_rate_hz: float | None = None,
                 thermal: ThermalPhysics | None = None, heater: HeaterProgram | None = None,
                 model: SensorModel | None = None) -> None:
        self.model = s = model if model is not None else sensors.default()
        if range_dps not in s.gyro_dps_per_lsb:
            raise ValueError(f"gyro range must be one of {sorted(s.gyro_dps_per_lsb)} deg/s")
        self.seed = int(seed)
        self.errors = errors if errors is not None else SimErrors.random(seed)
        self.serial = serial if serial is not None else f"SIM-{self.seed:05d}"
        self.range_dps = int(range_dps)
        self.lsb_dps = s.gyro_dps_per_lsb[self.range_dps]
        self.info = DeviceInfo(s.product_id, smpl_prd, s.sens_avg_for_range(self.range_dps),
                                    0x0006, firmware, self.serial)
        self.info_frame = protocol.encode_info(self.info)
        # nominal_rate_hz: a rate the ADIS16405 cannot run at (tests of other IMUs' rates, e.g. 2 kHz);
        # the INFO frames still report smpl_prd
        self.nominal_rate_hz = s.nominal_rate_hz(smpl_prd) if nominal_rate_hz is None else float(nominal_rate_hz)
        self.info_period = int(info_period or round(self.nominal_rate_hz))
        e = self.errors
        self.sample_rate_hz = self.nominal_rate_hz * (1.0 + e.sensor_clock_ppm * 1e-6)
        self._bridge_k = 1.0 + e.bridge_clock_ppm * 1e-6
        self.sample_rate_bridge_hz = self.sample_rate_hz / self._bridge_k

        cfg = _rng(seed, 2)
        self.ambient_c = float(cfg.uniform(24.0, 28.0)) if ambient_c is None else float(ambient_c)
        self.start_temp_c = self.ambient_c if start_temp_c is None else float(start_temp_c)
        self.target_temp_c = float(target_temp_c)
        self.warmup_tau_s = float(warmup_tau_s)
        self.supply_v = float(cfg.uniform(4.97, 5.03))
        yaw, tilt_az, tilt = cfg.uniform(-np.pi, np.pi), cfg.uniform(-np.pi, np.pi), math.radians(cfg.uniform(0.0, 3.0))
        if attitude is None:
            q0 = _qmul(_qexp([0.0, 0.0, yaw]), _qexp([tilt * math.cos(tilt_az), tilt * math.sin(tilt_az), 0.0]))
        else:
            q0 = _R2q(attitude)
        direction = cfg.standard_normal(3)
        arm = direction / np.linalg.norm(direction) * cfg.uniform(0.03, 0.08)
        self.lever_arm_m = arm if lever_arm_m is None else np.asarray(lever_arm_m, float)
        t0 = int(cfg.integers(0, 1 << 32))
        self.bridge_t0_us = t0 if bridge_t0_us is None else int(bridge_t0_us)
        self.seq0 = int(seq0)
        dip = math.radians(mag_dip_deg)
        self.mag_dip_deg = float(mag_dip_deg)
        self.mag_field_world_gauss = mag_field_gauss * np.array([math.cos(dip), 0.0, -math.sin(dip)])
        self.vibration_deg = float(vibration_deg)
        self.vibration_hz = float(vibration_hz)
        vib_axis = cfg.standard_normal(3)
        self._vib_axis = vib_axis / np.linalg.norm(vib_axis)
        self._vib_phase = float(cfg.uniform(0, 2 * np.pi))

        self.gyro_noise_dps = s.arw_deg_per_sqrt_hr / 60.0 * math.sqrt(self.sample_rate_hz)
        self.accel_noise_g = s.accel_noise_g_rms
        self.mag_noise_gauss = s.mag_noise_gauss_rms
        self.bias_wander_sigma_dps = float(s.bias_stability_dps if bias_wander_sigma_dps is None
                                           else bias_wander_sigma_dps)
        self.bias_wander_tau_s = float(bias_wander_tau_s)

        # thermal physics (thermal_sim): bias(T) curve, scale tempco, reading lag, hysteresis;
        # the heater programme defaults to "heat to target_temp_c" with warmup_tau_s
        self.thermal = thermal if thermal is not None else ThermalPhysics.random(self.seed, e.gyro_tempco_dps_per_c)
        self.heater = heater if heater is not None else HeaterProgram.constant(self.target_temp_c, self.warmup_tau_s)
        self._thermal = ThermalState.start(self.thermal, self.heater, self.start_temp_c, 1.0 / self.sample_rate_hz)

        self._noise_rng = _rng(seed, 3)
        self._jitter_rng = _rng(seed, 4)
        self._wander_rng = _rng(seed, 5)
        self._wander = self._wander_rng.standard_normal(3) * self.bias_wander_sigma_dps  # stationary start
        self._k = 0  # samples generated
        self._segs: list[_Segment] = []
        self._moving = False
        self._q_idle = q0
        self.q_initial = q0
        self.tracks: list[TrackTruth] = []
        self.magnets: list = []  # [(t0_s, t1_s, field (3,) gauss, world frame)]: a magnet near the bench

    # --- clocks and state ------------------------------------------------------------------
    @property
    def samples(self) -> int:
        """Samples generated so far (= index of the next sample)."""
        return self._k

    @property
    def time_s(self) -> float:
        """True time (sensor time base, s since power-on) of the next sample."""
        return self._k / self.sample_rate_hz

    def sample_at(self, t_s: float) -> int:
        """Index of the first sample at or after true time ``t_s``."""
        return int(math.ceil(t_s * self.sample_rate_hz - 1e-7))

    @property
    def busy(self) -> bool:
        """True while queued hand motion (or a hold) has not finished at the next sample."""
        return bool(self._segs) and self._segs[-1].t1 > self.time_s

    @property
    def queue_end_s(self) -> float:
        """True time at which everything queued on the hand has finished."""
        return max(self.time_s, self._segs[-1].t1) if self._segs else self.time_s

    @property
    def attitude(self) -> np.ndarray:
        """Attitude (3x3, body -> world) at the end of the hand's queue (now, if idle)."""
        return _q2R(self._queue_q())

    def _queue_q(self) -> np.ndarray:
        return self._segs[-1].q1 if self._segs else self._q_idle

    def _append(self, seg_factory, duration: float) -> _Segment:
        seg = seg_factory(self.queue_end_s, duration, self._queue_q())
        self._segs.append(seg)
        return seg

    # --- the hand ----------------------------------------------------------------------------
    def hold_still(self, duration_s: float) -> float:
        """Queue a still rest of ``duration_s``; returns the true time at which it ends."""
        if duration_s < 0:
            raise ValueError("duration must be >= 0")
        return self._append(_Segment, duration_s).t1

    def place(self, attitude: np.ndarray) -> None:
        """Put the unit down in ``attitude`` (3x3 body -> world) at once, as between sessions.
        Not a physical motion (the gyro sees nothing): only allowed while the hand is idle."""
        if self.busy:
            raise RuntimeError("cannot place the unit while the hand has queued motion")
        self._segs.clear()
        self._q_idle = _R2q(attitude)
        if self._k == 0:
            self.q_initial = self._q_idle

    def turn(self, rotation_vector_deg, duration_s: float = 2.0) -> float:
        """Queue one smooth (raised-cosine rate) turn about a fixed body axis; returns its end time."""
        v = np.radians(np.asarray(rotation_vector_deg, float))
        ang = float(np.linalg.norm(v))
        axis = v / ang if ang > 0 else np.array([0.0, 0.0, 1.0])
        b = _Bumps(axis, [ang], [0.0], [duration_s])
        return self._append(lambda t0, d, q0: _Motion(t0, d, q0, b), duration_s).t1

    def place_magnet(self, field_world_gauss, start_s: float | None = None, duration_s: float | None = None) -> None:
        """A magnet (or iron) near the bench from true time ``start_s`` (default: the next sample)
        for ``duration_s`` (default: for good): its field, fixed in the world, adds to the Earth's
        at the sensor (the magnetometer reads it; nothing else changes)."""
        t0 = self.time_s if start_s is None else float(start_s)
        t1 = math.inf if duration_s is None else t0 + float(duration_s)
        self.magnets.append((t0, t1, np.asarray(field_world_gauss, float)))

    def start_track(self, *, motion_s: float = 10.0, rest_s: float = 2.5, rest_after_s: float | None = None,
                    saturating: bool = False, returns_to_start: bool = False, peak_dps: float = 250.0,
                    saturate_peak_dps: float | None = None, name: str | None = None,
                    seed: int | None = None, pauses: int = 0, pause_s: float = 1.5,
                    reverse_of: TrackTruth | None = None) -> TrackTruth:
        """Queue one hand-moved track: still rest, smooth large rotation, still rest.

        Normal tracks rotate 90-270 deg net with components about all axes and per-axis peak rate
        at most ``peak_dps``. ``saturating=True`` exceeds the range (per-axis peak
        ``saturate_peak_dps``, default 1.4 x range); ``returns_to_start=True`` goes out and comes
        back exactly (a "too small" rotation). The profile is drawn from ``seed`` (default: from
        the sensor's seed and the track's index), so it does not depend on when it is queued.
        ``pauses``: the hand stops that many times inside the motion, ``pause_s`` each (still:
        zero rate), splitting it into ``pauses + 1`` equal motions, each planned like a track.
        ``reverse_of``: an earlier track whose motion the hand undoes (its rates time-reversed and
        negated, ``motion_s`` its motion's): from that track's end attitude this one ends exactly
        where that one started (a large rotation back to a pose the session already has).
        """
        idx = len(self.tracks) + 1
        rest_after_s = rest_s if rest_after_s is None else rest_after_s
        sat_peak = self.range_dps * 1.4 if saturate_peak_dps is None else float(saturate_peak_dps)
        rng = _rng(self.seed if seed is None else seed, 6, idx if seed is None else 0)
        pauses = max(0, int(pauses))
        if reverse_of is not None:
            r = reverse_of.bumps
            span = reverse_of.t_motion_end_s - reverse_of.t_motion_start_s
            if abs(span - motion_s) > 1e-9:
                raise ValueError(f"undoing a {span:g} s motion takes {span:g} s, not {motion_s:g} s")
            bumps = _Bumps(r.axes, -r.theta, span - r.start - r.dur, r.dur)
        elif pauses:
            piece = (motion_s - pauses * pause_s) / (pauses + 1)
            if piece <= 0.5:
                raise ValueError(f"a {motion_s:g} s motion cannot hold {pauses} pause(s) of {pause_s:g} s")
            bumps = None
            for k in range(pauses + 1):
                b = _plan_track(rng, piece, peak_dps, saturating, returns_to_start, sat_peak)
                b = _Bumps(b.axes, b.theta, b.start + k * (piece + pause_s), b.dur)
                bumps = b if bumps is None else bumps + b
        else:
            bumps = _plan_track(rng, motion_s, peak_dps, saturating, returns_to_start, sat_peak)
        t_start = self.queue_end_s
        q_start = self._queue_q()
        self._append(_Segment, rest_s)
        mot = self._append(lambda t0, d, q0: _Motion(t0, d, q0, bumps), motion_s)
        end = self._append(_Segment, rest_after_s)
        tr = TrackTruth(
            name=name or f"track{idx}", index=idx, t_start_s=t_start, t_motion_start_s=mot.t0,
            t_motion_end_s=mot.t1, t_end_s=end.t1, start=self.sample_at(t_start),
            motion_start=self.sample_at(mot.t0), motion_end=self.sample_at(mot.t1), end=self.sample_at(end.t1),
            q_start=q_start, q_end=mot.q1, peak_rate_dps=bumps.peak_dps(motion_s),
            saturating=bool(saturating), returns_to_start=bool(returns_to_start), bumps=bumps)
        self.tracks.append(tr)
        return tr

    def _hand(self, t: np.ndarray):
        n = t.shape[0]
        q = np.empty((n, 4))
        q[:] = self._q_idle
        rate = np.zeros((n, 3))
        rdot = np.zeros((n, 3))
        self._moving = self.vibration_deg > 0
        for seg in self._segs:
            if seg.t0 > t[-1]:
                break
            i0 = int(np.searchsorted(t, seg.t0, "left"))
            i1 = int(np.searchsorted(t, seg.t1, "left"))
            if i1 > i0 and seg.kind != "hold":
                rate[i0:i1], rdot[i0:i1], q[i0:i1] = seg.eval(t[i0:i1] - seg.t0)
                self._moving = True
            elif i1 > i0:
                q[i0:i1] = seg.q0
            q[i1:] = seg.q1
        while self._segs and self._segs[0].t1 <= t[-1]:
            self._q_idle = self._segs.pop(0).q1
        if self.vibration_deg > 0:
            amp = math.radians(self.vibration_deg)
            om = 2 * np.pi * self.vibration_hz
            ph = om * t + self._vib_phase
            th, thd, thdd = amp * np.sin(ph), amp * om * np.cos(ph), -amp * om * om * np.sin(ph)
            u = self._vib_axis
            v = _qexp(th[:, None] * u)
            vc = _qconj(v)
            # body rate of R V: V^T w + u th'; its derivative V^T w' - (u th') x (V^T w) + u th''
            vw = _rot_vec(vc, rate)
            vwd = _rot_vec(vc, rdot)
            rate = vw + thd[:, None] * u
            rdot = vwd - np.cross(thd[:, None] * u, vw) + thdd[:, None] * u
            q = _qmul(q, v)
        return rate, rdot, q

    # --- generation --------------------------------------------------------------------------
    def advance(self, n: int, return_truth: bool = False):
        """Generate the next ``n`` samples: ``(seq u16, t_us u32 as int64, words (n, 12) uint16)``,
        plus a :class:`SampleTruth` if ``return_truth``."""
        n = int(n)
        parts = []
        while True:
            m = min(n, CHUNK_SAMPLES)
            parts.append(self._chunk(m, return_truth))
            n -= m
            if n <= 0:
                break
        if len(parts) == 1:
            return parts[0]
        seq = np.concatenate([p[0] for p in parts])
        t_us = np.concatenate([p[1] for p in parts])
        words = np.concatenate([p[2] for p in parts])
        if return_truth:
            return seq, t_us, words, SampleTruth.concat([p[3] for p in parts])
        return seq, t_us, words

    def _chunk(self, n: int, return_truth: bool):
        e = self.errors
        k = self._k + np.arange(n, dtype=np.int64)
        if n == 0:
            z3 = np.zeros((0, 3))
            empty = (np.zeros(0, np.uint16), np.zeros(0, np.int64), np.zeros((0, self.model.n_words), np.uint16))
            return empty + ((SampleTruth(k, np.zeros(0), z3, np.zeros((0, 4)), z3, z3, np.zeros(0), z3, z3,
                                         np.zeros(0), z3),)
                            if return_truth else ())
        t = k / self.sample_rate_hz
        rate, rdot, q = self._hand(t)

        # specific force (g): gravity reaction seen in the body + lever-arm acceleration
        r = self.lever_arm_m
        if self._moving:
            f = _rot_to_body(q, _UP) + (np.cross(rdot, r) + np.cross(rate, np.cross(rate, r))) / G0
            b_body = _rot_to_body(q, self.mag_field_world_gauss)
        else:  # still: one attitude for the whole chunk
            f = np.repeat(_rot_to_body(q[:1], _UP), n, axis=0)
            b_body = np.repeat(_rot_to_body(q[:1], self.mag_field_world_gauss), n, axis=0)

        if self.magnets:
            extra = np.zeros((n, 3))
            for m0, m1, field_w in self.magnets:
                extra[(t >= m0) & (t < m1)] += field_w
            if extra.any():
                b_body = b_body + _rot_to_body(q, extra)
        temp, temp_read, temp_mem = self._thermal.advance(t)
        th = self.thermal
        wander = self._wander_chunk(n)
        bias = e.gyro_bias_dps + th.curve_dps(temp) + th.hysteresis(temp, temp_mem) + wander
        g_term = f @ e.gyro_g_sensitivity_dps_per_g.T
        d_temp = (temp - REFERENCE_TEMP_C)[:, None]

        z = self._noise_rng.standard_normal((n, 11))
        w_true = np.degrees(rate)
        gyro = (w_true @ e.gyro_matrix.T + w_true * (th.scale_tempco_per_c * d_temp) + bias + g_term
                + self.gyro_noise_dps * z[:, 0:3])
        clip = self.range_dps * GYRO_CLIP_FACTOR
        gyro_lsb = np.rint(np.clip(gyro, -clip, clip) / self.lsb_dps)
        accel = (f @ e.accel_matrix.T + e.accel_bias_g + th.accel_tempco_g_per_c * d_temp
                 + self.accel_noise_g * z[:, 3:6])
        s = self.model
        accel_lsb = np.rint(np.clip(accel, -s.accel_range_g, s.accel_range_g) / s.accel_g_per_lsb)
        mag = b_body @ e.mag_soft_iron.T + e.mag_hard_iron_gauss + self.mag_noise_gauss * z[:, 6:9]
        mag_lsb = np.rint(mag / s.mag_gauss_per_lsb)
        temp_lsb = s.temp_c_to_lsb(temp_read + TEMP_NOISE_C * z[:, 9])
        supply_lsb = np.rint((self.supply_v + SUPPLY_NOISE_V * z[:, 10]) / s.supply_v_per_lsb)
        words = s.encode_burst(gyro_lsb, accel_lsb, mag_lsb, temp_lsb, supply_lsb)

        seq = ((self.seq0 + k) & 0xFFFF).astype(np.uint16)
        tb = (self.bridge_t0_us + LATENCY_US + t * (self._bridge_k * 1e6)
              + JITTER_US * self._jitter_rng.standard_normal(n))
        t_us = np.floor(tb).astype(np.int64) & 0xFFFFFFFF
        self._k += n
        if not return_truth:
            return seq, t_us, words
        return seq, t_us, words, SampleTruth(k, t, w_true, q, f, b_body, temp, bias, g_term, temp_read, wander)

    def _wander_chunk(self, n: int) -> np.ndarray:
        """First-order Gauss-Markov bias wander, exact discretisation ``y_k = phi y_(k-1) + q n_k``,
        vectorised in closed form over blocks short enough that ``phi**-L`` stays small."""
        if self.bias_wander_sigma_dps <= 0:
            return np.zeros((n, 3))
        a = 1.0 / (self.sample_rate_hz * self.bias_wander_tau_s)  # phi = exp(-a)
        qn = self.bias_wander_sigma_dps * math.sqrt(-math.expm1(-2.0 * a))
        x = self._wander_rng.standard_normal((n, 3))
        out = np.empty((n, 3))
        block = max(1, min(n, int(4.0 / a)))
        y = self._wander
        for i in range(0, n, block):
            xb = x[i:i + block]
            j = np.arange(xb.shape[0], dtype=float)[:, None]
            # y_k = phi^(k+1) y + q sum_(j<=k) phi^(k-j) x_j = phi^k (phi y + q cumsum(phi^-j x_j))
            acc = np.cumsum(np.exp(a * j) * xb, axis=0)
            yb = np.exp(-a * j) * (math.exp(-a) * y + qn * acc)
            out[i:i + block] = yb
            y = yb[-1]
        self._wander = y.copy()
        return out

    def read_frames(self, n: int, return_truth: bool = False):
        """The next ``n`` samples as wire bytes with INFO frames (one before every sample whose
        index is a multiple of ``info_period``, sample 0 included). Returns ``(data, ends,
        is_sample)``: the byte offset where each frame ends and whether it is a SAMPLE frame
        (plus the :class:`SampleTruth` if asked). Generated chunk by chunk (bounded memory)."""
        datas, ends, kinds, truths = [], [], [], []
        pos = 0
        n = int(n)
        while True:
            m = min(n, CHUNK_SAMPLES)
            r = self._frames_chunk(m, return_truth)
            datas.append(r[0])
            ends.append(r[1] + pos)
            kinds.append(r[2])
            pos += len(r[0])
            if return_truth:
                truths.append(r[3])
            n -= m
            if n <= 0:
                break
        if len(datas) == 1:
            out = (datas[0], ends[0], kinds[0])
            return out + ((truths[0],) if return_truth else ())
        out = (b"".join(datas), np.concatenate(ends), np.concatenate(kinds))
        return out + ((SampleTruth.concat(truths),) if return_truth else ())

    def _frames_chunk(self, n: int, return_truth: bool):
        k0 = self._k
        res = self._chunk(n, return_truth)
        seq, t_us, words = res[:3]
        sb = protocol.encode_samples(seq, t_us, words) if n else b""
        fb = protocol.SAMPLE_FRAME_BYTES
        p = self.info_period
        first = -(-k0 // p) * p
        cuts = list(range(first - k0, n, p))
        info = self.info_frame
        li = len(info)
        if not cuts:
            data = sb
        else:
            pieces, prev = [sb[: cuts[0] * fb]], cuts[0]
            for c in cuts[1:]:
                pieces += [info, sb[prev * fb: c * fb]]
                prev = c
            pieces += [info, sb[prev * fb:]]
            data = b"".join(pieces)
        cuts_a = np.asarray(cuts, np.int64)
        kind = np.ones(n + len(cuts), bool)
        kind[cuts_a + np.arange(len(cuts))] = False  # INFO j comes right before sample cuts[j]
        ends = np.cumsum(np.where(kind, fb, li))
        return (data, ends, kind) + ((res[3],) if return_truth else ())

    def read(self, n: int) -> bytes:
        """The next ``n`` samples as wire bytes (SAMPLE frames with INFO frames interleaved)."""
        return self.read_frames(n)[0]

    # --- truth -------------------------------------------------------------------------------
    def truth(self) -> SimTruth:
        return SimTruth(
            sensor_model=self.model, seed=self.seed, serial=self.serial, errors=self.errors, range_dps=self.range_dps,
            nominal_rate_hz=self.nominal_rate_hz, sample_rate_hz=self.sample_rate_hz,
            sample_rate_bridge_hz=self.sample_rate_bridge_hz, bridge_t0_us=self.bridge_t0_us, seq0=self.seq0,
            gyro_noise_dps=self.gyro_noise_dps, accel_noise_g=self.accel_noise_g,
            mag_noise_gauss=self.mag_noise_gauss, bias_wander_sigma_dps=self.bias_wander_sigma_dps,
            bias_wander_tau_s=self.bias_wander_tau_s, ambient_c=self.ambient_c,
            start_temp_c=self.start_temp_c, target_temp_c=self.target_temp_c,
            warmup_tau_s=self.warmup_tau_s, lever_arm_m=self.lever_arm_m,
            mag_field_world_gauss=self.mag_field_world_gauss, mag_dip_deg=self.mag_dip_deg,
            supply_v=self.supply_v, q_initial=self.q_initial, vibration_deg=self.vibration_deg,
            vibration_hz=self.vibration_hz, tracks=list(self.tracks),
            thermal={**self.thermal.to_dict(), "heater": self.heater.to_dict()})
