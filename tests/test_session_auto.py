"""``benchtool session --simulate --auto`` through the command line: a whole headless session on
the simulated ADIS16405 over a real pty, time compressed; the profile against the simulator's
truth; a rejected track redone; Ctrl+C keeping the capture; the error paths."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from benchtool.capture import open_capture, steps_from_events
from benchtool.cli import main
from benchtool.sources.simulated import SimErrors

from test_procedure import events_of, short_procedure


def _only(d: Path) -> Path:
    subs = [p for p in d.iterdir() if p.is_dir()]
    assert len(subs) == 1, subs
    return subs[0]


def test_auto_session_profile_within_3_sigma_of_truth(tmp_path, capsys):
    seed = 3
    rc = main(["session", "--simulate", "--auto", "--speed", "40", "--seed", str(seed),
               "--captures", str(tmp_path / "caps"), "--profiles", str(tmp_path / "profs")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "session pass" in out and "Track 8 accepted" in out and "σ now" in out
    cap = _only(tmp_path / "caps")
    meta = json.loads((cap / "meta.json").read_text())
    assert meta["outcome"] == "pass" and meta["serial"] == f"SIM-{seed:05d}" and meta["speed"] == 40.0
    prof = tomllib.loads((tmp_path / "profs" / f"SIM-{seed:05d}" / "current.toml").read_text())
    assert prof["session"]["outcome"] == "pass" and prof["session"]["capture"] == str(cap)
    # the simulator's error set for this seed, in the frame the calibration sees (the accelerometer's:
    # with 8 tracks the σ are small enough that the accelerometer's unobservable rotation matters)
    truth = SimErrors.random(seed).calibration_truth(prof["conditions"]["temperature_c"])
    g = prof["gyro"]
    idx = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))
    fit = np.concatenate([g["bias_dps"], g["scale"], [g["cross"][i][j] for i, j in idx]])
    sig = np.concatenate([g["bias_sigma_dps"], g["scale_sigma"], [g["cross_sigma"][i][j] for i, j in idx]])
    z = (fit - truth) / sig
    assert prof["fit"]["prior"] == "alignment"
    assert np.all(np.isfinite(z))
    # every one of the 12 within 3σ. The session is the same run to run: the simulated hand acts at
    # the samples the session defines (step ends, not batch arrivals), so this is one fixed draw (it
    # was a new one each run: seed 3's scale z came out anywhere from -1.4 to 4.1σ)
    assert np.all(np.abs(z) < 3.0), f"parameters off the truth by {np.round(z, 2)} σ"
    # the record is complete: the raw bytes decode without gaps, the tracks and the end are there
    c = open_capture(cap)
    assert c.decoded.stats.dropped == 0 and c.decoded.stats.crc_errors == 0
    kinds = [s["kind"] for s in steps_from_events(c.events)]
    assert kinds.count("track") == 8 and c.events[-1]["event"] == "end"
    assert prof["capture"]["sha256"] == c.sha256()
    # the warm-up's bias(T) model is in the session's own profile, as replay of its capture fits it
    from benchtool.replay import replay_capture

    th = prof["gyro"]["thermal"]
    assert th["t_max_c"] - th["t_min_c"] > 1.0 and th["order"] >= 1
    assert any("10 °C" in w for w in th["warnings"]) == (th["t_max_c"] - th["t_min_c"] < 10.0)
    rp = replay_capture(cap, profiles_dir=None).profile
    np.testing.assert_allclose(th["coeffs_dps"], rp["gyro"]["thermal"]["coeffs_dps"], rtol=1e-6, atol=1e-9)
    assert ("thermal" in prof.get("accel", {})) == ("thermal" in rp.get("accel", {}))
    # the live session's raw bytes alone (the sensor kept streaming through its fit and save) give
    # its profile within 0.2 σ, as the in-process sessions' do (test_replay_of_the_bare_dump_...)
    import shutil

    dump = tmp_path / "bare" / "raw.bin"
    dump.parent.mkdir()
    shutil.copy(cap / "raw.bin", dump)
    bg = replay_capture(dump, save=False).profile["gyro"]
    bfit = np.concatenate([bg["bias_dps"], bg["scale"], [bg["cross"][i][j] for i, j in idx]])
    assert np.all(np.abs(bfit - fit) / sig < 0.2), f"bare replay vs session {np.round((bfit - fit) / sig, 3)} σ"


def _steps_and_gyro(tmp_path, name):
    proc = short_procedure(tmp_path / f"{name}.toml", tracks={"count": 4})
    rc = main(["session", "--simulate", "--auto", "--speed", "40", "--seed", "1", "--procedure", str(proc),
               "--captures", str(tmp_path / name / "caps"), "--profiles", str(tmp_path / name / "profs")])
    assert rc == 0
    ev = events_of(_only(tmp_path / name / "caps"))
    edges = [(e["event"], e["step"], e["sample"]) for e in ev
             if e["event"] in ("step_start", "step_end") and e.get("kind") in ("warmup", "static", "attitude", "track")]
    g = tomllib.loads((tmp_path / name / "profs" / "SIM-00001" / "current.toml").read_text())["gyro"]
    return edges, g


def test_auto_session_on_the_simulator_is_the_same_every_run(tmp_path, capsys):
    """Over a real pty, whatever the batch timing: the step edges are samples the data define (a
    settled bin, a duration, the hand's attempt) and the hand acts at them, so a seed gives the same
    steps and the same fit every run; consecutive steps share their edge sample."""
    e1, g1 = _steps_and_gyro(tmp_path, "a")
    e2, g2 = _steps_and_gyro(tmp_path, "b")
    assert e1 == e2
    for k in ("bias_dps", "scale", "cross", "bias_sigma_dps", "scale_sigma", "cross_sigma"):
        np.testing.assert_allclose(g1[k], g2[k], rtol=1e-9, atol=1e-12, err_msg=k)
    starts = [(s, i) for ev, s, i in e1 if ev == "step_start"]
    ends = {s: i for ev, s, i in e1 if ev == "step_end"}  # (the last end of a step: its accepted attempt)
    assert [s for s, _ in starts[:4]] == ["warmup", "static", "attitude", "track1"] and len(starts) >= 7
    for (a, _), (b, i) in zip(starts, starts[1:]):
        gap = i - ends[a]
        assert 0 <= gap <= (40 if b == "track1" else 0), (a, b, gap)  # track1: past the attitude's hold


def test_auto_session_redoes_a_rejected_track(tmp_path, capsys):
    proc = short_procedure(tmp_path / "p.toml", simulate={"tracks": ["normal", "saturating"]})
    rc = main(["session", "--simulate", "--auto", "--speed", "40", "--seed", "1", "--procedure", str(proc),
               "--captures", str(tmp_path / "caps"), "--profiles", str(tmp_path / "profs")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "Track 2 rejected: saturation" in out
    ev = events_of(_only(tmp_path / "caps"))
    t2 = [e for e in ev if e["event"] == "step_end" and e["step"] == "track2"]
    assert [e["outcome"] for e in t2] == ["redo", "pass"]
    assert t2[0]["result"] == "fail" and "saturation" in t2[0]["reason"] and t2[0]["hand"] == "saturating"
    assert (tmp_path / "profs" / "SIM-00001" / "current.toml").is_file()


def test_ctrl_c_aborts_and_keeps_the_capture(tmp_path, capsys):
    caps = tmp_path / "caps"

    ended = threading.Event()

    def interrupt_during_tracks():
        while not ended.is_set():  # (no wall-clock bound: a loaded host takes longer to get there)
            subs = list(caps.glob("*/events.jsonl")) if caps.exists() else []
            if subs and '"kind": "track"' in subs[0].read_text():
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.05)

    # Ctrl+C as a terminal delivers it: Python's own SIGINT handler, whatever an earlier test in this
    # worker process left installed (an event loop's handler, pytest-xdist's worker setup)
    prev = signal.signal(signal.SIGINT, signal.default_int_handler)
    th = threading.Thread(target=interrupt_during_tracks, daemon=True)
    th.start()
    proc = short_procedure(tmp_path / "p.toml")
    try:
        rc = main(["session", "--simulate", "--auto", "--speed", "40", "--procedure", str(proc),
                   "--captures", str(caps), "--profiles", str(tmp_path / "profs")])
    finally:
        ended.set()
        signal.signal(signal.SIGINT, prev)
    th.join(5)
    assert rc == 130
    cap = _only(caps)
    meta = json.loads((cap / "meta.json").read_text())
    assert meta["outcome"] == "aborted"
    ev = events_of(cap)
    assert ev[-1]["event"] == "end" and ev[-1]["outcome"] == "aborted" and "Ctrl+C" in ev[-1]["reason"]
    assert any(e["event"] == "input" and e.get("action") == "abort" for e in ev)
    assert (cap / "raw.bin").stat().st_size > 100_000
    assert not (tmp_path / "profs").exists() or not any((tmp_path / "profs").rglob("current.toml"))


def test_failed_fit_gives_exit_1_and_no_profile(tmp_path, capsys):
    proc = short_procedure(tmp_path / "p.toml", tracks={"extra_max": 0, "count": 3},
                           fit={"limits": {"scale_sigma": {"high": 1e-7}}})
    rc = main(["session", "--simulate", "--auto", "--speed", "40", "--procedure", str(proc),
               "--captures", str(tmp_path / "caps"), "--profiles", str(tmp_path / "profs")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "session fail: Fit:" in err and "capture kept in" in err
    meta = json.loads((_only(tmp_path / "caps") / "meta.json").read_text())
    assert meta["outcome"] == "fail"
    assert not any((tmp_path / "profs").rglob("current.toml")) if (tmp_path / "profs").exists() else True


def test_no_source_non_interactive_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    rc = main(["session", "--auto", "--captures", str(tmp_path / "caps")])
    err = capsys.readouterr().err
    assert rc == 2
    line = err.strip()
    assert "\n" not in line and "pass --port DEVICE or --simulate" in line
    assert not (tmp_path / "caps").exists()


def test_bad_procedure_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('schema = "benchtool.procedure/1"\nname = "x"\n[tracks]\ncount = "three"\n')
    rc = main(["session", "--simulate", "--auto", "--procedure", str(bad), "--captures", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "tracks.count must be an integer" in err


@pytest.mark.parametrize("serial,msg", [("../evil", "invalid serial")])
def test_bad_serial_is_refused_before_anything_starts(tmp_path, capsys, serial, msg):
    rc = main(["session", "--simulate", "--auto", "--serial", serial, "--captures", str(tmp_path / "c")])
    assert rc == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def _session_vs_bare_replay(tmp_path, sen) -> dict:
    """A guided session (default procedure, headless, the simulated hand) on the sensor ``sen``, then
    `benchtool replay` of its raw bytes alone (no events: replay segments them itself): per group,
    |replay - session| / the session's sigma."""
    import shutil

    from benchtool.capture import CaptureWriter
    from benchtool.procedure import Engine, SimFeed, SimulatedHand, load_procedure
    from benchtool.replay import replay_capture

    proc = load_procedure()  # the default procedure: the shape of a real guided session
    cw = CaptureWriter(tmp_path / "cap")
    # states only at each change of step or status (nothing here reads the others; a state after
    # every chunk was a quarter of the session's CPU), whatever the wall clock: the same session
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profs", hand=SimulatedHand(sen), auto=True,
                 emit_interval_s=float("inf"))
    SimFeed(sen, cw).run(eng, max_s=1800)
    cw.close()
    assert eng.outcome == "pass", eng.end_reason
    ses = eng.profile["gyro"]
    dump = tmp_path / "bare" / "raw.bin"
    dump.parent.mkdir()
    shutil.copy(tmp_path / "cap" / "raw.bin", dump)
    rep = replay_capture(dump, save=False)
    rg = rep.profile["gyro"]
    off = ~np.eye(3, dtype=bool)
    out = {}
    for k, sk in (("bias_dps", "bias_sigma_dps"), ("scale", "scale_sigma"), ("cross", "cross_sigma")):
        a, b, s = np.asarray(ses[k]), np.asarray(rg[k]), np.asarray(ses[sk])
        if k == "cross":
            a, b, s = a[off], b[off], s[off]
        out[k] = np.abs(a - b) / s
    return out


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_replay_of_the_bare_dump_gives_the_sessions_profile(tmp_path, seed):
    """The guided session's raw bytes alone (no events: `benchtool replay` segments them itself)
    give the profile the session's own fit gave, every parameter within 0.2 σ. (Seed 0 differed by
    0.35 σ while the session's rests were cut by its steps and the dump's by the still stretches.)"""
    from benchtool.sources.simulated import SimulatedADIS16405

    # seed 0 warms up from the bench's ambient as a unit taken off the shelf does (the full
    # warm-up in the dump, that replay segments without the events); the others start at the
    # procedure's 34 °C (a 5 s warm-up: their check is the fit's equality, not the warm-up's)
    start = {} if seed == 0 else {"start_temp_c": WARM_C}
    for k, z in _session_vs_bare_replay(tmp_path, SimulatedADIS16405(seed, **start)).items():
        assert np.all(z < 0.2), f"{k}: replay vs session {np.round(z, 3)} σ"


