"""The step engine on its own (no Textual): procedure files, measurements with limits, and whole
sessions against the simulated ADIS16405, both over a real pty (threads, time compressed) and
through the deterministic in-process feed."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from benchtool import BenchtoolError, tomlw
from benchtool.capture import CaptureWriter, open_capture, steps_from_events
from benchtool.procedure import Engine, Limit, Measurement, SimFeed, SimulatedHand, load_procedure
from benchtool.procedure.definition import default_procedure_path
from benchtool.procedure.measure import worst
from benchtool.sources.simulated import SimulatedADIS16405

ROOT = Path(__file__).resolve().parent.parent


def short_procedure(path: Path, **sections) -> Path:
    """The default procedure with a short warm-up criterion, static capture and attitude (the
    tracks keep their 15 s: the fit needs their large rotations), plus ``sections`` overrides."""
    raw = tomllib.loads(default_procedure_path().read_text("utf-8"))
    short = {
        "warmup": {"stability_window_s": 5.0, "limits": {"temperature_c": {"low": 33.0, "high": 35.0},
                                                         "slope_c_per_min": {"low": -2.5, "high": 2.5}}},
        "static": {"duration_s": 8.0},
        "attitude": {"duration_s": 1.5},
    }
    for d in (short, sections):
        for sec, vals in d.items():
            tgt = raw.setdefault(sec, {})
            for k, v in vals.items():
                if k == "limits":
                    tgt.setdefault("limits", {}).update(v)
                else:
                    tgt[k] = v
    path.write_text(tomlw.dumps(raw), encoding="utf-8")
    return path


def events_of(capture_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (capture_dir / "events.jsonl").read_text("utf-8").splitlines() if x.strip()]


def wait_until(cond, timeout: float, step: float = 0.02) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(step)
    return cond()


HANG_S = 60.0  # bounds a real hang only: a live session's waits are on its state, not on the wall clock


def longest_session_s(p) -> float:
    """The most sample time a session of procedure ``p`` takes while it gets anywhere: the connect
    and warm-up timeouts, every still step restarted as often as allowed and every track (extras
    too) attempted as often as allowed. A session past that goes round in circles."""
    stills = (p.static.duration_s + p.attitude.duration_s) * (p.static.max_restarts + 1)
    tracks = (p.tracks.count + p.tracks.extra_max) * p.tracks.max_attempts * p.tracks.duration_s
    return p.connect.timeout_s + p.warmup.timeout_s + stills + tracks


def session_at(st) -> str:
    """Where a session is, for a failure message: step, status, phase, track, sample time, message."""
    if st is None:
        return "no state from the engine yet"
    tr = f" track {st.track['k']} attempt {st.track['attempt']}" if st.track and st.step == "tracks" else ""
    link = f", link {st.link.get('status')}" + (f" ({st.link_problem})" if st.link_problem else "")
    return (f"{st.step} {st.status}{' ' + st.phase if st.phase else ''}{tr} at {st.sample_time_s:.1f} s of sample "
            f"time{link}: {st.message or st.instruction}")


class HangWatch:
    """A live session's hang, whatever the host's speed: :meth:`check` fails, saying where the
    session is, when its sample time has stood still for HANG_S of wall time (the simulated hand
    waits for the session, so nothing else stops it) or has run past the longest session its
    procedure allows (going round in circles). A loaded machine only makes both take longer."""

    def __init__(self, eng) -> None:
        self.eng = eng
        self.budget_s = longest_session_s(eng.p)
        self.t_s, self.since = None, time.monotonic()  # the session's sample time, and when it last moved

    def check(self):
        """The engine's latest state, after the checks."""
        st = self.eng.latest
        now = time.monotonic()
        t_s = st.sample_time_s if st is not None else None
        if t_s != self.t_s:
            self.t_s, self.since = t_s, now
        elif now - self.since > HANG_S:
            raise AssertionError(f"the session stood still for {HANG_S:g} s: {session_at(st)}")
        if t_s is not None and t_s > self.budget_s:
            raise AssertionError(f"the session did not get there in {self.budget_s:.0f} s of sample time (the longest "
                                 f"this procedure allows): {session_at(st)}")
        return st


def wait_session(eng, until=None) -> None:
    """Wait (a thread's test) until ``until(state)`` or the session ends; fails on a hang only
    (:class:`HangWatch`), not after so many seconds of a possibly loaded machine."""
    watch = HangWatch(eng)
    while not eng.finished.is_set():
        st = watch.check()
        if until is not None and st is not None and until(st):
            return
        time.sleep(0.02)


# --- importable without Textual ------------------------------------------------------------------


