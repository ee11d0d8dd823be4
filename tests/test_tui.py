"""The terminal UI driven headless with Textual's Pilot at 80x24: whole sessions against the
simulated ADIS16405 over a real pty (time compressed) with a rejected track redone, an abort, an
unplugged cable; snapshots of the warm-up, track and results screens (deterministic: the states
come from the in-process simulated feed with a fixed seed)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time
import tomllib

import pytest
from textual import events

from benchtool.capture import CaptureWriter, open_capture
import numpy as np
from benchtool.procedure import Engine, SimFeed, SimulatedHand, load_procedure
from benchtool.session import SimBench, run_session
from benchtool.sources.simulated import SimulatedADIS16405
from benchtool.tui.app import ConfirmScreen, SessionApp

from test_procedure import HANG_S, HangWatch, events_of, session_at, short_procedure

SIZE = (80, 24)
SPEED = 20  # the pty, the reader, the engine and the UI in one process: 20x real time keeps up

try:  # pytest-textual-snapshot (test extra); without it the text checks below still run
    import pytest_textual_snapshot  # noqa: F401

    HAVE_SNAPSHOT = True
except ImportError:  # pragma: no cover
    HAVE_SNAPSHOT = False


# --- helpers -------------------------------------------------------------------------------------


async def press(pilot, key: str) -> None:
    """A key press through the app's bindings, as the terminal sends it. (Pilot.press waits for
    the CPU to go idle, which it never does while the simulator streams.)"""
    ch = {"enter": "\r", "space": " ", "escape": "\x1b", "ctrl+c": "\x03"}.get(key, key if len(key) == 1 else None)
    pilot.app.post_message(events.Key(key, ch))
    await pilot.pause(0.02)


async def poll(seconds: float) -> None:
    """Let the app run (its messages, its redraws: the same event loop) for ``seconds`` between two
    looks at a state. Not Pilot.pause: that first walks every widget of the screen through its
    message queue and waits for each, a round trip that cost the live tests' polls (every 10-30 ms
    for a whole session) most of their CPU; a key pressed is still followed by one (see press)."""
    await asyncio.sleep(seconds)


async def wait_for(pilot, cond, timeout: float = HANG_S) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        await poll(0.03)
    return cond()


async def wait_on(pilot, cond, what: str, timeout: float = HANG_S) -> None:
    """Wait for ``cond`` (a state of the app or the engine); fail naming ``what`` after a hang."""
    assert await wait_for(pilot, cond, timeout), f"{what}: not within {timeout:g} s"


def screen_text(app) -> str:
    return "\n".join(strip.text.rstrip() for strip in app.screen._compositor.render_strips())


WARM_C = 34.0  # a unit already at the procedure's 34 °C: a 5 s warm-up, for tests that do not judge it


def live_session(tmp_path, *, seed=1, plan=(), start_temp_c=None, **sections):
    """An operator-driven session on the simulated bench over a real pty. The simulated hand waits
    for the session (sync): the sensor stands still at each decision until the test's operator
    acts, so the session's samples (where each track starts, what the fit sees) are the seed's
    whatever the host's speed; only how long it takes in wall time depends on the machine."""
    proc = load_procedure(short_procedure(tmp_path / "p.toml", simulate={"tracks": list(plan)}, **sections))
    bench = SimBench(seed=seed, speed=SPEED, start_temp_c=start_temp_c)
    eng = run_session(proc, bench=bench, capture_dir=tmp_path / "cap", profiles_dir=tmp_path / "profiles",
                      auto=False, sync=True)
    return eng, bench, SessionApp(eng, simulated=True, speed=SPEED)


async def operate(pilot, eng, *, stop=None, on_failed=None, redone=None) -> None:
    """The operator: Enter when a step is done, Space when a track is ready; ``on_failed`` decides
    at a failed step (default: r); r at a step the link's loss interrupted once the data resumed
    (a loaded host: the reader's 1.5 s wall-clock stall detector fired inside the step), each
    appended to ``redone`` (step, track) so the test can account for the extra attempt; returns
    when ``stop(state)`` or the session ends. Fails on a hang only, saying where the session is
    (:class:`HangWatch`)."""
    watch = HangWatch(eng)
    last = None
    while True:
        await poll(0.03)
        st = watch.check()
        if st is None:
            continue
        if st.finished or (stop is not None and stop(st)):
            return
        here = (st.step, st.status, st.track and st.track.get("k"))
        if st.status == "running":
            last = None  # the key pressed was taken: the same state again later is a new one (a step redone)
        if here == last or getattr(pilot.app, "_latest", st) is not st:
            continue  # (a key applies to the state the app holds: act once it holds this one)
        c = st.commands
        if st.status == "interrupted":
            # as the message asks: r once the data come again (while the link is still lost the
            # banner says so and r would reconnect; a real hang leaves the sample time standing)
            if st.link_problem is None and "redo" in c:
                last = here
                if redone is not None:
                    redone.append((st.step, st.track and st.track.get("k")))
                await press(pilot, "r")
        elif st.status == "failed":
            last = here
            if on_failed is not None:
                await on_failed(pilot, st)
            else:
                await press(pilot, "r")
        elif st.status == "ready" and "start" in c:
            last = here
            await press(pilot, "space")
        elif (st.status == "done" and ("next" in c or "start" in c)) or (st.status == "ready" and "next" in c):
            last = here
            await press(pilot, "enter")


