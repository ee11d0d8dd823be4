"""A long static step in bounded memory: the engine releases its head, its statistics are
accumulated while it records (the same figures as the in-memory computation), and the fit reads its
last hold_s, as replay does (so the session's profile equals replay's)."""

from __future__ import annotations

import numpy as np
import pytest

from benchtool import replay
from benchtool.capture import CaptureWriter, open_capture
from benchtool.procedure import Engine, SimFeed, SimulatedHand, load_procedure
from benchtool.sources.simulated import SimulatedADIS16405

from test_procedure import short_procedure


def _engine(tmp_path, proc, name, seed=3):
    sen = SimulatedADIS16405(seed)
    cw = CaptureWriter(tmp_path / name)
    # states only at each change of step or status (the tests read the engine, not its states; a
    # state after every chunk was a quarter of a session's CPU), whatever the wall clock
    eng = Engine(proc, cw, profiles_dir=tmp_path / f"profiles-{name}", hand=SimulatedHand(sen, proc.simulate.tracks),
                 auto=True, emit_interval_s=float("inf"))
    return eng, SimFeed(sen, cw), cw


def _static_run(tmp_path, static_s, hold_s, name):
    """Run until the static step ends; (engine, held bytes at its end, peak held bytes during it),
    the bytes counted from the static step's start (the warm-up before it is held as it was)."""
    proc = load_procedure(short_procedure(tmp_path / f"{name}.toml", static={"duration_s": static_s}))
    eng, feed, cw = _engine(tmp_path, proc, name)
    eng.static_hold_s = hold_s
    peak = [0]
    base = [None]

    def watch(e):
        if e.current is not None and e.current.key == "static":
            if base[0] is None:
                base[0] = e.held_bytes()
            peak[0] = max(peak[0], e.held_bytes() - base[0])

    feed.run(eng, until=lambda e: e.static_step is not None or e.finished.is_set(), max_s=900, commands=watch)
    cw.close()
    assert eng.static_step is not None, eng.end_reason
    return eng, eng.held_bytes() - base[0], peak[0]


def test_long_static_holds_bounded_memory_and_computes_the_same(tmp_path):
    short_eng, short_end, short_peak = _static_run(tmp_path, 20.0, 4.0, "a")
    long_eng, long_end, long_peak = _static_run(tmp_path, 80.0, 4.0, "b")
    mem_eng, mem_end, mem_peak = _static_run(tmp_path, 80.0, 1e9, "c")  # everything held: as before
    n_short = short_eng.static_step["end"] - short_eng.static_step["start"]
    n_long = long_eng.static_step["end"] - long_eng.static_step["start"]
    assert n_long > 3.9 * n_short
    # the static grew 4x; what the engine holds of it did not (its last 4 s, 4 s of release slack)
    assert long_peak < 1.15 * short_peak, (short_peak, long_peak)
    assert long_end < 1.15 * short_end, (short_end, long_end)
    assert mem_peak > 5 * long_peak, (mem_peak, long_peak)  # holding all of it: grows with the step
    print(f"held bytes of the static step: 20 s {short_peak}, 80 s {long_peak}, 80 s all held {mem_peak}")
    held = long_eng.static_fit_step
    assert held["end"] - held["start"] == long_eng.hold_n()
    assert long_eng.released and long_eng.released[0][0] == long_eng.static_step["start"]
    with pytest.raises(Exception, match="released from memory"):
        long_eng.batch(long_eng.static_step["start"], long_eng.static_step["start"] + 10)
    # the streamed figures equal the in-memory ones (same seed: the same samples)
    st, sm = long_eng.step("static").stats, mem_eng.step("static").stats
    assert st.pop("streamed") and st.pop("fit_reads_last_s") == 4.0
    for k in ("mean_dps", "sigma_dps", "arw_deg_per_sqrt_hr", "arw_allan_deg_per_sqrt_hr", "duration_s", "temp_c"):
        np.testing.assert_allclose(st[k], sm[k], rtol=1e-9, atol=1e-12, err_msg=k)
    np.testing.assert_allclose(st["arw_allan_ci_deg_per_sqrt_hr"], sm["arw_allan_ci_deg_per_sqrt_hr"], rtol=1e-9)
    ml = {m.name: m for m in long_eng.step("static").ms.list()}
    mm = {m.name: m for m in mem_eng.step("static").ms.list()}
    assert set(ml) - set(mm) == {"fit_reads_last_s"}
    for k, m in mm.items():
        assert ml[k].outcome == m.outcome and ml[k].value_text() == m.value_text(), k
    np.testing.assert_allclose(long_eng.static_field[0], mem_eng.static_field[0], rtol=1e-9)
    np.testing.assert_allclose(long_eng.static_field[1], mem_eng.static_field[1], rtol=1e-9)
    assert "the fit reads its last 4 s" in long_eng.step("static").message


def test_session_with_a_long_static_fits_as_replay_does(tmp_path, monkeypatch):
    monkeypatch.setattr(replay, "REPLAY_STATIC_MAX_S", 6.0)  # the engine's hold follows replay's
    proc = load_procedure(short_procedure(tmp_path / "p.toml", static={"duration_s": 30.0}))
    eng, feed, cw = _engine(tmp_path, proc, "cap")
    feed.run(eng, max_s=900)
    cw.close()
    assert eng.outcome == "pass", eng.end_reason
    assert eng.released and eng.static_fit_step["end"] - eng.static_fit_step["start"] == eng.hold_n()
    prof = eng.profile
    rep = replay.replay_capture(tmp_path / "cap", save=False)
    for k in ("bias_dps", "scale", "cross"):
        np.testing.assert_allclose(rep.profile["gyro"][k], prof["gyro"][k], atol=1e-9, err_msg=k)


def test_the_store_returns_the_samples_as_decoded(tmp_path):
    """The compact store (words, t_us, seq; the index made on access) gives back exactly what the
    capture's raw bytes decode to, across merged chunks and slices."""
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    eng, feed, cw = _engine(tmp_path, proc, "cap")
    feed.run(eng, until=lambda e: e.n > 150_000, max_s=900)
    cw.close()
    dec = open_capture(tmp_path / "cap").decoded.batch
    n = eng.n
    assert len(dec) >= n
    for a, b in ((0, n), (1234, 98765), (n - 3000, n), (51_000, 51_001)):
        got = eng.batch(a, b)
        assert np.array_equal(got.index, np.arange(a, b))
        assert np.array_equal(got.words, dec.words[a:b]) and np.array_equal(got.t_us, dec.t_us[a:b])
        assert np.array_equal(got.seq, dec.seq[a:b])
    assert eng.held_bytes() <= 34 * n + 64 * 1024 * 256  # 34 B a sample (+ the small chunks' cached views)