def test_engine_and_headless_session_import_without_textual():
    code = ("import sys, benchtool.procedure, benchtool.session; "
            "from benchtool.procedure import Engine, SimFeed; "
            "assert 'textual' not in sys.modules, 'textual imported'; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_in_process_import_keeps_textual_out():
    """Import the engine afresh with Textual hidden (pytest plugins may have loaded it already),
    then put every module back as it was."""
    mine = ("benchtool.procedure", "benchtool.session")
    saved = {k: v for k, v in sys.modules.items()
             if k == "textual" or k.startswith("textual.") or any(k == m or k.startswith(m + ".") for m in mine)}

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name == "textual" or name.startswith("textual."):
                raise ImportError(f"{name} must not be imported by the engine")
            return None

    blocker = Block()
    for k in saved:
        del sys.modules[k]
    sys.meta_path.insert(0, blocker)
    try:
        import benchtool.procedure  # noqa: F401
        import benchtool.session  # noqa: F401

        assert "textual" not in sys.modules
    finally:
        sys.meta_path.remove(blocker)
        for k in [k for k in sys.modules if any(k == m or k.startswith(m + ".") for m in mine)]:
            del sys.modules[k]
        sys.modules.update(saved)


# --- procedure files -----------------------------------------------------------------------------


def test_default_procedure_is_the_papers_with_the_tracks_the_data_need():
    p = load_procedure(default_procedure_path())
    assert p.name == "adis16405-simulated-identification"
    assert p.warmup.target_temp_c == 34.0
    # the paper's 15 s tracks, as many as give 9 poses (the references self-calibrate) and let the
    # data set the cross terms under the alignment prior
    assert p.tracks.count == 8 and p.tracks.duration_s == 15.0
    assert p.fit.method == "3d" and p.fit.prior == "auto"
    # the σ limit on cross-coupling is well inside the prior's width (0.0101): it judges the data
    from benchtool.fit import threed

    assert p.fit.limit("cross_sigma").high <= threed.PRIOR_CROSS_SIGMA_ALIGNMENT / 4
    # the paper's own procedure stays: its three tracks and its grid search
    pp = load_procedure(ROOT / "procedures" / "adis16405-paper.toml")
    assert pp.tracks.count == 3 and pp.fit.method == "paper" and pp.tracks.duration_s == 15.0
    assert p.static.limit("arw_deg_per_sqrt_hr").check(2.0) == "pass"
    assert p.step_keys == ["connect", "identify", "warmup", "static", "attitude", "tracks", "fit", "save"]
    # units are in every key name of the file
    raw = tomllib.loads(default_procedure_path().read_text("utf-8"))
    for sec in ("connect", "warmup", "rest", "static", "attitude", "tracks"):
        for k in raw[sec]:
            if k in ("limits", "count", "extra_max", "max_attempts", "max_restarts", "expected_prod_id"):
                continue
            assert k.endswith(("_s", "_c", "_dps", "_g", "_gauss", "_deg", "margin", "marginal")), f"{sec}.{k}"


def test_noise_procedure_runs_static_only():
    p = load_procedure(ROOT / "procedures" / "adis16405-noise.toml")
    assert p.step_keys == ["connect", "identify", "warmup", "static", "save"]
    assert "temperature_c" in p.static.limits


BAD = [
    ('schema = "nope"\nname = "x"', "schema must be"),
    ('schema = "benchtool.procedure/1"', "name must be"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[warmup]\nstability_window_s = "20"', "warmup.stability_window_s must be a number > 0"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[warmup]\ntarget_temp_k = 307', "unknown key warmup.target_temp_k"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[tracks]\ncount = -1', "tracks.count must be an integer >= 0"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[static.limits]\nfoo_dps = { high = 1 }', "unknown limit static.limits.foo_dps"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[static.limits]\ngyro_sigma_dps = { high = 1, marginal_high = 2 }',
     "marginal bounds must lie inside"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[static.limits]\ngyro_sigma_dps = { hi = 1 }', "unknown key 'hi'"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[tracks]\nduration_s = 4.0\nrest_s = 2.5', "must be longer than"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[fit]\nmethod = "magic"', "fit.method must be one of"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[fit]\nprior = "narrow"', "fit.prior must be one of"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[simulate]\ntracks = ["wobbly"]', "unknown kind 'wobbly'"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[bogus]\na = 1', "unknown section or key 'bogus'"),
    ('schema = "benchtool.procedure/1"\nname = "x"\n[warmup]\ntarget_temp_c = 40.0\n[warmup.limits]\n'
     'temperature_c = { low = 33.0, high = 35.0 }', "does not contain the target"),
    ("this is = not toml =", "not valid TOML"),
]


@pytest.mark.parametrize("text,msg", BAD)
def test_bad_procedures_give_one_line_errors(tmp_path, text, msg):
    f = tmp_path / "p.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(BenchtoolError) as ei:
        load_procedure(f)
    s = str(ei.value)
    assert msg in s and "\n" not in s and str(f) in s


def test_missing_procedure_file(tmp_path):
    with pytest.raises(BenchtoolError, match="no such file"):
        load_procedure(tmp_path / "absent.toml")


def test_replace_validates():
    p = load_procedure()
    q = p.replace(static={"duration_s": 5.0})
    assert q.static.duration_s == 5.0 and p.static.duration_s == 30.0
    with pytest.raises(BenchtoolError):
        p.replace(static={"duration_s": -1})


# --- measurements --------------------------------------------------------------------------------


def test_limits_pass_marginal_fail():
    lim = Limit(low=33.5, high=34.5, marginal_low=33.7, marginal_high=34.3)
    assert lim.check(34.0) == "pass"
    assert lim.check(33.6) == "marginal" and lim.check(34.4) == "marginal"
    assert lim.check(33.4) == "fail" and lim.check(34.6) == "fail"
    assert lim.check(float("nan")) == "fail" and lim.check(None) == "fail"
    assert Limit(high=0).check(0) == "pass" and Limit(high=0).check(1) == "fail"
    m = Measurement.judge("temperature_c", 33.6, "°C", lim, label="temperature", fmt=".2f")
    assert m.outcome == "marginal" and "33.60 °C" in m.line() and "MARGINAL" in m.line()
    assert m.to_dict()["limit"] == {"low": 33.5, "high": 34.5, "marginal_low": 33.7, "marginal_high": 34.3}
    assert worst([Measurement.info("a", 1), m]) == "marginal"
    assert Measurement.info("x", float("nan")).to_dict()["value"] is None


# --- sessions: the in-process feed (deterministic, fast) -------------------------------------------


def _sync_engine(tmp_path, proc, *, seed=1, auto=True, plan=(), serial=None, **kw):
    kw.setdefault("emit_interval_s", 0.0)  # a state after every chunk: independent of the wall clock
    sen = SimulatedADIS16405(seed)
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen, plan or proc.simulate.tracks), auto=auto,
                 serial=serial, **kw)
    return eng, SimFeed(sen, cw), sen, cw