# --- whole sessions through the keys ---------------------------------------------------------------


def test_whole_session_with_a_rejected_track_redone(tmp_path):
    eng, bench, app = live_session(tmp_path, seed=1, plan=["normal", "saturating"], start_temp_c=WARM_C)
    seen = {}
    redone = []  # steps a link stall interrupted (a loaded host), redone by the operator

    async def on_failed(pilot, st):
        # the one rejection: track 2's saturating attempt (the session is the seed's, sample for sample)
        assert st.step == "tracks" and st.track["k"] == 2 and "saturation" in st.message, session_at(st)
        # the rejection as drawn (the app draws the engine's state a moment after it changes)
        await wait_on(pilot, lambda: "REJECTED" in screen_text(app), f"the rejection drawn ({st.message})")
        seen.setdefault("rejected", screen_text(app))
        await press(pilot, "r")

    async def run():
        async with app.run_test(size=SIZE) as pilot:
            await operate(pilot, eng, on_failed=on_failed, redone=redone)  # 8 tracks
            assert eng.finished.is_set()
            await wait_on(pilot, lambda: "SESSION PASS" in screen_text(app), "the end screen")
            seen["end"] = screen_text(app)
            await press(pilot, "enter")  # quit
            await pilot.pause(0.1)
        return app.return_value

    try:
        result = asyncio.run(run())
    finally:
        bench.stop()
        eng.capture.close()
    assert eng.outcome == "pass", eng.end_reason
    assert result == "pass"
    assert "REJECTED" in seen["rejected"] and "saturation" in seen["rejected"]
    assert "SESSION PASS" in seen["end"] and "current.toml" in seen["end"]
    reps = eng.latest.track_reports
    assert sorted(r["track"] for r in reps if r["accepted"]) == list(range(1, eng.p.tracks.count + 1))
    rejected = [r for r in reps if not r["accepted"]]
    assert rejected and rejected[0]["track"] == 2 and rejected[0]["hand"] == "saturating", [(r["name"], r.get("reason")) for r in rejected]
    prof = tomllib.loads((tmp_path / "profiles" / "SIM-00001" / "current.toml").read_text())
    assert prof["session"]["outcome"] == "pass" and prof["session"]["auto"] is False
    ev = events_of(tmp_path / "cap")
    # an attempt the link's loss cut (the reader's wall-clock stall detector on a loaded host): not
    # judged, redone by the operator; each one the operator saw and redid is in the record
    cut = [e for e in ev if e["event"] == "step_end" and str(e.get("reason", "")).startswith("link lost")]
    assert len(cut) == len(redone), (cut, redone)
    starts = [e for e in ev if e["event"] == "input" and e.get("action") == "start"]
    cut_tracks = [e for e in cut if e.get("kind") == "track"]
    assert len(starts) == len(reps) + len(cut_tracks)  # every attempt started by the operator's Space
    assert app.ui_updates > 20
    # the session is the seed's whatever the host's speed (the hand waits for it): each data step
    # starts where the one before ended (the first track: past the attitude's hold), a rejected
    # track's redo where the rejected attempt would have ended; never after the operator's reaction
    # time of samples streamed on (a loaded run had 9-55 s of them before each track); an attempt
    # the link's loss cut is redone, like a rejected one, within the attempt's own length of samples
    # (the stream goes on to where the cut attempt would have ended and waits there)
    data = [e for e in ev if e["event"] in ("step_start", "step_end")
            and e.get("kind") in ("warmup", "static", "attitude", "track")]
    track_n = int(eng.p.tracks.duration_s * 819.2)
    for a, b in zip(data, data[1:]):
        if b["event"] == "step_start":
            gap = b["sample"] - a["sample"]
            redo = a.get("result") == "fail" or a in cut
            assert a["event"] == "step_end" and 0 <= gap <= (track_n if redo else 40), (a, b)