# the unit variants a guided session meets (the session's shape is the procedure's and the hand's):
# other SMPL_PRD rates, a slow warm-up, a gyro misaligned to the accelerometer inside the datasheet's
# axis-to-frame figure, and the worst-case unit: all of hard iron to 100 mgauss, a heater stalling short
# (33.14 °C), the misalignment, a slow warm-up and 102.4 Hz at once (its seed 3); one seed each
UNIT_VARIANTS = [("rates", 2), ("rates", 4), ("warmup", 2), ("misaligned", 1), ("worst-case", 3)]
WARMUP_VARIANTS = ("warmup", "worst-case")  # their warm-up (slow, stalling short) is what they vary
WARM_C = 34.0


@pytest.mark.parametrize("variant,seed", UNIT_VARIANTS)
def test_replay_of_a_variant_units_bare_dump_gives_the_sessions_profile(tmp_path, variant, seed):
    """The same equality (0.2 σ) for a unit of each simulator variant that changes the unit
    (:func:`benchtool.sources.simulated.variant_unit`) in a guided session."""
    from benchtool.sources.simulated import variant_unit

    # the variants that are not about the warm-up (its rate, its misalignment) start at 34 °C
    sen = variant_unit(variant, seed, **({} if variant in WARMUP_VARIANTS else {"start_temp_c": WARM_C}))
    for k, z in _session_vs_bare_replay(tmp_path, sen).items():
        assert np.all(z < 0.2), f"{variant} seed {seed}, {k}: replay vs session {np.round(z, 3)} σ"