def test_sync_session_passes_and_records_steps(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml", simulate={"tracks": ["normal", "saturating"]}))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc)
    feed.run(eng, max_s=400)
    cw.close()
    assert eng.outcome == "pass", eng.end_reason
    ev = events_of(tmp_path / "cap")
    steps = steps_from_events(ev)
    kinds = [s["kind"] for s in steps]
    assert kinds[:5] == ["connect", "identify", "warmup", "static", "attitude"]
    tracks = [s for s in steps if s["kind"] == "track"]
    # track2's first attempt (the saturating one) is superseded by its redo
    assert [(t["step"], t["outcome"]) for t in tracks] == [("track1", "pass"), ("track2", "redo"), ("track2", "pass")] + [
        (f"track{k}", "pass") for k in range(3, proc.tracks.count + 1)]
    rej = next(e for e in ev if e["event"] == "step_end" and e["step"] == "track2" and e["outcome"] == "redo")
    assert rej["result"] == "fail" and rej["reason"].startswith("Track 2 rejected: saturation")
    for s in steps:
        assert s["start_sample"] is not None and s["end_sample"] >= s["start_sample"]
    assert ev[-1]["event"] == "end" and ev[-1]["outcome"] == "pass"
    meta = json.loads((tmp_path / "cap" / "meta.json").read_text())
    assert meta["outcome"] == "pass" and meta["serial"] == "SIM-00001" and meta["procedure"] == proc.name
    prof = tomllib.loads((tmp_path / "profiles" / "SIM-00001" / "current.toml").read_text())
    assert prof["session"]["outcome"] == "pass" and prof["session"]["capture"] == str(tmp_path / "cap")
    # the capture replays to the same calibration (the record is complete and consistent)
    from benchtool.replay import replay_capture

    rep = replay_capture(tmp_path / "cap", save=False)
    assert np.allclose(rep.profile["gyro"]["bias_dps"], prof["gyro"]["bias_dps"], atol=1e-9)
    assert np.allclose(rep.profile["gyro"]["scale"], prof["gyro"]["scale"], atol=1e-9)
    assert np.allclose(rep.profile["gyro"]["cross"], prof["gyro"]["cross"], atol=1e-9)


def test_advice_after_each_track(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc)
    seen = {}

    def watch(e):
        st = e.latest
        n = len(e.accepted_tracks)
        if st is not None and st.advice and n not in seen:
            seen[n] = st.advice

    feed.run(eng, max_s=400, commands=watch)
    cw.close()
    assert set(seen) >= {1, 2, 3}
    one = seen[1]
    assert one["undetermined"] > 0 and one["next_axis"] in "xyz"
    assert any(s[1] is None for s in one["sigmas"][3:])  # scale/cross not yet determined by one track
    assert all(s[1] is not None for s in one["sigmas"][:3])  # the bias is (static capture)
    three = seen[3]
    assert three["undetermined"] == 0 and all(s[1] is not None and s[1] < 0.01 for s in three["sigmas"][3:])
    assert three["text"].startswith("next: turn mostly about ")


def test_motion_during_static_restarts_it(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc)
    bumped = []

    def bump(e):
        st = e.latest
        if not bumped and st is not None and st.step == "static" and (st.progress or 0) > 0.4:
            sen.turn([15.0, 0.0, 0.0], 0.5)  # someone nudges the bench
            bumped.append(e.n)

    feed.run(eng, max_s=400, commands=bump)
    cw.close()
    assert bumped and eng.outcome == "pass"
    ev = events_of(tmp_path / "cap")
    st = [e for e in ev if e["event"] == "step_end" and e["step"] == "static"]
    assert st[0]["outcome"] == "redo" and "motion detected" in st[0]["reason"]
    assert st[-1]["outcome"] == "pass" and st[-1]["sample"] > bumped[0]
    assert any(e["event"] == "warning" and "motion detected" in e["message"] for e in ev)


def test_warmup_override_needs_a_reason_and_is_recorded(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml", warmup={"stability_window_s": 20.0, "limits": {
        "temperature_c": {"low": 33.9, "high": 34.1}, "slope_c_per_min": {"low": -0.01, "high": 0.01}}}))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc, auto=False)
    done = []

    def operator(e):
        st = e.latest
        if st is None:
            return
        if st.step in ("connect", "identify") and st.status == "done":
            e.handle_command("next")
        elif st.step == "warmup" and st.sample_time_s > 10 and not done:
            e.handle_command("override", reason="")
            assert "needs a reason" in e.latest.message and e.latest.status == "running"
            e.handle_command("override", reason="heater is broken; calibrating at room temperature")
            done.append(e.latest.step)

    feed.run(eng, until=lambda e: bool(done), max_s=60, commands=operator)
    st = eng.latest
    assert st.step_info("warmup").outcome == "overridden"
    eng.handle_command("abort", reason="test over")
    cw.close()
    ev = events_of(tmp_path / "cap")
    ov = [e for e in ev if e["event"] == "input" and e.get("action") == "override"]
    assert ov and ov[0]["reason"].startswith("heater is broken")
    wend = next(e for e in ev if e["event"] == "step_end" and e["step"] == "warmup")
    assert wend["outcome"] == "pass" and wend["override"].startswith("heater")
    meta = json.loads((tmp_path / "cap" / "meta.json").read_text())
    assert meta["overrides"][0]["step"] == "warmup" and meta["outcome"] == "aborted"