def test_quit_asks_first_then_aborts_keeping_the_capture(tmp_path):
    # a warm-up that cannot pass while the test asks and answers (an hour's stability window): the
    # abort lands in it however slowly a loaded machine runs the dialogue (at 20x the default
    # criterion passed in 3 s of wall time)
    eng, bench, app = live_session(tmp_path, seed=2, warmup={"stability_window_s": 3600.0})

    async def run():
        async with app.run_test(size=SIZE) as pilot:
            await operate(pilot, eng, stop=lambda st: st.step == "warmup")
            await press(pilot, "q")
            # the question on screen (the screen pushed, then drawn: each waited on, not a fixed time)
            await wait_on(pilot, lambda: isinstance(app.screen, ConfirmScreen), "q: the confirm screen")
            await wait_on(pilot, lambda: "Abort the session?" in screen_text(app), "q: the question drawn")
            assert "kept" in screen_text(app)
            await press(pilot, "n")  # changed my mind
            await wait_on(pilot, lambda: not isinstance(app.screen, ConfirmScreen), "n: the confirm screen gone")
            assert not eng.finished.is_set()
            await press(pilot, "ctrl+c")
            await wait_on(pilot, lambda: isinstance(app.screen, ConfirmScreen), "ctrl+c: the confirm screen")
            await press(pilot, "y")
            await wait_on(pilot, lambda: eng.finished.is_set(), "y: the session ended")
            await wait_on(pilot, lambda: app.return_value is not None, "y: the app's result")
        return app.return_value

    try:
        result = asyncio.run(run())
    finally:
        bench.stop()
        eng.capture.close()
    assert eng.outcome == "aborted" and result == "aborted"
    meta = json.loads((tmp_path / "cap" / "meta.json").read_text())
    assert meta["outcome"] == "aborted"
    assert (tmp_path / "cap" / "raw.bin").stat().st_size > 10_000
    ev = events_of(tmp_path / "cap")
    assert ev[-1]["event"] == "end" and ev[-1]["reason"] == "quit by the operator"
    assert next(e for e in ev if e["event"] == "step_end" and e["step"] == "warmup")["outcome"] == "fail"


def test_unplugged_cable_shows_a_message_and_reconnects(tmp_path):
    eng, bench, app = live_session(tmp_path, seed=3, start_temp_c=WARM_C, static={"duration_s": 15.0})
    seen = {}

    async def run():
        async with app.run_test(size=SIZE) as pilot:
            await operate(pilot, eng, stop=lambda st: st.step == "warmup" and st.status == "done")
            # the cable comes out 10 s into the static capture (it starts where the warm-up ended;
            # the sensor waits within 6 s of that until Enter): a sample, not a wall-clock moment,
            # so the step is cut however far ahead of the session the stream runs
            bench.unplug(at_sample=eng.index_to_sensor(eng.edge) + int(10.0 * bench.sensor.sample_rate_hz))
            await operate(pilot, eng, stop=lambda st: st.step == "static" and bench.sim.unplugged_at is not None)
            t0 = bench.sim.unplugged_at
            slept, n = 0.0, 0  # how long the test's own 30 ms pauses took: how starved this process is

            def whole(text):  # the message whole: what happened, what is kept, what to do
                t = " ".join(text.split())
                return "disconnected" in t and "capture so far is kept" in t and "r: reconnect" in t

            while not whole(screen_text(app)):
                assert time.monotonic() - t0 < HANG_S, f"no disconnected message in {HANG_S:g} s: {session_at(eng.latest)}"
                a = time.monotonic()
                await pilot.pause(0.03)
                slept, n = slept + time.monotonic() - a, n + 1
            seen["dt"] = time.monotonic() - t0
            seen["slowdown"] = slept / (0.03 * n) if n else 1.0
            seen["text"] = screen_text(app)
            await press(pilot, "r")  # reconnect (the simulated bridge comes back on a new pty) and redo
            await wait_on(pilot, lambda: eng.latest.link_problem is None and eng.latest.step == "static"
                          and eng.latest.status == "running", "r: reconnected, the static step redone")
            await operate(pilot, eng, stop=lambda st: st.step == "attitude")
            await press(pilot, "q")
            await wait_on(pilot, lambda: isinstance(app.screen, ConfirmScreen), "q: the confirm screen")
            await press(pilot, "y")
            await wait_on(pilot, lambda: eng.finished.is_set(), "y: the session ended")

    try:
        asyncio.run(run())
    finally:
        bench.stop()
        eng.capture.close()
    # on screen within 2 s (the port's closing read at once, not the 1.5 s stall detector: the message
    # says "disconnected"); a machine that runs this process's own 30 ms polls k times slower gets
    # k times that (a quiet machine: k about 1)
    assert seen["dt"] < 2.0 * max(1.0, seen["slowdown"]), seen
    assert "capture so far is kept" in _collapse(seen["text"]) and "r: reconnect" in _collapse(seen["text"])
    ev = events_of(tmp_path / "cap")
    st = [e for e in ev if e["event"] == "step_end" and e["step"] == "static"]
    assert st[0]["outcome"] == "redo" and "link lost" in st[0]["reason"] and st[-1]["outcome"] == "pass"


