"""From a SampleBatch and its Segments to :class:`~benchtool.fit.common.FitData`: the stages
:meth:`FitData.from_batch <benchtool.fit.common.FitData.from_batch>` runs, in the order the data
flow through them, each usable (and tested) alone:

1. :func:`session_arrays`: the segmenter's view of the batch as arrays (units converted once, the
   warm-up never) and the segments in the view's indices, handed over once by
   :meth:`benchtool.segment.Segments.for_fit`;
2. :func:`static_statistics`: the static capture's gyro mean and noise (per-sample sigma, white-noise
   density), and :func:`bias_instability` (the datasheet's, the recording's own, or the one given);
3. :func:`rest_means`: every rest's mean vectors and the noise of those means;
4. :func:`calibrate_references`: the reference sensors calibrated from the rests
   (:mod:`benchtool.fit.reference`: magnetometer hard/soft iron, accelerometer bias or
   bias/scale/misalignment), applied to the rests' means;
5. :func:`rest_data`: every rest's Wahba attitude and its covariance (:mod:`benchtool.attitude`);
6. :func:`track_data`: per track the samples to integrate, the reference rotation between its rests
   and the track checks; then :func:`check_rotations` (the gyro's rotation of each track).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import BenchtoolError
from .. import attitude as att
from .. import so3
from ..batch import SampleBatch
from ..segment import Segments
from .. import sensors
from . import reference as refcal
from .common import (ACCEL_SCALE_MIN_POSES, MIN_FIELD_GAUSS, NO_ONE_FIELD, FitData, accel_allowance, first_names,
                     NoiseStats, RestData, StaticData, TrackData, _std, measured_bias_instability_dps, noise_density,
                     rotations)


@dataclass
class SessionArrays:
    """The arrays of the segmenter's view of a batch (units converted once, the warm-up never) and
    the segments moved into the view's indices; ``offset`` moves a view index back into the batch
    (the fit's results carry absolute slices)."""

    segments: Segments
    offset: int
    t_s: np.ndarray
    gyro_dps: np.ndarray
    accel_g: np.ndarray
    mag_gauss: np.ndarray
    temp_c: np.ndarray
    seq: np.ndarray
    t_us: np.ndarray
    fs: float  # sample rate (Hz)
    sensor: object = sensors.default()  # the batch's SensorModel (None: an imported recording's other IMU)


def session_arrays(batch: SampleBatch, segments: Segments) -> SessionArrays:
    """The arrays every later stage reads, computed once (``t_s`` is not cached by the batch)."""
    seg = segments
    fs = seg.sample_rate_hz if np.isfinite(seg.sample_rate_hz) else 1e6 / float(np.median(np.diff(batch.t_us)))
    off, src, seg = seg.for_fit(batch)
    return SessionArrays(seg, off, src.t_s, src.gyro_dps, src.accel_g, src.mag_gauss, src.temp_c, src.seq, src.t_us,
                         fs, getattr(batch, "sensor", None))


def static_statistics(x: SessionArrays) -> tuple[NoiseStats, StaticData]:
    """The static capture's noise (gyro, accelerometer, field) and its gyro mean with the mean's sigma."""
    t, g, a, m, fs = x.t_s, x.gyro_dps, x.accel_g, x.mag_gauss, x.fs
    st = x.segments.static
    off = x.offset
    gs = g[st]
    nst = gs.shape[0]
    if nst < 10:
        raise BenchtoolError("the static capture is too short")
    # accel and field noise only size the (small) reference-noise term: 8192 samples are plenty
    sa_ = slice(st.start, min(st.stop, st.start + 8192))
    noise = NoiseStats(_std(gs), noise_density(gs, fs), _std(a[sa_]), noise_density(a[sa_], fs), _std(m[sa_]),
                       noise_density(m[sa_], fs))
    dur_st = float(t[st.stop - 1] - t[st.start]) + 1.0 / fs
    static = StaticData(slice(st.start + off, st.stop + off), nst, dur_st, float(0.5 * (t[st.start] + t[st.stop - 1])),
                        gs.mean(axis=0),
                        noise.gyro_density_dps_rthz / math.sqrt(dur_st), float(np.mean(x.temp_c[st])))
    return noise, static


def bias_instability(batch: SampleBatch, static_gyro_dps: np.ndarray, fs: float,
                     given_dps: float | None) -> tuple[float, str, list]:
    """(in-run bias instability °/s, where it comes from, notes): the value given as is, else for an
    imported recording (another IMU) the one measured on its static capture, else the datasheet
    figure of the batch's sensor (the ADIS16405's when it names none)."""
    notes = []
    bias_instability_dps = given_dps
    if bias_instability_dps is None:
        if getattr(batch, "is_physical", False):
            bi, why = measured_bias_instability_dps(static_gyro_dps, fs)
            bias_instability_dps = bi
            bi_source = f"measured: {why}"
            notes.append(f"in-run bias instability of this IMU: {why} (imported IMU, no datasheet figure here: "
                         f"give your IMU's with --bias-instability)")
        else:
            sensor = getattr(batch, "sensor", None) or sensors.default()
            bias_instability_dps = sensor.bias_stability_dps
            bi_source = f"{sensor.name} datasheet"
    else:
        bias_instability_dps = float(bias_instability_dps)
        if not (math.isfinite(bias_instability_dps) and bias_instability_dps >= 0.0):
            raise BenchtoolError(f"bias instability {bias_instability_dps:g} °/s: must be a finite number >= 0")
        bi_source = "given (--bias-instability)"
        notes.append(f"in-run bias instability {bias_instability_dps:g} °/s as given (--bias-instability)")
    return bias_instability_dps, bi_source, notes


@dataclass
class RestMeans:
    """Every rest's mean vectors (rows in the order of ``items``) and the per-axis noise of the means."""

    items: list  # [(name, slice in the view, owner track index or None)], the static capture first
    duration_s: np.ndarray
    accel_g: np.ndarray  # (n, 3) raw means
    mag_gauss: np.ndarray
    gyro_dps: np.ndarray
    accel_sigma_g: np.ndarray  # (n,) noise of the mean, per axis
    mag_sigma_gauss: np.ndarray
    have_mag: bool  # the magnetometer reads a field (else every track is gravity only)


def rest_means(x: SessionArrays, noise: NoiseStats) -> RestMeans:
    """The means of the static capture, of every track's rests and of the other still steps."""
    seg, t, fs = x.segments, x.t_s, x.fs
    items = [("static", seg.static, None)]
    for k, ts in enumerate(seg.tracks):
        if ts.rest_before is not None:
            items.append((f"{ts.name}.start", ts.rest_before, k))
        if ts.rest_after is not None:
            items.append((f"{ts.name}.end", ts.rest_after, k))
    items += [(name, sl, None) for name, sl in seg.extra_rests if sl.stop - sl.start >= 2]
    dur = np.array([float(t[sl.stop - 1] - t[sl.start]) + 1.0 / fs for _, sl, _ in items])
    am, mm, gm = _interval_means([x.accel_g, x.mag_gauss, x.gyro_dps], [sl for _, sl, _ in items])
    # a unit whose magnetometer reads (nearly) nothing: gravity-only references
    have_mag = bool(np.median(np.linalg.norm(mm, axis=1)) > MIN_FIELD_GAUSS)
    acc_d = float(np.sqrt(np.mean(noise.accel_density_g_rthz ** 2)))
    mag_d = float(np.sqrt(np.mean(noise.mag_density_gauss_rthz ** 2)))
    return RestMeans(items, dur, am, mm, gm, acc_d / np.sqrt(dur), mag_d / np.sqrt(dur), have_mag)


@dataclass
class ReferenceCalibration:
    """The reference sensors' self-calibration and the rests' means it corrected."""

    accel_g: np.ndarray  # (n, 3) calibrated rest means
    mag_gauss: np.ndarray
    accel_sys_sigma_g: float  # per-axis allowance for the accelerometer's remaining systematic errors
    n_poses: int  # distinct rest orientations
    mag_cal: refcal.MagCalibration | None = None
    accel_cal: refcal.AccelCalibration | None = None
    report: dict = field(default_factory=dict)  # FitData.calibration
    notes: list = field(default_factory=list)
    allowance_source: str = ""  # where accel_sys_sigma_g comes from
    # the part of accel_sys_sigma_g that the calibration's parameter covariance (accel_cal.cov) does
    # not describe: what the 3d fit shares by orientation beside that covariance; None: all of it
    accel_shared_sigma_g: float | None = None
    # tracks whose rests are not in the session's one field (name -> why): left out of the
    # magnetometer's calibration, gravity only (:func:`field_changes`)
    mag_disturbed: dict = field(default_factory=dict)
    in_field: np.ndarray | None = None  # the rests (``RestMeans.items``) in the one field, when some are not


def calibrate_references(x: SessionArrays, means: RestMeans, *, calibrate_mag: bool = True,
                         calibrate_accel: bool = True, accel_model: str = "auto",
                         accel_sys_sigma_g: float | None = None, mag_rel_tol: float = 0.01,
                         mag_dip_tol_deg: float = 0.5) -> ReferenceCalibration:
    """The magnetometer (hard and soft iron, :func:`_calibrate_mag`), then the accelerometer
    (:func:`_calibrate_accel`), each applied to the rests' means. The accelerometer's systematic
    allowance (``accel_sys_sigma_g`` None) is the batch's sensor model's
    (:func:`benchtool.fit.common.accel_allowance`; the wide one for an imported IMU, said in the
    notes) until a calibration from many poses measures its own.

    The magnetometer's ellipsoid is one field's: the tracks whose rests do not read the session's
    field (:func:`field_changes`: a magnet put near the bench, for a while or for good) are left
    out of it and the calibration redone without them; those tracks go gravity only
    (``mag_disturbed``), their rests' dip leaves the accelerometer's calibration, and a note says
    where the field changed and what was done. When the tracks of the one field alone do not
    calibrate the magnetometer, every track is gravity only, and the note says so. A track the
    session kept gravity-only (:attr:`benchtool.segment.TrackSegment.kept_gravity_only`) is never
    in the magnetometer's calibration."""
    kw = dict(calibrate_mag=calibrate_mag, calibrate_accel=calibrate_accel, accel_model=accel_model,
              accel_sys_sigma_g=accel_sys_sigma_g, mag_dip_tol_deg=mag_dip_tol_deg)
    tol = dict(rel_tol=mag_rel_tol, dip_tol_deg=mag_dip_tol_deg)
    # the tracks the session kept gravity-only (a magnetic disturbance seen there): never in the ellipsoid
    kept = {ts.name: f"kept gravity-only by {ts.kept_gravity_only}" for ts in x.segments.tracks if ts.kept_gravity_only}
    rc = _references(x, means, kept, None, **kw)
    if rc.mag_cal is None:
        return rc
    found, in_field, fld = _field_check(x, means, rc, **tol)
    if not found:
        return rc
    # not one field. A fit through two fields bends every rest's |B| and dip, so which tracks share
    # the one field is judged from fits without the parts a magnet makes: a block of tracks from
    # the start or to the end (a magnet that came, or went, and stayed so), or one track (a
    # magnet for a while); the one that leaves the most tracks in one field wins
    names = [ts.name for ts in x.segments.tracks]
    n = len(names)
    cands = [names[:j] for j in range(1, n)] + [names[j:] for j in range(1, n)] + [[k] for k in names]
    score = lambda f: (n - len(f), -sum(v for _, v in f.values()))  # noqa: E731
    best = (score(found), found, in_field)
    for c in cands:  # the magnetometer refitted alone (the accelerometer's calibration holds: the
        # field's dip cannot bend it, :func:`benchtool.fit.reference.accel_bias_from_rests`)
        r = ReferenceCalibration(rc.accel_g, means.mag_gauss, rc.accel_sys_sigma_g, rc.n_poses)
        _calibrate_mag(r, x, means, dict.fromkeys(c, "") | kept, sigmas=False)
        if r.mag_cal is None:
            continue
        if rc.accel_cal is not None:
            r.mag_gauss = rc.accel_cal.apply_mag(r.mag_gauss)
        f, i, _ = _field_check(x, means, r, **tol)
        if score(f) > best[0]:
            best = (score(f), f, i)
    # then the calibration without the tracks the best found, until those stay the same
    _, found, in_field = best
    left: dict = {}
    for _ in range(4):
        left = {k: why for k, (why, _) in found.items()} | kept
        rc = _references(x, means, left, in_field, **kw)
        if rc.mag_cal is None:  # the one field's tracks alone do not calibrate the magnetometer
            rc.mag_disturbed = {k: "the field changed during the session and the magnetometer is not calibrated"
                                for k in names}
            rc.notes.append(f"{NO_ONE_FIELD} (a magnet near the bench?): every track gravity only")
            return rc
        found, in_field, fld = _field_check(x, means, rc, **tol)
        if all(k in left for k in found):
            break
    rc.mag_disturbed = {k: why for k, (why, _) in found.items()}
    rc.notes.append(_field_note(x, means, left, rc.mag_disturbed, in_field, fld))
    return rc


def _field_note(x: SessionArrays, means: RestMeans, left: dict, disturbed: dict, in_field: np.ndarray,
                fld: tuple) -> str:
    """One line: where the field changed, by how much, whether it stayed, and what was done."""
    B, D, B0, D0 = fld
    n_in = len([ts for ts in x.segments.tracks if ts.name not in left])
    order = sorted(range(len(means.items)), key=lambda i: means.items[i][1].start)
    m = in_field[order]
    flips = np.flatnonzero(m[1:] != m[:-1]) + 1
    out = ~in_field
    sgn = -1.0 if len(flips) == 1 and m[-1] else 1.0  # changed once: after minus before, else off minus on
    by = (f"|B| {sgn * (np.median(B[out]) - B0) * 1e3:+.0f} mgauss, dip {sgn * (np.median(D[out]) - D0):+.1f}°"
          if out.any() else "its rests disagree")
    go = f"{first_names(disturbed)} gravity only"
    if len(flips) == 1:  # changed once, and stayed
        at = means.items[order[flips[0]]][0]
        side = "after" if m[-1] else "before"
        return (f"the field changed at {at} and stayed ({by}: a magnet left near the bench?): magnetometer "
                f"calibrated on the {n_in} tracks {side} it; {go}")
    return (f"the field differed at some rests ({by}: a magnet near the bench for a while?): {go}; "
            f"magnetometer calibrated on the other {n_in} tracks")


def _references(x: SessionArrays, means: RestMeans, left_out: dict, in_field, *, calibrate_mag: bool,
                calibrate_accel: bool, accel_model: str, accel_sys_sigma_g: float | None,
                mag_dip_tol_deg: float) -> ReferenceCalibration:
    """One pass of :func:`calibrate_references`: the tracks ``left_out`` not in the magnetometer's
    fit, the dips of the rests ``in_field`` (a mask over ``means.items``; all when None) alone in
    the accelerometer's."""
    sys_g, _, source = accel_allowance(x.sensor)
    rc = ReferenceCalibration(means.accel_g, means.mag_gauss,
                              sys_g if accel_sys_sigma_g is None else float(accel_sys_sigma_g), 0)
    rc.allowance_source = source if accel_sys_sigma_g is None else "given"
    if not means.have_mag:
        rc.notes.append(f"no magnetic field measured (|B| < {MIN_FIELD_GAUSS} gauss): every track gravity only")
    if calibrate_mag and means.have_mag:
        _calibrate_mag(rc, x, means, left_out)
    rc.in_field = in_field if rc.mag_cal is not None else None
    _calibrate_accel(rc, means, calibrate_accel, accel_model, accel_sys_sigma_g, mag_dip_tol_deg, rc.in_field,
                     x.sensor)
    if accel_sys_sigma_g is None and rc.accel_cal is not None:
        rc.allowance_source = (f"measured: {rc.accel_cal.n_poses} poses" if rc.accel_cal.level == "full" else
                               f"measured ({rc.accel_cal.n_poses} poses), at least the misalignment's ({source})")
    if accel_sys_sigma_g is None and source.startswith("wide") and (rc.accel_cal is None or rc.accel_cal.level != "full"):
        rc.notes.append(f"accelerometer systematic allowance {rc.accel_sys_sigma_g * 1e3:.1f} mg per axis at each rest "
                        f"({source})")
    rc.report["n_poses"] = rc.n_poses
    return rc


def _calibrate_mag(rc: ReferenceCalibration, x: SessionArrays, means: RestMeans, left_out=(),
                   sigmas: bool = True) -> None:
    """Hard and soft iron from the field's samples where the attitude changes (the tracks, rests
    included, but those ``left_out``: another field's): a long static capture is one orientation
    and would swamp them if sampled uniformly in time."""
    m = x.mag_gauss
    lo = min(sl.start for _, sl, _ in means.items)
    hi = max(sl.stop for _, sl, _ in means.items)
    spans = [(ts.rest_before or ts.motion or ts.rest_after, ts.rest_after or ts.motion or ts.rest_before)
             for ts in x.segments.tracks if ts.name not in left_out]
    spans = [(a0.start, a1.stop) for a0, a1 in spans if a0 is not None and a1 is not None]
    n_span = sum(b - a for a, b in spans)
    if n_span >= 100:
        step = max(1, n_span // 5000)
        mfit = np.concatenate([m[a:b:step] for a, b in spans])
    elif left_out:  # too little of the one field's data left
        mfit = m[:0]
    else:
        mfit = m[lo:hi:max(1, (hi - lo) // 5000)]
    mc = refcal.mag_ellipsoid_fit(mfit, sigmas=sigmas)
    rc.report["mag_calibration"] = mc.to_dict()
    if left_out:
        rc.report["mag_calibration"]["tracks_left_out"] = list(left_out)
    if mc.ok:
        rc.mag_cal = mc
        rc.mag_gauss = mc.apply(rc.mag_gauss)
        rc.notes.append(f"magnetometer self-calibrated: hard iron {np.round(mc.hard_iron_gauss * 1e3, 1).tolist()} mgauss, "
                        f"soft iron within {np.abs(mc.soft_inv - np.eye(3)).max() * 100:.1f} %")
    else:
        rc.notes.append(f"magnetometer not self-calibrated: {mc.reason}")


def field_changes(x: SessionArrays, means: RestMeans, refs: ReferenceCalibration, *, rel_tol: float = 0.01,
                  dip_tol_deg: float = 0.5, nsigma: float = 5.0) -> dict:
    """The tracks whose rests do not read the session's one field: {track name: why}.

    The one field is the one (|B| and dip, from the calibrated means) that most tracks' two rests
    agree with (then most rests), within :func:`benchtool.attitude.magnetic_consistency`'s limits:
    ``nsigma`` times the noise and the floors ``rel_tol`` of |B| and ``dip_tol_deg``. A track
    counts when either rest is off that field, or its two rests disagree with each other. A magnet
    near the bench for a while, or left there for good, so leaves only the tracks of one field in
    the magnetometer's calibration, whichever part of the session is the longer."""
    found, _, _ = _field_check(x, means, refs, rel_tol=rel_tol, dip_tol_deg=dip_tol_deg, nsigma=nsigma)
    return {k: why for k, (why, _) in found.items()}


def _field_check(x: SessionArrays, means: RestMeans, refs: ReferenceCalibration, *, rel_tol: float = 0.01,
                 dip_tol_deg: float = 0.5, nsigma: float = 5.0) -> tuple[dict, np.ndarray | None, tuple | None]:
    """:func:`field_changes` as {track name: (why, how far off: the largest difference over its
    limit)}, the mask of the rests (``means.items``) in the one field (None: no field), and
    (every rest's |B| gauss, dip °, the one field's |B| and dip)."""
    if refs.mag_cal is None or len(means.items) < 2:
        return {}, None, None
    # as :func:`benchtool.attitude.rest_attitudes` has them (|B|, dip and their sigmas), without the attitudes
    sa = np.sqrt(means.accel_sigma_g ** 2 + refs.accel_sys_sigma_g ** 2)
    a, m = np.asarray(refs.accel_g, float), np.asarray(refs.mag_gauss, float)
    gn, B = np.linalg.norm(a, axis=1), np.linalg.norm(m, axis=1)
    D = np.degrees(np.arcsin(np.clip(-(a * m).sum(axis=1) / (gn * B), -1.0, 1.0)))
    sB = np.asarray(means.mag_sigma_gauss, float)
    sD = np.degrees(np.hypot(sa / gn, sB / B))

    def lim_B(i, j):  # how far two rests' |B| may differ (gauss), as magnetic_consistency has it
        return np.maximum(nsigma * np.hypot(sB[i], sB[j]), rel_tol * 0.5 * (B[i] + B[j]))

    def lim_D(i, j):  # ... and their dips (deg)
        return np.maximum(nsigma * np.hypot(sD[i], sD[j]), dip_tol_deg)

    r, c = np.arange(len(B))[:, None], np.arange(len(B))[None, :]
    ok = (np.abs(B[r] - B[c]) <= lim_B(r, c)) & (np.abs(D[r] - D[c]) <= lim_D(r, c))
    at = {name: i for i, (name, _, _) in enumerate(means.items)}
    pairs = [(ts.name, at.get(f"{ts.name}.start"), at.get(f"{ts.name}.end")) for ts in x.segments.tracks]
    pairs = [(n, i, j) for n, i, j in pairs if i is not None and j is not None]
    if not pairs:
        return {}, None, None
    I, J = np.array([i for _, i, _ in pairs]), np.array([j for _, _, j in pairs])
    score = (ok[:, I] & ok[:, J]).sum(axis=1) * (len(B) + 1) + ok.sum(axis=1)
    main = ok[int(np.argmax(score))]
    B0, D0 = float(np.median(B[main])), float(np.median(D[main]))
    off = np.maximum(np.abs(B - B0) / np.maximum(nsigma * sB, rel_tol * B0),
                     np.abs(D - D0) / np.maximum(nsigma * sD, dip_tol_deg))
    pair = np.maximum(np.abs(B[I] - B[J]) / lim_B(I, J), np.abs(D[I] - D[J]) / lim_D(I, J))
    out = {}
    for (name, i, j), pk in zip(pairs, pair):
        bad = [f"{where} rest |B| {B[k]:.4f} gauss, dip {D[k]:.2f}°" for k, where in ((i, "start"), (j, "end"))
               if off[k] > 1.0]
        if bad:
            out[name] = ("; ".join(bad) + f"; the session's {B0:.4f} gauss, {D0:.2f}°", float(max(off[i], off[j])))
        elif pk > 1.0:  # as :func:`benchtool.attitude.magnetic_consistency` says it
            why = [f"|B| {B[i]:.4f} vs {B[j]:.4f} gauss" if abs(B[i] - B[j]) > lim_B(i, j) else "",
                   f"dip {D[i]:.2f} vs {D[j]:.2f} deg" if abs(D[i] - D[j]) > lim_D(i, j) else ""]
            out[name] = (", ".join(w for w in why if w), float(pk))
    return out, off <= 1.0, (B, D, B0, D0)


def _calibrate_accel(rc: ReferenceCalibration, means: RestMeans, calibrate_accel: bool, accel_model: str,
                     accel_sys_sigma_g: float | None, mag_dip_tol_deg: float, dip_rests=None,
                     sensor=sensors.default()) -> None:
    """With enough distinct poses (``accel_model`` "auto") bias, scale and misalignment, else (or when
    that fails) the bias alone; each applied to the rests' accelerometer means. ``dip_rests``: the
    rests in the session's one field (a mask; all when None): the others' dip does not enter."""
    have_mag, sa, sm = means.have_mag, means.accel_sigma_g, means.mag_sigma_gauss
    am, mm = rc.accel_g, rc.mag_gauss
    rc.n_poses = n_poses = int(orientation_groups(am, mm if have_mag else np.tile([1.0, 0.0, 0.0], (len(am), 1)), sa,
                                                  sm, field_known=dip_rests).max() + 1) if len(am) else 0
    n_level = n_poses
    if dip_rests is not None and have_mag and len(am) and not np.all(dip_rests):
        # the one field at some rests only: its dip checks the scale and misalignment at fewer
        # poses (4 of them pay for the dip and the field's rotation), and |g| = 1 alone at as
        # many poses as parameters fits them exactly, whatever the misalignment puts there (the
        # scale 4-22 sigma off, unseen): a level needs one equation more than its parameters
        dm = np.asarray(dip_rests, bool)
        n_dip = int(orientation_groups(am[dm], mm[dm], sa[dm], sm[dm]).max() + 1) if dm.any() else 0
        n_level = min(n_poses, n_poses + max(0, n_dip - 4) - 1)
    if calibrate_accel and accel_model not in ("auto", "bias"):
        raise BenchtoolError(f"accel_model must be 'auto' or 'bias', not {accel_model!r}")
    if calibrate_accel and accel_model == "auto" and n_level >= ACCEL_SCALE_MIN_POSES:
        ac = refcal.accel_calibration_from_rests(am, sa, mm if have_mag else None, sm, n_poses=n_level,
                                                 dip_tol_deg=mag_dip_tol_deg, dip_rests=dip_rests)
        rc.report["accel_calibration"] = ac.to_dict()
        if ac.ok and ac.level in ("scale", "full"):
            rc.accel_cal = ac
            rc.accel_g = ac.apply(am)
            if have_mag:
                rc.mag_gauss = ac.apply_mag(mm)
            if accel_sys_sigma_g is None:
                # bias and scale only: the misalignment (the larger part of the allowance)
                # is still in the references, whatever the |g| scatter says (6 poses for 6
                # parameters leave it no room to show)
                least = 0.0 if ac.level == "full" else accel_allowance(sensor)[1]
                rc.accel_sys_sigma_g = max(ac.sys_sigma_g, least)
                # the 3d fit propagates the parameters' covariance itself (shared by every rest,
                # :meth:`benchtool.fit.reference.AccelCalibration.rest_jacobians`): beside it, by
                # orientation, only what the parameters do not explain
                rc.accel_shared_sigma_g = max(ac.excess_sigma_g, least)
            what = "bias, scale and misalignment" if ac.level == "full" else "bias and scale (too few poses for the misalignment)"
            rc.notes.append(f"accelerometer {what} from {n_poses} poses ({ac.n_rests} rests): bias "
                            f"{np.round(ac.bias_g * 1e3, 1).tolist()} mg, scale {np.round(ac.scale * 1e6).astype(int).tolist()} ppm; "
                            f"|g| scatter {ac.rms_g * 1e3:.2f} mg RMS; reference allowance {rc.accel_sys_sigma_g * 1e3:.2f} mg")
            for nn in ac.notes:
                rc.notes.append(f"accelerometer calibration: {nn}")
        else:
            rc.notes.append(f"accelerometer scale/misalignment not calibrated ({ac.reason or ac.level}); bias only")
    if calibrate_accel and rc.accel_cal is None:
        ab = refcal.accel_bias_from_rests(am, mm if have_mag else None, sa, sm, dip_tol_deg=mag_dip_tol_deg,
                                          dip_rests=dip_rests)
        rc.report["accel_bias"] = ab.to_dict()
        if ab.ok:
            rc.accel_g = am - ab.bias_g
            rc.notes.append(f"accelerometer bias from the rests: {np.round(ab.bias_g * 1e3, 1).tolist()} mg "
                            f"(± {np.round(ab.sigma_g * 1e3, 1).tolist()})" + (f"; {ab.note}" if ab.note else ""))
        else:
            rc.notes.append(f"accelerometer bias not estimated: {ab.reason}")


def rest_data(x: SessionArrays, noise: NoiseStats, means: RestMeans, refs: ReferenceCalibration) -> list:
    """Every rest as the fit sees it (:class:`RestData`, in the order of ``means.items``): its
    calibrated means, their sigmas (noise plus the accelerometer's systematic allowance), its
    orientation group and its Wahba attitude."""
    t, off, have_mag = x.t_s, x.offset, means.have_mag
    am, mm, sa, sm = refs.accel_g, refs.mag_gauss, means.accel_sigma_g, means.mag_sigma_gauss
    sa_tot = np.sqrt(sa ** 2 + refs.accel_sys_sigma_g ** 2)
    orient = orientation_groups(am, mm if have_mag else np.tile([1.0, 0.0, 0.0], (len(am), 1)), sa, sm,
                                field_known=refs.in_field)
    atts = att.rest_attitudes(am, mm if have_mag else None, sa_tot, sm)
    dur = means.duration_s
    out = []
    for i, (name, sl, owner) in enumerate(means.items):
        out.append(RestData(name, slice(sl.start + off, sl.stop + off), sl.stop - sl.start, float(dur[i]),
                                 float(0.5 * (t[sl.start] + t[sl.stop - 1])),
                                 means.gyro_dps[i], noise.gyro_density_dps_rthz / math.sqrt(dur[i]), am[i],
                                 float(sa_tot[i]), mm[i], float(sm[i]), float(np.mean(x.temp_c[sl])), atts[i],
                                 float(sa[i]), int(orient[i])))
    return out


def track_data(x: SessionArrays, rest_of: dict, *, gyro_range_dps: float, have_mag: bool, g_tol: float = 0.05,
               mag_rel_tol: float = 0.01, mag_dip_tol_deg: float = 0.5, mag_disturbed: dict | None = None) -> list:
    """Per track (:class:`TrackData`) the integration window (from the last sample of the rest
    before to the first of the rest after), its pre-integration, the reference rotation and its
    covariance between the rests' attitudes, the track checks (:func:`track_checks`) and the
    magnetic consistency of its rests (else gravity only; so too a track in ``mag_disturbed``,
    :attr:`ReferenceCalibration.mag_disturbed`: its rests are not in the session's one field, and a
    track the session kept gravity-only, :attr:`benchtool.segment.TrackSegment.kept_gravity_only`)."""
    t, g, off = x.t_s, x.gyro_dps, x.offset
    blk = int(min(64, max(1, round(0.02 * x.fs))))
    tracks: list[TrackData] = []
    for ts in x.segments.tracks:
        flags = list(ts.notes)
        rb = rest_of.get(f"{ts.name}.start") if ts.rest_before is not None else None
        ra = rest_of.get(f"{ts.name}.end") if ts.rest_after is not None else None
        reason, nsat, ndrop = track_checks(x, ts, rb, ra, gyro_range_dps=gyro_range_dps, g_tol=g_tol)
        tw = gw = dR = cov = pre = None
        gravity_only = False
        magnetic = None
        rot = float("nan")
        tdur = float("nan")
        if rb is not None and ra is not None:
            w0, w1 = rb.sl.stop - 1 - off, ra.sl.start + 1 - off
            tw, gw = t[w0:w1], g[w0:w1]
            tdur = float(tw[-1] - tw[0])
            pre = so3.preintegrate(tw, gw, blk)
            dR = rb.attitude.R.T @ ra.attitude.R
            cov = ra.attitude.cov + dR.T @ rb.attitude.cov @ dR
            why = att.magnetic_consistency(rb.attitude, ra.attitude, rel_tol=mag_rel_tol,
                                           dip_tol_deg=mag_dip_tol_deg) if have_mag else "no magnetometer"
            if why is None and mag_disturbed and ts.name in mag_disturbed:
                why = mag_disturbed[ts.name]
            if have_mag:
                magnetic = why
            if ts.kept_gravity_only:  # the session's choice stands, whatever the check above says
                gravity_only = True
                magnetic = f"kept gravity-only by {ts.kept_gravity_only} in the session"
                flags.append(f"magnetic disturbance: {magnetic}"
                             + (f" (the fit's own check: {why})" if why else " (the fit's own check found none)"))
            elif why is not None:
                gravity_only = True
                flags.append(f"magnetic disturbance ({why}): gravity only" if have_mag else "no magnetometer: gravity only")
        tracks.append(TrackData(ts.name, not reason, reason, flags, gravity_only, tw, gw, rb, ra, tdur, dR,
                                cov, rot, nsat, ndrop, pre, x.accel_g[w0:w1] if tw is not None else None, magnetic))
    return tracks


def track_checks(x: SessionArrays, ts, rb: RestData | None, ra: RestData | None, *, gyro_range_dps: float,
                 g_tol: float = 0.05) -> tuple[str, int, int]:
    """(reason the track is refused, "" when it is not; saturated samples; dropped samples) of a
    track (a :class:`benchtool.segment.TrackSegment`) and its rests: the segmenter's reason, a
    missing rest, saturation, dropped samples (seq gaps, or a timestamp step much longer than the
    sample period), |g| off by more than ``g_tol`` at a rest."""
    g, seq, tus_all, fs, rng_dps = x.gyro_dps, x.seq, x.t_us, x.fs, float(gyro_range_dps)
    reason = ts.reason or ""
    if not reason and (rb is None or ra is None):
        reason = "no rest at start" if rb is None else "no rest at end"
    span = ts.span or slice((ts.rest_before or ts.motion).start, (ts.rest_after or ts.motion).stop)
    nsat = int((np.abs(g[span]) >= rng_dps).any(axis=1).sum())  # = batch.saturated[span]
    d = np.diff(seq[span].astype(np.int64)) % 65536
    dts = np.diff(tus_all[span])
    ndrop = int(np.maximum(np.where(d == 0, 0, d - 1), np.maximum(np.rint(dts * (fs * 1e-6)) - 1, 0)).sum()) \
        if d.size else 0
    if not reason and nsat:
        reason = f"saturation: gyro reached ±{rng_dps:g} °/s ({nsat} samples)"
    if not reason and ndrop:
        reason = f"dropped samples: {ndrop} in the track"
    for r, where in ((rb, "start"), (ra, "end")):
        if not reason and r is not None and abs(r.attitude.g_norm_g - 1.0) > g_tol:
            reason = (f"|g| = {r.attitude.g_norm_g:.3f} g at the {where} rest: not a still rest "
                      f"(or the accelerometer is off)")
    return reason, nsat, ndrop


def check_rotations(fd: FitData, b0_dps: np.ndarray, min_rotation_deg: float = 10.0) -> None:
    """Each track's rotation (static bias removed, no scale), all tracks in one batched tree; a
    track turned less than ``min_rotation_deg`` is flagged (kept: it still informs the bias)."""
    have = [t for t in fd.tracks if t._pre is not None]
    for tr, R in zip(have, rotations(fd, have, np.eye(3), b0_dps)):
        tr.rotation_deg = float(so3.angle_deg(R))
        if tr.rotation_deg < min_rotation_deg:
            tr.flags.append(f"too small a rotation ({tr.rotation_deg:.1f}°): does not inform the scale factors "
                            "(kept: it still informs the bias)")


def _interval_means(arrays: list, slices: list) -> list:
    """Means of each (N, d) array over each slice, with one np.add.reduceat per array."""
    order = sorted(range(len(slices)), key=lambda i: (slices[i].start, slices[i].stop))
    out = [np.empty((len(slices), x.shape[1])) for x in arrays]
    # reduceat needs increasing indices: sum over [start, stop) via prefix differences instead when
    # slices overlap; they rarely do, so use reduceat on disjoint runs and fall back otherwise
    starts = np.array([slices[i].start for i in order])
    stops = np.array([slices[i].stop for i in order])
    if np.all(starts[1:] >= stops[:-1]):
        idx = np.empty(2 * len(order), dtype=np.int64)
        idx[0::2], idx[1::2] = starts, stops
        last = idx[-1] == arrays[0].shape[0]
        if last:
            idx = idx[:-1]
        for x, o in zip(arrays, out):
            sums = np.add.reduceat(x, idx, axis=0)[0::2]
            o[order] = sums / (stops - starts)[:, None]
        return out
    for x, o in zip(arrays, out):
        for i, sl in enumerate(slices):
            o[i] = x[sl].mean(axis=0)
    return out


def orientation_groups(accel: np.ndarray, mag: np.ndarray, accel_sigma_g: np.ndarray, mag_sigma_gauss: np.ndarray,
                       floor_deg: float = 0.03, nsigma: float = 6.0, field_known=None) -> np.ndarray:
    """Group ids of rests taken in the same orientation: gravity and field directions both agree
    within ``nsigma`` of their noise (or ``floor_deg``). Such rests share the accelerometer's
    systematic error (an error of the sensor in that orientation). ``field_known`` (a mask): the
    rests whose field is the session's; another's field direction says nothing of the orientation,
    so there gravity alone decides."""
    a = np.asarray(accel, float)
    m = np.asarray(mag, float)
    n = a.shape[0]
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    um = m / np.linalg.norm(m, axis=1, keepdims=True)
    da = np.asarray(accel_sigma_g) / np.linalg.norm(a, axis=1)
    dm = np.asarray(mag_sigma_gauss) / np.linalg.norm(m, axis=1)
    ang_a = np.arccos(np.clip(ua @ ua.T, -1, 1))
    ang_m = np.arccos(np.clip(um @ um.T, -1, 1))
    fl = math.radians(floor_deg)
    ta = np.maximum(nsigma * np.hypot(da[:, None], da[None, :]), fl)
    tm = np.maximum(nsigma * np.hypot(dm[:, None], dm[None, :]), fl)
    same = (ang_a <= ta) & (ang_m <= tm)
    if field_known is not None:
        kn = np.asarray(field_known, bool)
        same |= (ang_a <= ta) & ~(kn[:, None] & kn[None, :])
    gid = -np.ones(n, dtype=int)
    k = 0
    for i in range(n):
        if gid[i] < 0:
            stack = [i]
            gid[i] = k
            while stack:
                j = stack.pop()
                for q in np.flatnonzero(same[j] & (gid < 0)):
                    gid[q] = k
                    stack.append(q)
            k += 1
    return gid