def test_no_serial_in_auto_fails_clearly(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    sen = SimulatedADIS16405(1, serial="")
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen), auto=True, emit_interval_s=0)
    SimFeed(sen, cw).run(eng, max_s=30)
    cw.close()
    assert eng.outcome == "fail" and "pass --serial" in eng.end_reason


def test_operator_types_a_serial(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    sen = SimulatedADIS16405(1, serial="")
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen), auto=False, emit_interval_s=0)
    feed = SimFeed(sen, cw)
    feed.run(eng, until=lambda e: e.latest is not None and e.latest.step == "identify", max_s=10,
             commands=lambda e: e.latest and e.latest.status == "done" and e.handle_command("next"))
    assert eng.latest.status == "input" and "serial" in eng.latest.commands
    eng.handle_command("serial", value="bad/serial")
    assert "invalid serial" in eng.latest.message and eng.latest.status == "input"
    eng.handle_command("serial", value="UNIT-42")
    assert eng.serial == "UNIT-42" and eng.latest.status == "done"
    eng.handle_command("abort")
    cw.close()
    ev = events_of(tmp_path / "cap")
    assert any(e["event"] == "input" and e.get("serial") == "UNIT-42" and e["source"] == "operator" for e in ev)


# --- sessions over a real pty (threads, time compressed) -----------------------------------------


def test_pty_session_auto_with_a_rejected_track(tmp_path):
    from benchtool.session import SimBench, run_session

    proc = load_procedure(short_procedure(tmp_path / "p.toml", simulate={"tracks": ["normal", "saturating"]}))
    bench = SimBench(seed=4, speed=30)
    eng = run_session(proc, bench=bench, capture_dir=tmp_path / "cap", profiles_dir=tmp_path / "prof", auto=True)
    states = []
    eng.on_state = states.append
    try:
        eng.start()
        wait_session(eng)
    finally:
        bench.stop()
        eng.capture.close()
    assert eng.outcome == "pass", eng.end_reason
    reps = eng.latest.track_reports
    assert sorted(r["track"] for r in reps if r["accepted"]) == list(range(1, proc.tracks.count + 1))
    rej = [r for r in reps if not r["accepted"]]
    assert rej[0]["track"] == 2 and rej[0]["hand"] == "saturating" and "saturation" in rej[0]["reason"]
    s = json.loads((tmp_path / "cap" / "meta.json").read_text())
    assert s["outcome"] == "pass"
    cap = open_capture(tmp_path / "cap")
    assert cap.decoded.stats.dropped == 0 and cap.decoded.stats.frames >= eng.n  # the tail after the end is kept too
    # states came at a bounded rate (coalesced, not one per sample)
    assert len(states) < 40 * 60


