"""Bounded-memory reading of long captures: streamed inspect and noise equal the in-memory ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchtool import capture, noise, stream, summary
from benchtool.sources.simulated import simulate_session, write_simulated


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    p = tmp_path_factory.mktemp("long") / "ses"
    ses = simulate_session(7, tracks=3, warmup_s=60.0, static_s=150.0)
    write_simulated(ses, p, 7)
    return p


@pytest.fixture(scope="module")
def still_dump(tmp_path_factory):
    p = tmp_path_factory.mktemp("long") / "still.bin"
    ses = simulate_session(11, tracks=0, warmup_s=90.0, static_s=60.0)
    write_simulated(ses, p, 11)
    return p


@pytest.fixture
def small_chunks(monkeypatch):
    """Tiny chunks and windows so that a short capture exercises every streamed branch: far
    cursors, phase reads across chunk ends, running lag-1 sums instead of held block means."""
    monkeypatch.setattr(noise.spill, "SPILL_CHUNK", 1 << 12)
    monkeypatch.setattr(noise.streamed, "SPILL_CHUNK", 1 << 12)
    monkeypatch.setattr(noise.streamed, "SPILL_NEAR", 1 << 7)
    monkeypatch.setattr(noise.streamed, "Z_HOLD_MAX", 1 << 9)
    monkeypatch.setattr(noise.dot, "DOT_BLOCK", 1 << 8)
    monkeypatch.setattr(stream, "CHUNK_BYTES", 1 << 16)


def _in_memory(path):
    cap = capture.open_capture(path)
    part, where, warns = noise.static_part(cap)
    return noise.noise_report(part, source=str(path), where=where, warnings=list(cap.warnings) + warns,
                              info=cap.decoded.info)


def _streamed(path):
    cap = capture.open_capture(path)
    return noise.noise_report_streamed(cap, source=str(path), warnings=list(cap.warnings))


@pytest.mark.parametrize("which", ["session_dir", "still_dump"])
def test_streamed_noise_equals_in_memory(which, request, small_chunks):
    path = request.getfixturevalue(which)
    mem, st = _in_memory(path), _streamed(path)
    assert st["static_part"] == mem["static_part"]
    if which == "still_dump":
        assert "after the warm-up (from sample" in st["static_part"]
    for kind in ("gyro", "accel"):
        for ax in "xyz":
            a, b = mem[kind][ax]["allan"], st[kind][ax]["allan"]
            assert a["m"] == b["m"] and a["n_terms"] == b["n_terms"] and a["alpha"] == b["alpha"]
            np.testing.assert_allclose(b["adev"], a["adev"], rtol=1e-9)
            np.testing.assert_allclose(b["ci_lo"], a["ci_lo"], rtol=1e-9)
            np.testing.assert_allclose(b["ci_hi"], a["ci_hi"], rtol=1e-9)
    for ax in "xyz":
        g1, g2 = mem["gyro"][ax], st["gyro"][ax]
        for key in ("arw_deg_per_sqrt_hr", "arw_ci_deg_per_sqrt_hr", "bias_instability_dps",
                    "bias_instability_ci_dps", "bias_instability_tau_s", "bias_instability_reached",
                    "mean_dps", "sigma_dps", "rrw_status"):
            assert g2[key] == g1[key], (ax, key)
    # the whole report, to its printed digits (the Kalibr block is unrounded: to 1e-9)
    k1, k2 = mem.pop("kalibr"), st.pop("kalibr")
    for key, v in k1.items():
        assert k2[key] == pytest.approx(v, rel=1e-9) if isinstance(v, float) else k2[key] == v
    assert json.dumps(st, sort_keys=True) == json.dumps(mem, sort_keys=True)
    st["kalibr"], mem["kalibr"] = k2, k1
    assert noise.format_report(st) == noise.format_report(mem)


def test_streamed_lag1_matches_noise_id():
    rng = np.random.default_rng(5)
    for z in (rng.standard_normal(5000) + 1e4, np.cumsum(rng.standard_normal(5000)),
              np.cumsum(np.cumsum(rng.standard_normal(3000))), np.diff(rng.standard_normal(4001))):
        acc = noise.streamed._Lag1()
        for piece in np.array_split(z, 7):
            acc.add(piece)
        assert acc.alpha() == noise.noise_id_lag1(z, "rate")


@pytest.mark.parametrize("which", ["session_dir", "still_dump"])
def test_streamed_inspect_equals_in_memory(which, request, small_chunks):
    path = request.getfixturevalue(which)
    cap = capture.open_capture(path)
    st = summary.summarize(cap)
    cap2 = capture.open_capture(path)
    cap2.decoded  # noqa: B018  (decode in memory first: summarize then uses the batch)
    mem = summary.summarize(cap2)
    assert st == mem


def test_dt_histogram_median():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.integers(1200, 1250, 10001))
    h = stream.DtHistogram()
    for piece in np.array_split(t, 9):
        h.add(piece)
    assert h.median() == float(np.median(np.diff(t)))
    h.add(np.array([t[-1] + 1300]))
    assert h.median() == float(np.median(np.diff(np.append(t, t[-1] + 1300))))


def test_no_progress_bar_when_stderr_is_not_a_terminal(session_dir, capsys, monkeypatch):
    monkeypatch.setattr(stream, "PROGRESS_AFTER_S", 0.0)
    cap = capture.open_capture(session_dir)
    summary.summarize(cap)
    assert capsys.readouterr().err == ""


def test_apply_streamed_csv_equals_in_memory(session_dir, tmp_path, small_chunks):
    from benchtool import apply, replay
    from benchtool.cli import main

    prof_dir = tmp_path / "profiles"
    assert main(["replay", str(session_dir), "--profiles", str(prof_dir)]) == 0
    out = tmp_path / "rates.csv"
    assert main(["apply", str(session_dir), "--profile", "SIM-00007", "--out", str(out),
                 "--profiles", str(prof_dir)]) == 0
    from benchtool.profiles import load_profile

    ref = tmp_path / "ref.csv"
    apply.write_csv(ref, capture.open_capture(session_dir).decoded.batch, load_profile(prof_dir, "SIM-00007"))
    assert out.read_bytes() == ref.read_bytes()
    assert replay.REPLAY_STATIC_MAX_S >= 600.0


def test_replay_of_a_long_static_step_reads_its_tail(session_dir, monkeypatch, capsys):
    from benchtool import replay

    full = replay.replay_capture(session_dir, save=False)
    monkeypatch.setattr(replay, "REPLAY_STATIC_MAX_S", 100.0)
    monkeypatch.setattr(stream, "CHUNK_BYTES", 1 << 16)
    short = replay.replay_capture(session_dir, save=False)
    assert short.stats.frames == full.capture.decoded.stats.frames
    assert any("the fit reads its last 100 s" in n for n in short.analysis.fit.notes)
    a, b = full.analysis.fit, short.analysis.fit
    # the same unit: the fits agree within their uncertainties
    assert np.all(np.abs(a.bias_dps - b.bias_dps) < 3 * np.hypot(a.bias_sigma_dps, b.bias_sigma_dps))
    assert np.all(np.abs(a.scale - b.scale) < 3 * np.hypot(a.scale_sigma, b.scale_sigma))
    n_static = next(s for s in short.analysis.steps if s["kind"] == "static")
    assert n_static["end"] - n_static["start"] == int(100.0 * 819.2)


def test_live_allan_is_exact_before_merging_and_close_after():
    rng = np.random.default_rng(9)
    y = rng.standard_normal((40000, 3)) * 0.9 + np.cumsum(rng.standard_normal((40000, 3)), axis=0) * 1e-3
    la = noise.LiveAllan(1 / 819.2, max_blocks=1 << 16)
    for piece in np.array_split(y, 13):
        la.add(piece)
    tau, dev = la.curve()
    for j in range(3):
        ref = noise.allan_deviation(y[:, j], 1 / 819.2)
        np.testing.assert_allclose(dev[:, j], ref.dev, rtol=1e-9)
        np.testing.assert_allclose(tau, ref.tau_s)
    small = noise.LiveAllan(1 / 819.2, max_blocks=1 << 10)  # merged 6 times: block 64
    for piece in np.array_split(y, 29):
        small.add(piece)
    assert small.block == 64 and small.samples == y.shape[0]
    t2, d2 = small.curve()
    ref = noise.allan_deviation(y[:, 0], 1 / 819.2, m=np.rint(t2 * 819.2).astype(int))
    np.testing.assert_allclose(d2[:, 0], ref.dev, rtol=0.25)  # a preview: fewer start points


def test_noise_procedure_offers_long_runs_after_the_warmup():
    from benchtool.cli import build_parser
    from benchtool.session import procedure_for

    ap = build_parser()
    base = ["session", "--procedure", "procedures/adis16405-noise.toml"]
    durations = {}
    for run in ("1h", "3h", "overnight"):
        p = procedure_for(ap.parse_args(base + ["--run", run]))
        durations[run] = p.static.duration_s
        assert p.warmup.target_temp_c == 34.0 and p.tracks.count == 0
    assert durations == {"1h": 3600.0, "3h": 10800.0, "overnight": 57600.0}
    with pytest.raises(Exception, match="offered: 1h, 3h, overnight"):
        procedure_for(ap.parse_args(base + ["--run", "5h"]))


@pytest.fixture
def narrow_phase(monkeypatch):
    """The phase file as int16 (the running sum modulo 2^16) with the exact phase every 32
    samples: a short capture then wraps thousands of times, small factors take the wrapped
    differences and large ones the restored exact phase (the int32 file's branches, at scale)."""
    monkeypatch.setattr(noise.streamed, "PHASE_DTYPE", np.int16)
    monkeypatch.setattr(noise.streamed, "PHASE_CK", 32)


def test_streamed_noise_through_a_wrapping_phase_equals_in_memory(session_dir, small_chunks, narrow_phase):
    mem, st = _in_memory(session_dir), _streamed(session_dir)
    k1, k2 = mem.pop("kalibr"), st.pop("kalibr")
    for key, v in k1.items():
        assert k2[key] == pytest.approx(v, rel=1e-9) if isinstance(v, float) else k2[key] == v
    assert json.dumps(st, sort_keys=True) == json.dumps(mem, sort_keys=True)


def test_wrapped_phase_gives_the_exact_sums(session_dir, small_chunks, monkeypatch):
    """The ADEV of one axis from an int16 phase (wrapped differences, block sums restored from
    the checkpoints) and with the large factors forced onto the restored exact phase equals the
    int32 one bit for bit; the phase restores exactly and the bound holds."""
    cap = capture.open_capture(session_dir)
    sp, _ = noise.spill_capture(cap)
    bound = noise.streamed._Phase.d2_bound
    with sp:
        i0, i1, _, _ = noise.static_range(cap, sp)
        ms = noise.octave_m(i1 - i0 + 1)
        out = {}
        for case, dt, ck in (("int32", np.int32, 1 << 15), ("int16", np.int16, 32), ("forced", np.int16, 32)):
            monkeypatch.setattr(noise.streamed, "PHASE_DTYPE", dt)
            monkeypatch.setattr(noise.streamed, "PHASE_CK", ck)
            if case == "forced":  # factors from 64 on: as if their bound reached the wrap limit
                monkeypatch.setattr(noise.streamed._Phase, "d2_bound",
                                    lambda self, m: self.lim if m >= 64 else bound(self, m))
            for k in ("gx", "az"):
                ph = noise.streamed._Phase(sp, k, i0, i1 - i0)
                try:
                    ad = noise.streamed._allan_streamed(ph, 1 / 819.2, ms, 1.0)
                    if case != "forced":
                        x = ph.exact(0, ph.read(0, np.empty(ph.n + 1, ph.dt)))
                        y = sp.read(k, i0, i1).astype(np.int64)
                        assert np.array_equal(x, np.concatenate(([0], np.cumsum(y))))
                        for m in ms.tolist():
                            d = x[2 * m:] - 2 * x[m:-m] + x[: x.shape[0] - 2 * m]
                            assert np.abs(d).max() <= ph.d2_bound(m) < ph.lim
                        if dt is np.int16:
                            assert int(np.abs(x).max()) > ph.lim  # it did wrap
                finally:
                    ph.close()
                out[case, k] = ad
        for k in ("gx", "az"):
            a = out["int32", k]
            for case in ("int16", "forced"):
                b = out[case, k]
                assert np.array_equal(a.dev, b.dev) and np.array_equal(a.alpha, b.alpha) and np.array_equal(a.lo, b.lo)


def test_report_of_a_long_capture_streams_its_static_step_and_session(session_dir, monkeypatch, tmp_path):
    """A session whose static step outlasts what the fit reads: the report fits the trimmed batch
    (as replay does) and draws the noise, Fig. 1 and the temperature from a spill of the whole
    capture: the same envelopes and temperatures as the whole batch in memory, the noise of
    ``benchtool noise``."""
    from benchtool import replay
    from benchtool.report import data as rdata
    from benchtool.report.api import make_report

    monkeypatch.setattr(replay, "REPLAY_STATIC_MAX_S", 30.0)
    rep = make_report(session_dir, figures=True)
    assert "the fit reads its last 30 s" in rep.html
    # the same session, in memory
    cap = capture.open_capture(session_dir)
    b = cap.decoded.batch
    t = (b.t_us - b.t_us[0]).astype(float) * 1e-6
    T = b.temp_c.astype(float)
    S = rdata._Session(capture.open_capture(session_dir), "3d", None, None)
    assert S.long is not None and S.n < S.n_total == len(b)
    tl = S.temp_long
    k = max(1, int(round(S.fs)))
    assert (tl["start_c"], tl["end_c"], tl["min_c"], tl["max_c"]) == (T[:k].mean(), T[-k:].mean(), T.min(), T.max())
    X, Y = rdata.envelope(t, T, rdata.NCOLS)
    assert np.array_equal(X, tl["X"], equal_nan=True) and np.array_equal(Y, tl["Y"], equal_nan=True)
    xm, ym = rdata.envelope(t, T, min(rdata.NCOLS // 3, max(20, int(t[-1]))), mean=True)
    assert np.array_equal(xm, tl["xm"], equal_nan=True)
    np.testing.assert_allclose(tl["ym"], ym, rtol=1e-12)
    # Fig. 1 over the whole static step
    sp, _ = noise.spill_capture(cap)
    with sp:
        i0, i1, _, _ = noise.static_range(cap, sp)
    part = b[i0:i1]
    ts = (part.t_us - part.t_us[0]).astype(float) * 1e-6
    env = S.static_env
    assert env["n"] == i1 - i0 and env["length_s"] == ts[-1]
    for i in range(3):
        X, Y = rdata.envelope(ts, part.gyro_dps[:, i], rdata.NCOLS)
        assert np.array_equal(X, env["X"], equal_nan=True) and np.array_equal(Y, env["Y"][:, i], equal_nan=True)
    # the noise is benchtool noise's
    st = noise.noise_report_streamed(capture.open_capture(session_dir), source=str(session_dir),
                                     warnings=list(cap.warnings))
    assert json.dumps(S.noise_rep, sort_keys=True) == json.dumps(st, sort_keys=True)
    assert [f.filename for f in rep.figures if f.png is None] == []
