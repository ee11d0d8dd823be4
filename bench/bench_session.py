"""A whole bench session over a real pty at the sensor's full 819.2 Hz, with the terminal UI running
(headless, 80x24): does any frame get lost while the screen redraws?

The simulated ADIS16405 streams on a pseudo-terminal in real time (speed 1) like a bridge on a serial
port; its transmit buffer is a quarter of a second, so a host that stops reading for longer loses
frames, and the stream's sequence numbers show it. The session runs the default procedure in
``--auto`` mode (the simulated hand performs the tracks) with as many tracks as fill ``--minutes``,
while the Textual app renders every state. Printed: samples, the gap count (dropped frames, from
the capture's sequence numbers and from the simulator's own count), and the UI's frame rate
(states rendered and screen updates composed per second). Exit status 1 if any frame was lost.

Run: .venv/bin/python bench/bench_session.py [--minutes 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchtool.capture import open_capture  # noqa: E402
from benchtool.summary import summarize  # noqa: E402
from benchtool.procedure import load_procedure  # noqa: E402
from benchtool.session import SimBench, run_session  # noqa: E402


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def procedure_for(minutes: float):
    """The default procedure with as many tracks as fill ``minutes`` at real time (the remainder
    goes to the static capture)."""
    p = load_procedure()
    fixed = 120.0 + p.static.duration_s + p.attitude.duration_s + 5.0  # warm-up, static, attitude, fit/save
    per_track = p.tracks.duration_s + 0.4  # the hand starts each track as soon as the last one is judged
    left = minutes * 60.0 - fixed
    n = max(p.tracks.count, int(math.floor(left / per_track)))
    static_s = p.static.duration_s + max(0.0, left - n * per_track)
    return p.replace(tracks={"count": n}, static={"duration_s": static_s}), n


async def run(minutes: float, seed: int, size: tuple[int, int], screenshot: str | None) -> int:
    from benchtool.tui.app import SessionApp

    proc, ntracks = procedure_for(minutes)
    tmp = Path(tempfile.mkdtemp(prefix="bench-session-"))
    bench = SimBench(seed=seed, speed=1.0)
    engine = run_session(proc, bench=bench, capture_dir=tmp / "capture", profiles_dir=tmp / "profiles", auto=True)
    app = SessionApp(engine, simulated=True, speed=1.0)
    frames = [0]
    orig = app._display

    def counting(screen, renderable):
        if renderable is not None:
            frames[0] += 1
        return orig(screen, renderable)

    app._display = counting
    print(f"bench_session: {minutes:g} min at 819.2 Hz real time over {bench.port}, {ntracks} tracks, "
          f"TUI headless {size[0]}x{size[1]}; capture {tmp / 'capture'}", flush=True)
    t0 = time.monotonic()
    cpu0 = time.process_time()
    load0 = _load()
    shot_taken = False
    async with app.run_test(size=size) as pilot:
        last = t0
        while not engine.finished.is_set():
            await asyncio.sleep(0.25)
            now = time.monotonic()
            st = engine.latest
            if screenshot and not shot_taken and st is not None and st.step == "tracks" and st.phase == "MOVE NOW" \
                    and (st.progress or 0) > 0.5 and (st.track or {}).get("k", 0) >= 2:
                app.save_screenshot(screenshot)
                shot_taken = True
            if now - last >= 30.0:
                last = now
                el = now - t0
                print(f"  {el:6.0f} s  {st.step if st else '':9s} {engine.n:8d} samples  "
                      f"{engine.dropped} dropped  {app.ui_updates / el:5.1f} states/s  {frames[0] / el:5.1f} frames/s",
                      flush=True)
            if now - t0 > minutes * 60 * 1.5 + 120:
                print("bench_session: the session did not finish in time; aborting", flush=True)
                engine.command("abort", reason="bench timeout")
                engine.wait(10)
                break
        await pilot.pause(0.1)
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    load1 = _load()
    engine.join(5)
    bench.stop()
    engine.capture.close()
    s = summarize(open_capture(tmp / "capture"))
    sim_dropped = sum(x.samples_dropped for x in bench.sims)
    print(f"outcome          {engine.outcome}" + (f" ({engine.end_reason})" if engine.end_reason else ""))
    print(f"duration         {wall:.1f} s wall, {s['duration_s']:.1f} s of samples")
    print(f"samples          {s['frames']} frames, {s['rate_hz']:.2f} Hz")
    print(f"gaps             {len(s['gaps'])} gaps, {s['dropped']} dropped frames (capture); "
          f"{sim_dropped} frames the simulated bridge could not send (host not reading)")
    print(f"crc errors       {s['crc_errors']}")
    print(f"UI               {app.ui_updates / wall:.1f} states rendered/s, {frames[0] / wall:.1f} screen updates/s "
          f"({app.ui_updates} states, {frames[0]} updates)")
    print(f"CPU              {100 * cpu / wall:.0f} % of one core for the whole process (simulator, reader, "
          f"engine, UI); machine load average {load0:.2f} -> {load1:.2f} on {os.cpu_count()} cores")
    if engine.profile_path:
        print(f"profile          {engine.profile_path}")
    return 0 if s["dropped"] == 0 and sim_dropped == 0 and engine.outcome == "pass" else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="session length (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="80x24", help="terminal size (default 80x24)")
    ap.add_argument("--screenshot", default=None, metavar="FILE.svg", help="save a screenshot of a track")
    a = ap.parse_args()
    w, h = (int(x) for x in a.size.lower().split("x"))
    return asyncio.run(run(a.minutes, a.seed, (w, h), a.screenshot))


if __name__ == "__main__":
    sys.exit(main())