def test_unplugged_mid_step_clear_message_capture_kept_and_redone(tmp_path):
    from benchtool.session import SimBench, run_session

    proc = load_procedure(short_procedure(tmp_path / "p.toml", static={"duration_s": 20.0}))
    bench = SimBench(seed=5, speed=20)
    eng = run_session(proc, bench=bench, capture_dir=tmp_path / "cap", profiles_dir=tmp_path / "prof", auto=True)

    cut = []

    def cut_in_static(st):
        # the cable comes out 5 s into the static capture: a sample, not a wall-clock moment (the
        # stream runs up to the step's end ahead of the session). Placed as the step's first state
        # is emitted, the sensor at most 6 s past the step's start, 14 s short of its end: a late
        # placement cuts as soon as it is seen, still inside the step.
        i_start = eng.step("static").i_start
        if st.step == "static" and i_start is not None and not cut:
            cut.append(eng.index_to_sensor(i_start) + int(5.0 * bench.sensor.sample_rate_hz))
            bench.unplug(at_sample=cut[0])

    eng.on_state = cut_in_static
    try:
        eng.start()
        wait_session(eng, until=lambda st: bench.sims[0].unplugged_at is not None)
        t_unplug = bench.sims[0].unplugged_at
        assert wait_until(lambda: eng.latest.link_problem is not None, 2.0), "no message within 2 s"
        dt = time.monotonic() - t_unplug
        msg = eng.latest.link_problem
        assert "disconnected" in msg and str(tmp_path / "cap") in msg and "reconnect" in msg
        assert (tmp_path / "cap" / "raw.bin").stat().st_size > 0
        # --auto reconnects (the simulated bridge is plugged back in) and redoes the step
        wait_session(eng)
    finally:
        bench.stop()
        eng.capture.close()
    assert dt < 2.0
    assert eng.outcome == "pass", eng.end_reason
    ev = events_of(tmp_path / "cap")
    st = [e for e in ev if e["event"] == "step_end" and e["step"] == "static"]
    assert st[0]["outcome"] == "redo" and "link lost" in st[0]["reason"]
    assert st[-1]["outcome"] == "pass"
    assert any(e["event"] == "input" and e.get("action") == "reconnect" for e in ev)
    assert any(e["event"] == "warning" and "link lost" in e.get("message", "") for e in ev)
    # the capture replays: the redone static capture is the one used
    from benchtool.replay import replay_capture

    rep = replay_capture(tmp_path / "cap", save=False)
    assert rep.analysis.fit.tracks_used >= 3


def test_real_device_auto_tracks_wait_for_motion_and_time_out(tmp_path):
    """--port --auto: nobody moves the sensor: the track waits for motion, then times out."""
    from benchtool.session import SimBench

    proc = load_procedure(short_procedure(tmp_path / "p.toml", tracks={"motion_timeout_s": 4.0, "max_attempts": 1}))
    bench = SimBench(seed=6, speed=20)
    cw = CaptureWriter(tmp_path / "cap", background_sync=True)
    eng = Engine(proc, cw, profiles_dir=tmp_path / "prof", hand=None, auto=True)  # no simulated hand
    eng.attach_source(bench.open_source(cw, eng.source_callback()), bench.port)
    try:
        eng.start()
        wait_session(eng)
    finally:
        bench.stop()
        cw.close()
    assert eng.outcome == "fail"
    assert "no motion within 4 s" in eng.end_reason and "timed out" in eng.end_reason


def test_slow_motion_during_static_restarts_and_completes_when_still(tmp_path):
    """A hand moving the sensor during the static capture starts slowly (a raised-cosine rate
    from zero): the first windows of the motion look quiet. The resting reference must come from
    the still stretch after the motion, never from those windows: the step completes."""
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc)
    moved = []

    def hand(e):
        st = e.latest
        if not moved and st is not None and st.step == "static" and (st.progress or 0) > 0.4:
            sen.turn([35.0, 0.0, 12.0], 5.0)  # slowly at first, then a turn of 37°, then still
            moved.append((e.n, sen.queue_end_s))

    feed.run(eng, until=lambda e: e.step("static").status == "done" or e.i_step > e.steps.index(e.step("static")),
             max_s=200, commands=hand)
    cw.close()
    assert moved
    st = eng.step("static")
    assert st.status == "done", st.message
    ev = events_of(tmp_path / "cap")
    ends = [e for e in ev if e["event"] == "step_end" and e["step"] == "static"]
    assert ends[0]["outcome"] == "redo" and "motion detected" in ends[0]["reason"]
    assert ends[-1]["outcome"] == "pass"
    starts = [e for e in ev if e["event"] == "step_start" and e["step"] == "static"]
    # the capture that passed began after the hand had stopped (its truth: the queue's end)
    t_stop = sen.sample_at(moved[0][1])
    assert starts[-1]["sample"] >= t_stop - 5
    assert np.all(np.abs(np.asarray(st.stats["mean_dps"]) - sen.errors.gyro_bias_dps) < 0.1)