# --- snapshots (deterministic states from the in-process feed) --------------------------------------


@pytest.fixture(scope="session")
def frozen_states(tmp_path_factory):
    """States of an operator-driven session on the deterministic feed (seed 1), frozen at the
    warm-up (60 %), during track 2's motion and at the results; paths replaced by fixed ones.
    Built once per run: under pytest-xdist the first worker to need them builds them, the others
    load its pickle (the same states: the feed is deterministic)."""
    import fcntl
    import os
    import pickle

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return _build_frozen_states(tmp_path_factory)
    shared = tmp_path_factory.getbasetemp().parent  # the run's directory, common to the workers
    with open(shared / "frozen_states.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cached = shared / "frozen_states.pickle"
        if cached.exists():
            return pickle.loads(cached.read_bytes())
        states = _build_frozen_states(tmp_path_factory)
        cached.write_bytes(pickle.dumps(states))
        return states


def _build_frozen_states(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frozen")
    proc = load_procedure(short_procedure(tmp / "p.toml"))
    sen = SimulatedADIS16405(1)
    cw = CaptureWriter(tmp / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp / "profiles", hand=SimulatedHand(sen), auto=False,
                 emit_interval_s=0.0)  # a state after every chunk: independent of the wall clock
    feed = SimFeed(sen, cw)
    states = {}

    def operator(e):
        st = e.latest
        if st is None:
            return
        if st.step == "warmup" and (st.progress or 0) >= 0.6 and "warmup" not in states:
            states["warmup"] = st
        if st.step == "tracks" and st.phase == "MOVE NOW" and (st.progress or 0) > 0.5 \
                and st.track["k"] == 2 and "track" not in states:
            states["track"] = st
        if st.step == "fit" and st.status == "done":
            states["results"] = st
            return
        if st.step == "fit" and st.status == "failed" and "extra" in st.commands:
            states.setdefault("fit_failed", st)
            e.handle_command("extra")  # the guidance asks for an extra track
            return
        if st.status == "done" and "next" in st.commands:
            e.handle_command("next")
        elif "start" in st.commands:
            e.handle_command("start")

    feed.run(eng, until=lambda e: "results" in states, max_s=400, commands=operator)
    eng.handle_command("abort")
    cw.close()
    fixed = "captures/20250101T000000Z-SIM-00001"
    return {k: dataclasses.replace(v, capture_path=fixed) for k, v in states.items()}


def _app(st):
    return SessionApp(state=st, simulated=True, speed=20)


async def _render(st) -> tuple[str, str]:
    app = _app(st)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        return screen_text(app), app.export_screenshot()


@pytest.mark.parametrize("name,expect", [
    ("warmup", ["●Warm-up", "→ target 34 °C", "temperature °C", "to target", "o Override", "q Quit"]),
    ("track", ["●Tracks", "Track 2 of 8", "MOVE NOW", "rate °/s", "saturation", "/ 300 °/s", "✓ track 1",
               "not yet determined: 1 track gives 3 of 9 equations", "Next: turn mostly about "]),
    ("results", ["✓Fit", "bias x", "scale x", "cross xy", "ppm", "(drift, °/min)", "before", "after", "track1",
                 "residual", "⏎ Continue"]),
])
def test_screens_at_80x24_are_deterministic(frozen_states, name, expect):
    st = frozen_states[name]
    text1, svg1 = asyncio.run(_render(st))
    text2, svg2 = asyncio.run(_render(st))
    assert text1 == text2 and svg1 == svg2  # nothing time-varying on screen
    lines = text1.splitlines()
    assert len(lines) == SIZE[1] and all(len(x) <= SIZE[0] for x in lines)
    for s in expect:
        assert s in text1, f"{s!r} not on the {name} screen:\n{text1}"


@pytest.mark.skipif(not HAVE_SNAPSHOT, reason="pytest-textual-snapshot is not installed")
@pytest.mark.parametrize("name", ["warmup", "track", "results"])
def test_snapshot(frozen_states, snap_compare, name):
    assert snap_compare(_app(frozen_states[name]), terminal_size=SIZE)


def test_a_key_typed_before_the_end_screen_is_drawn_leaves_it_up(frozen_states):
    """Enter typed on the results screen, taken by the app after the session ended but before its
    end screen was drawn (a loaded host; the key that saved, pressed twice): the end screen stays
    up; an Enter on it then quits with the outcome."""
    st = frozen_states["results"]
    end = dataclasses.replace(st, step="end", status="finished", finished=True, outcome="pass", commands=(),
                              title="Finished", instruction="", message="Session pass.", version=st.version + 1)

    async def run():
        app = _app(st)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            assert "next" in st.commands and "⏎ Continue" in screen_text(app)
            app.post_message(events.Key("enter", "\r"))  # the key first in the app's queue,
            app.on_engine_state(end)  # then the engine's end (as its thread posts it)
            await wait_on(pilot, lambda: "SESSION PASS" in screen_text(app), "the end screen drawn")
            for _ in range(3):  # the early key's way through the screen and back to the bindings
                await pilot.pause()
            assert app.is_running and app.return_value is None, "the end screen went with a key typed before it"
            assert "SESSION PASS" in screen_text(app)
            await press(pilot, "enter")
            await wait_on(pilot, lambda: app.return_value is not None, "Enter on the end screen: quit")
        return app.return_value

    assert asyncio.run(run()) == "pass"


def test_light_theme_renders(frozen_states):
    """The screens use the theme's semantic colours: the light theme renders them too."""

    async def run():
        app = _app(frozen_states["track"])
        app.theme = "textual-light"
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            return screen_text(app)

    assert "MOVE NOW" in asyncio.run(run())


# --- live faults, Pilot-driven on the deterministic feed ---------------------------------------------
# The engine runs in its own thread as in a session; the test feeds it the simulated sensor's
# chunks (no pty: nothing is dropped however busy the machine) and operates the keys.


def _collapse(text: str) -> str:
    return " ".join(text.split())


def assert_fits(app, st=None) -> str:
    """At 80x24 every line fits and the current message is on screen whole (not cut)."""
    text = screen_text(app)
    lines = text.splitlines()
    assert len(lines) <= SIZE[1] and all(len(x) <= SIZE[0] for x in lines), text
    st = st or app._latest
    if st is not None and st.message:
        assert _collapse(st.message) in _collapse(text), f"message cut at 80x24:\n{st.message}\n---\n{text}"
    return text


class Fed:
    """An engine fed chunk by chunk from the test, the app on top."""

    def __init__(self, tmp_path, *, seed=1, plan=(), start_temp_c=None, **sections):
        proc = load_procedure(short_procedure(tmp_path / "p.toml", simulate={"tracks": list(plan)}, **sections))
        self.sen = SimulatedADIS16405(seed, start_temp_c=start_temp_c)
        self.cw = CaptureWriter(tmp_path / "cap")
        # a state after every chunk (not every 50 ms of wall time): the test's operator reads the
        # state of the chunk it fed last, however fast or slowly the host runs
        self.eng = Engine(proc, self.cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(self.sen, plan),
                          auto=False, source_label="simulated", emit_interval_s=0.0)
        self.feed = SimFeed(self.sen, self.cw)
        self.app = SessionApp(self.eng, simulated=True, speed=20)
        self.tmp = tmp_path

    def st(self):
        return self.eng.latest

    async def run(self, pilot, until, *, max_s=400.0, operate=True, each=None):
        """Feed until ``until(state)``; Enter/Space as an operator would (``operate``). Each chunk
        once the engine has taken the one before (and any command): the states are the chunks'."""
        eng = self.eng
        for _ in range(int(max_s / 0.25)):
            await poll(0.001)
            while eng._q.qsize():
                await poll(0.002)
            st = eng.latest
            if st is not None and until(st):
                return st
            if st is not None and operate and not st.finished:
                c = st.commands
                if st.status == "ready" and "start" in c:
                    await press(pilot, "space")
                elif (st.status == "done" and "next" in c) or (st.status == "ready" and "next" in c):
                    await press(pilot, "enter")
            if each is not None:
                each(st)
            eng.submit(self.feed.step())
        raise AssertionError(f"not there after {max_s:g} s of sample time: {eng.latest.step} {eng.latest.status} "
                             f"{eng.latest.message}")

    async def settle(self, pilot):
        """Until the engine has taken every chunk fed and the app has drawn its latest state."""
        app, eng = self.app, self.eng
        await wait_on(pilot, lambda: eng._q.qsize() == 0 and app._latest is eng.latest and not app._posted,
                      "the engine's latest state drawn")
        await pilot.pause(0.15)

    def close(self):
        if not self.eng.finished.is_set():
            self.eng.command("abort", reason="test over")
            self.eng.wait(5)
        self.cw.close()


def _run_app(fed, body):
    async def run():
        async with fed.app.run_test(size=SIZE) as pilot:
            await body(pilot)

    try:
        asyncio.run(run())
    finally:
        fed.close()


def test_pilot_motion_during_static_then_completes(tmp_path):
    fed = Fed(tmp_path, start_temp_c=WARM_C, static={"duration_s": 10.0})
    seen = {}

    async def body(pilot):
        await fed.run(pilot, lambda st: st.step == "static" and (st.progress or 0) > 0.4)
        fed.sen.turn([35.0, 0.0, 12.0], 5.0)  # a hand: slowly at first, 37° in all, then still
        st = await fed.run(pilot, lambda st: st.phase == "MOTION DETECTED", operate=False)
        await fed.settle(pilot)
        seen["motion"] = assert_fits(fed.app)
        st = await fed.run(pilot, lambda st: st.step == "static" and st.status == "done", operate=False)
        await fed.settle(pilot)
        seen["done"] = assert_fits(fed.app)

    _run_app(fed, body)
    assert "MOTION DETECTED" in seen["motion"] and "still again" in seen["motion"]
    assert "captured" not in seen["motion"]  # not the stale share of the aborted capture
    assert "restarts after 1 s still" in _collapse(seen["motion"])
    assert "Bias" in seen["done"] and "✓Static" in seen["done"] or "●Static" in seen["done"]
    ev = events_of(tmp_path / "cap")
    ends = [e for e in ev if e["event"] == "step_end" and e["step"] == "static"]
    assert ends[0]["outcome"] == "redo" and ends[-1]["outcome"] == "pass"


def test_pilot_saturation_rejects_within_a_second_of_the_peak(tmp_path):
    fed = Fed(tmp_path, plan=["saturating"], start_temp_c=WARM_C)
    seen = {}

    async def body(pilot):
        st = await fed.run(pilot, lambda st: st.step == "tracks" and st.status == "failed")
        await fed.settle(pilot)
        seen["rejected"] = assert_fits(fed.app)
        seen["commands"] = st.commands
        await press(pilot, "r")
        await fed.run(pilot, lambda st: st.step == "tracks" and st.status == "done")
        await fed.settle(pilot)
        seen["accepted"] = screen_text(fed.app)

    _run_app(fed, body)
    txt = _collapse(seen["rejected"])
    assert "REJECTED" in txt and "saturation: peak" in txt and "±300 °/s range" in txt and "r Redo" in txt
    assert "redo" in seen["commands"]
    ev = events_of(tmp_path / "cap")
    rej = next(e for e in ev if e["event"] == "step_end" and e["step"] == "track1" and e.get("result") == "fail")
    assert rej["hand"] == "saturating" and "saturation" in rej["reason"]
    assert rej["rejected_after_s"] < 1.0  # sample time from the rate's crossing of the limit to the rejection
    # the same from the capture's own timestamps: the rejection's sample vs the crossing's and the peak's
    cap = open_capture(tmp_path / "cap")
    t = cap.decoded.batch.t_us.astype(float)
    g = np.abs(cap.decoded.batch.gyro_dps).max(axis=1)
    assert (t[rej["sample"] - 1] - t[rej["over_sample"]]) * 1e-6 < 1.0
    assert abs(t[rej["sample"] - 1] - t[rej["peak_sample"]]) * 1e-6 < 1.0
    # the crossing really is the first sample beyond the limit (nothing saturating was missed before it)
    start = next(e for e in ev if e["event"] == "step_start" and e["step"] == "track1")["sample"]
    assert g[start:rej["over_sample"]].max() <= 300 * 0.95 < g[rej["over_sample"]]
    assert "✓ track 1 #2" in seen["accepted"]


def test_pilot_magnetic_disturbance_shown_at_the_attitude_and_in_a_track(tmp_path):
    # the paper's three tracks: what is shown on screen when a magnet is near, not the track count
    # (with the default 8, the magnet's samples in the kept track 2 stay in the magnetometer's
    # self-calibration and a later track reads a 1° dip change: a known defect, see the report)
    fed = Fed(tmp_path, start_temp_c=WARM_C, attitude={"duration_s": 3.0}, tracks={"count": 3})
    seen = {}

    def magnet_in_track2(st):
        tr = fed.eng.step("tracks")
        if st is not None and st.step == "tracks" and tr.k == 2 and st.phase == "MOVE NOW" and "t2" not in seen:
            # a magnet put down near the bench during the motion and taken away when the track ends:
            # the end rest's field is not the start rest's
            end_s = fed.sen.tracks[-1].t_end_s
            fed.sen.place_magnet([0.05, -0.05, 0.04], duration_s=end_s - fed.sen.time_s)
            seen["t2"] = True

    async def body(pilot):
        await fed.run(pilot, lambda st: st.step == "attitude" and st.status == "running" and (st.progress or 0) > 0.3)
        fed.sen.place_magnet([0.0, 0.06, 0.03])
        await fed.run(pilot, lambda st: st.step == "attitude" and st.status == "failed", operate=False)
        await fed.settle(pilot)
        seen["attitude"] = assert_fits(fed.app)
        fed.sen.magnets.clear()  # the operator takes it away
        await press(pilot, "r")
        await fed.run(pilot, lambda st: st.step == "tracks" and st.status == "failed", each=magnet_in_track2)
        await fed.settle(pilot)
        seen["track"] = assert_fits(fed.app)
        await press(pilot, "k")  # keep it as gravity-only
        st = await fed.run(pilot, lambda st: st.step == "fit" and st.status in ("failed", "done"), max_s=200)
        await fed.settle(pilot)
        seen["fit"] = assert_fits(fed.app)
        seen["fit_status"] = st.status

    _run_app(fed, body)
    a = _collapse(seen["attitude"])
    assert "Magnetic disturbance" in a and "mgauss" in a and "●Attitude" in a or "✗Attitude" in a
    assert "r Redo" in a
    t = _collapse(seen["track"])
    assert "MAGNETIC DISTURBANCE" in t and "k Keep gravity-only" in t and "Gravity-only costs" in t
    f = _collapse(seen["fit"])
    # 3 tracks, one gravity-only: 8 of the 9 equations; the fit says so in one sentence and asks for a track
    assert seen["fit_status"] == "failed" and "8 of the 9 equations" in f and "one more track to a new attitude, turning mostly about" in f
    assert "e Extra track" in f


def test_pilot_link_lost_and_resumed(tmp_path):
    from benchtool.batch import SampleBatch
    from benchtool.sources.serial_source import LinkStats, SourceUpdate

    fed = Fed(tmp_path, start_temp_c=WARM_C, static={"duration_s": 10.0})
    seen = {}

    async def body(pilot):
        await fed.run(pilot, lambda st: st.step == "static" and (st.progress or 0) > 0.3)
        empty = SampleBatch.empty(0.05, 300.0)
        fed.eng.submit(SourceUpdate(empty, [], [], "stalled", LinkStats("simulated", "stalled", idle_s=3.1)))
        await fed.settle(pilot)
        seen["lost"] = assert_fits(fed.app)
        seen["lost_state"] = fed.eng.latest
        st = await fed.run(pilot, lambda st: st.step == "static" and st.status == "interrupted"
                           and "resumed" in st.message, operate=False)
        await fed.settle(pilot)
        seen["resumed"] = assert_fits(fed.app)
        await press(pilot, "r")
        await fed.run(pilot, lambda st: st.step == "static" and st.status == "done", operate=False)

    _run_app(fed, body)
    lost = _collapse(seen["lost"])
    assert "No data from simulated for 3.1 s" in lost and "capture so far is kept" in lost
    assert _collapse(seen["lost_state"].link_problem) in lost  # the banner whole, at 80x24
    assert "Data resumed. r: redo the step." in _collapse(seen["resumed"])
    ev = events_of(tmp_path / "cap")
    st = [e for e in ev if e["event"] == "step_end" and e["step"] == "static"]
    assert st[0]["outcome"] == "redo" and "link lost" in st[0]["reason"] and st[-1]["outcome"] == "pass"


def test_pilot_small_defects_of_the_first_trial(tmp_path):
    """Steps bar, attempt counter, instructions after the verdict, the override's reason, the
    attitude's units, the Save screen's keys and status, the command palette's Quit."""
    from benchtool.tui.app import ReasonScreen

    fed = Fed(tmp_path, warmup={"stability_window_s": 20.0, "limits": {"temperature_c": {"low": 33.9, "high": 34.1},
                                                                      "slope_c_per_min": {"low": -0.01, "high": 0.01}}})
    seen = {}

    async def body(pilot):
        app = fed.app
        await fed.run(pilot, lambda st: st.step == "warmup" and st.sample_time_s > 12)
        # an empty override reason is refused, and the screen says so
        await press(pilot, "o")
        await wait_on(pilot, lambda: isinstance(app.screen, ReasonScreen), "o: the reason screen")
        await press(pilot, "enter")
        await wait_on(pilot, lambda: "A reason is needed" in screen_text(app), "an empty reason refused")
        seen["empty_reason"] = screen_text(app)
        for ch in "heater broken":
            await press(pilot, ch if ch != " " else "space")
        await press(pilot, "enter")
        await wait_on(pilot, lambda: not isinstance(app.screen, ReasonScreen), "the reason screen gone")
        await fed.run(pilot, lambda st: st.step == "static", max_s=20)
        await fed.settle(pilot)
        seen["overridden_bar"] = screen_text(app).splitlines()[1]
        await fed.run(pilot, lambda st: st.step == "attitude" and st.status == "done")
        await fed.settle(pilot)
        seen["attitude"] = assert_fits(app)
        await fed.run(pilot, lambda st: st.step == "tracks" and st.status == "ready")
        await fed.settle(pilot)
        seen["ready1"] = screen_text(app)
        await fed.run(pilot, lambda st: st.step == "tracks" and st.status == "done")
        await fed.settle(pilot)
        seen["accepted1"] = assert_fits(app)
        # the command palette's Quit asks first
        await app.action_quit()
        await wait_on(pilot, lambda: isinstance(app.screen, ConfirmScreen), "quit: the confirm screen")
        await wait_on(pilot, lambda: "Abort" in screen_text(app), "quit: the question drawn")
        seen["palette_quit"] = screen_text(app)
        await press(pilot, "n")
        await wait_on(pilot, lambda: not isinstance(app.screen, ConfirmScreen), "n: the confirm screen gone")
        assert not fed.eng.finished.is_set()

        def extra_on_fit_failure(st):
            if st is not None and st.step == "fit" and st.status == "failed" and "extra" in st.commands:
                fed.eng.command("extra")

        await fed.run(pilot, lambda st: st.step == "save" and st.status == "ready", max_s=300, operate=True,
                      each=extra_on_fit_failure)
        await fed.settle(pilot)
        seen["save"] = assert_fits(app)
        seen["save_state"] = fed.eng.latest

    _run_app(fed, body)
    assert "A reason is needed" in seen["empty_reason"]
    assert "⊘Warm-up" in seen["overridden_bar"] and "✓Warm-up" not in seen["overridden_bar"]
    assert "] gauss" in seen["attitude"] and "] gau\n" not in seen["attitude"] + "\n"
    assert "attempt 1" in seen["ready1"] and "attempt 0" not in seen["ready1"]
    acc = seen["accepted1"]
    assert "●Tracks" in acc and "✓Tracks" not in acc  # 1 of 3 accepted: not done
    assert "until the countdown ends" not in acc and "ACCEPTED" in acc
    assert "Abort the session?" in seen["palette_quit"]
    sv = seen["save"]
    assert "space Start" not in sv and "⏎ Continue" in sv
    # a session's source is stopped when the capture closes: the status line says it is complete
    st = seen["save_state"]
    text, _ = asyncio.run(_render(dataclasses.replace(st, link=dict(st.link, status="stopped"))))
    assert "recording complete" in text and "stopped" not in text


def test_track_back_to_an_earlier_pose_says_so_in_one_line(tmp_path):
    """Track 3 undoes track 2 and ends where track 1 ended: the tracks panel says so in one line
    that fits 80x24 as soon as the track is judged (accepted: the rotation is large). The session
    runs headless on the deterministic feed (cheap); the state it reaches is rendered."""
    proc = load_procedure(short_procedure(tmp_path / "p.toml", tracks={"count": 3}))
    sen = SimulatedADIS16405(1)
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen, ["normal", "normal", "back"]),
                 auto=False, emit_interval_s=0.0)
    seen = {}

    def operator(e):
        st = e.latest
        if st is None or seen:
            return
        if len(e.accepted_tracks) >= 3:
            seen["st"] = st
        elif "start" in st.commands:
            e.handle_command("start")
        elif st.status == "done" and "next" in st.commands:
            e.handle_command("next")

    SimFeed(sen, cw).run(eng, until=lambda e: bool(seen), max_s=300, commands=operator)
    eng.handle_command("abort")
    cw.close()
    st = seen["st"]
    assert st.step == "tracks" and st.status == "done"
    text, _ = asyncio.run(_render(dataclasses.replace(st, capture_path="captures/x")))
    lines = text.splitlines()
    assert len(lines) == SIZE[1] and all(len(x) <= SIZE[0] for x in lines), text
    hit = [x for x in lines if "ended where track 1 ended (" in x]
    assert len(hit) == 1 and "turn to a new attitude next" in hit[0], text
    assert "✓ track 3 #1" in text and _collapse(st.message) in _collapse(text)