def test_magnet_at_the_attitude_step_stops_it_before_going_on(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml", attitude={"duration_s": 3.0}))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc, auto=False)
    placed = []

    def operator(e):
        st = e.latest
        if st is None:
            return
        if st.step == "attitude" and st.status == "running" and (st.progress or 0) > 0.3 and not placed:
            sen.place_magnet([0.0, 0.06, 0.03])  # 67 mgauss
            placed.append(e.n)
        elif st.status == "done" and "next" in st.commands and st.step != "attitude":
            e.handle_command("next")

    feed.run(eng, until=lambda e: e.step("attitude").status in ("failed", "done"), max_s=200, commands=operator)
    att = eng.step("attitude")
    assert placed and att.status == "failed", att.message
    assert "Magnetic disturbance" in att.message and "mgauss" in att.message
    # shown within half a second (sample time) of the magnet's arrival
    t_fail = eng.t_last_us
    assert (t_fail - eng.t_us_at(placed[0])) * 1e-6 < 0.6
    assert eng.latest.step == "attitude" and "redo" in eng.latest.commands and "override" in eng.latest.commands
    sen.magnets.clear()  # the magnet is taken away: the redo passes
    eng.handle_command("redo")
    feed.run(eng, until=lambda e: e.step("attitude").status in ("failed", "done"), max_s=30)
    assert att.status == "done", att.message
    eng.handle_command("abort")
    cw.close()


def test_magnet_during_a_track_asks_keep_or_redo_and_says_the_cost(tmp_path):
    proc = load_procedure(short_procedure(tmp_path / "p.toml"))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc, auto=False)
    seen = {}

    def operator(e):
        st = e.latest
        if st is None:
            return
        tr = e.step("tracks")
        if st.step == "tracks" and st.status == "running" and tr.k == 2 and st.phase == "MOVE NOW" \
                and "placed" not in seen:
            sen.place_magnet([0.05, -0.05, 0.04])
            seen["placed"] = e.n
        if st.step == "tracks" and st.status == "failed":
            seen.setdefault("failed", st)
            return
        if st.status == "done" and "next" in st.commands:
            e.handle_command("next")
        elif "start" in st.commands:
            e.handle_command("start")

    feed.run(eng, until=lambda e: "failed" in seen, max_s=400, commands=operator)
    st = seen["failed"]
    assert "magnetic disturbance" in st.message and "Gravity-only costs" in st.message
    print(st.message)
    assert "keep" in st.commands and "redo" in st.commands
    eng.handle_command("keep")
    assert eng.step("tracks").status == "done"
    assert len(eng.accepted_tracks) == 2
    assert eng.latest.track_reports[-1]["gravity_only"] is True
    # the choice goes with the track to the session's fit, and into the capture for replay
    assert eng.accepted_tracks[-1]["gravity_only"] is True and eng.accepted_tracks[-1]["kept_by"] == "operator"
    eng.handle_command("abort")
    cw.close()
    ev = events_of(tmp_path / "cap")
    t2 = [e for e in ev if e["event"] == "step_end" and e["step"] == "track2"]
    assert t2[-1]["outcome"] == "pass" and t2[-1]["gravity_only"] is True and "magnetic" in t2[-1]
    assert t2[-1]["kept_by"] == "operator"
    assert any(e["event"] == "input" and e.get("action") == "keep_gravity_only" for e in ev)
    from benchtool.procedure import analysis as an
    from benchtool.replay import usable_steps

    dc = open_capture(tmp_path / "cap").decoded
    steps = usable_steps(steps_from_events(ev), dc.stats.frames)
    assert [s.get("kept_by") for s in steps if s["kind"] == "track"] == [None, "operator"]
    _, fd = an.fit_data(dc.batch, steps, proc.warmup.target_temp_c)
    assert [t.name for t in fd.tracks if t.gravity_only] == ["track2"]
    assert any(f.startswith("magnetic disturbance: kept gravity-only by the operator") for f in fd.tracks[1].flags)
    assert any(n.startswith("track2 kept gravity-only by the operator") for n in fd.notes), fd.notes


REAL_WARMUP = {"stability_window_s": 20.0, "limits": {
    "temperature_c": {"low": 33.5, "high": 34.5, "marginal_low": 33.7, "marginal_high": 34.3},
    "slope_c_per_min": {"low": -0.3, "high": 0.3, "marginal_low": -0.2, "marginal_high": 0.2}}}


def _warmup_run(tmp_path, monkeypatch, *, noise_c=None, max_s=600.0, **sensor_kw):
    from benchtool.sources.simulated import sensor, truth

    if noise_c is not None:
        monkeypatch.setattr(sensor, "TEMP_NOISE_C", noise_c)
        monkeypatch.setattr(truth, "TEMP_NOISE_C", noise_c)
    proc = load_procedure(short_procedure(tmp_path / "p.toml", warmup=REAL_WARMUP))
    sen = SimulatedADIS16405(3, **sensor_kw)
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen), auto=True, emit_interval_s=0)
    shown = []

    def watch(e):
        st = e.latest
        if st is not None and st.step == "warmup":
            shown.extend((m.name, m.outcome, m.status_text) for m in st.measurements)

    SimFeed(sen, cw).run(eng, until=lambda e: e.step("warmup").status in ("done", "failed"), max_s=max_s,
                         commands=watch)
    eng.handle_command("abort")
    cw.close()
    return eng, shown


def test_warmup_with_bare_temp_out_steps_settles(tmp_path, monkeypatch):
    """No noise to dither TEMP_OUT: the reading moves in 0.14 °C steps. A step inside the slope
    window is not instability; the step completes at the target, and never shows FAIL meanwhile."""
    eng, shown = _warmup_run(tmp_path, monkeypatch, noise_c=0.0, warmup_tau_s=40.0)
    w = eng.step("warmup")
    assert w.status == "done", w.message
    assert "Stable at" in w.message
    assert abs(w.ms.get("temperature_c").value - 34.0) < 0.3
    assert not any(o == "fail" for _, o, _ in shown), "a warm-up on its way must not show FAIL"
    assert any(t == "WARMING" for _, _, t in shown)


def test_slow_warmup_shows_warming_then_passes(tmp_path, monkeypatch):
    eng, shown = _warmup_run(tmp_path, monkeypatch, warmup_tau_s=120.0, max_s=1200)
    w = eng.step("warmup")
    assert w.status == "done", w.message
    assert not any(o == "fail" for _, o, _ in shown)


def test_stalled_heater_goes_on_with_a_warning_saying_how_far_off(tmp_path, monkeypatch):
    eng, shown = _warmup_run(tmp_path, monkeypatch, target_temp_c=33.2, warmup_tau_s=30.0)
    w = eng.step("warmup")
    assert w.status == "done" and w.outcome == "marginal", w.message
    assert "stalled at 33.2" in w.message and "short of the 34 °C target" in w.message
    assert any("stalled" in x for x in eng.warnings)


def test_heater_far_off_target_does_not_go_on(tmp_path, monkeypatch):
    eng, shown = _warmup_run(tmp_path, monkeypatch, target_temp_c=30.0, warmup_tau_s=20.0, max_s=300)
    w = eng.step("warmup")
    assert w.status == "running" and "stalled" in w.message and "check the heater" in w.message


def test_track_ending_in_an_earlier_pose_is_marginal_and_says_turn_to_a_new_attitude(tmp_path):
    """Track 3 undoes track 2 (the hand turns it back): it ends where track 1 ended. The track check
    says so when it judges the end rest (marginal: the rotation is large, the pose adds nothing to
    the accelerometer's calibration); fresh poses pass; a procedure's low limit rejects it; the
    guidance for more tracks asks for a new attitude."""
    proc = load_procedure(short_procedure(tmp_path / "p.toml", tracks={"count": 3}))
    eng, feed, sen, cw = _sync_engine(tmp_path, proc, plan=["normal", "normal", "back"])
    feed.run(eng, until=lambda e: len(e.accepted_tracks) >= 3, max_s=200)
    tr = eng.step("tracks")
    ends = [e for e in events_of(tmp_path / "cap") if e["event"] == "step_end" and e.get("kind") == "track"]
    pose = {e["step"]: next(m for m in e["measurements"] if m["name"] == "new_pose_deg") for e in ends}
    # the truth: track 3's end attitude is track 1's (the reverse of track 2's motion)
    t1, _, t3 = sen.tracks[:3]
    assert np.allclose(t3.q_end, t1.q_end, atol=1e-9) or np.allclose(t3.q_end, -t1.q_end, atol=1e-9)
    assert pose["track1"]["outcome"] == pose["track2"]["outcome"] == "pass"
    assert pose["track1"]["value"] > 30 and pose["track2"]["value"] > 30
    assert pose["track3"]["outcome"] == "marginal" and pose["track3"]["value"] < 1.0, pose["track3"]
    assert ends[-1]["outcome"] == "pass" and ends[-1]["result"] == "marginal" and ends[-1]["rotation_deg"] > 60
    note = tr.reports[-1]["note"]
    assert note.startswith("ended where track 1 ended (") and note.endswith("turn to a new attitude next")
    assert [r["note"] for r in tr.reports[:2]] == ["", ""]
    t3_log = next(x for x in eng.log if x["message"].startswith("Track 3 accepted"))  # the --auto log's line
    assert any("new pose" in n and "track 1 ended" in n for n in t3_log["notes"]), t3_log
    # the line fits an 80x24 panel (78 columns) whatever the pose it names
    from benchtool.procedure import analysis as an

    for where in ("the static capture was", "it started", "track 10 ended"):
        assert len("  " + an.pose_note(where, 99.9)) <= 78
    # the fit's guidance for more tracks asks for a new attitude
    b = eng.batch(0, eng.n)
    short = an.fit_shortfall(b, [eng.fit_static()] + eng.accepted_tracks[:2], target_temp_c=proc.warmup.target_temp_c,
                             min_tracks=3, extra_left=2)
    assert "one more track to a new attitude, turning mostly about" in short, short
    cw.close()
    # a procedure that requires new poses rejects the repeat (same data, judged again)
    strict = load_procedure(short_procedure(tmp_path / "s.toml", tracks={"limits": {"new_pose_deg": {"low": 5.0}}}))
    st = eng.fit_static()
    chk = an.check_track(eng.batch(st["start"], eng.n), st["start"], st, eng.accepted_tracks[2], procedure=strict,
                         gyro_range_dps=300.0, initial=eng.initial_attitude, dropped=0,
                         poses=tr.earlier_poses()[1:])
    assert not chk.accepted and chk.reason.startswith("no new pose: new pose"), chk.reason


def _edges_session(tmp_path, chunk_s):
    """A short --auto session on the deterministic feed, track 1's first attempt too fast."""
    tmp_path.mkdir()
    loose = {"limits": {"cross_sigma": {"high": 1.0}, "scale_sigma": {"high": 1.0}, "drift_after_dpm": {"high": 100.0}}}
    proc = load_procedure(short_procedure(tmp_path / "p.toml", tracks={"count": 3}, fit=loose))
    sen = SimulatedADIS16405(1)
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen, ["saturating"]), auto=True,
                 emit_interval_s=0.0)
    SimFeed(sen, cw, chunk_s=chunk_s).run(eng, max_s=400)
    cw.close()
    assert eng.outcome == "pass", eng.end_reason
    return eng, sen, events_of(tmp_path / "cap")


def test_event_samples_are_sample_time_whatever_the_batch_size(tmp_path):
    """The saturation rejection is recorded at the sample where the rate crossed the limit, the fit
    and the save at the sample where the last track ended (in --auto): the simulator's truth within
    a sample or two, the same with 0.25 s and 0.37 s batches (they were the batches' ends: up to a
    batch late)."""
    runs = {c: _edges_session(tmp_path / f"c{c}", c) for c in (0.25, 0.37)}
    got = {}
    for c, (eng, sen, ev) in runs.items():
        rej = next(e for e in ev if e["event"] == "step_end" and e["step"] == "track1" and e["outcome"] == "redo")
        sat = sen.tracks[0]
        assert sat.saturating
        # truth: the first sample whose noise-free rate output (the hand's body rate through the
        # simulated gyro's scale, cross-coupling and bias) is beyond the limit (95 % of ±300 °/s)
        k = np.arange(sat.motion_start, sat.motion_end)
        w = np.degrees(sat.bumps.rate(k / sen.sample_rate_hz - sat.t_motion_start_s))
        out = np.abs(w @ sen.errors.gyro_matrix.T + sen.errors.gyro_bias_dps).max(axis=1)
        k_true = eng.sensor_to_index(int(k[np.argmax(out > 0.95 * 300.0)]))
        assert rej["sample"] == rej["over_sample"] and abs(rej["sample"] - k_true) <= 2, (rej["sample"], k_true)
        assert rej["rejected_after_s"] > 0.0  # decided at the end of the batch that carried it, later
        last = sen.tracks[-1]
        end_true = eng.sensor_to_index(last.end)
        fit = [e for e in ev if e.get("step") == "fit" and e["event"] in ("step_start", "step_end")]
        save = [e for e in ev if e.get("step") == "save" and e["event"] in ("step_start", "step_end")]
        t_last = [e for e in ev if e["event"] == "step_end" and e.get("kind") == "track"][-1]
        assert abs(t_last["sample"] - end_true) <= 2
        assert {e["sample"] for e in fit[-2:] + save} == {t_last["sample"]}, (fit, save, t_last["sample"])
        got[c] = (rej["sample"] - k_true, [e["sample"] - end_true for e in fit + save])
    # the in-process feed has no hold (the hand starts each attempt at the batch being processed), so
    # the sessions' absolute samples differ; what the events record against the truth does not (the
    # crossing within the noise's sample or two; the fit's and the save's exactly)
    assert abs(got[0.25][0] - got[0.37][0]) <= 2 and got[0.25][1] == got[0.37][1] == [0, 0, 0, 0], got
