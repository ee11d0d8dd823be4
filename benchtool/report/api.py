"""The report's API and command: :class:`Report`, :func:`make_report`, :func:`write_report`,
``benchtool report`` and the committed example."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from .. import BenchtoolError
from ..capture import Capture, atomic_write, open_capture
from .data import REPORT_NAME, _Session, default_out_dir
from .figures import _figures
from .page import _html


# --- API -------------------------------------------------------------------------------------

@dataclass
class Report:
    """A report built in memory (:func:`make_report`); :meth:`write` puts it in a directory."""

    html: str
    figures: list  # [ReportFigure]
    timings: dict
    no_fit: str | None
    capture: Capture
    serial: str | None
    tracks: list = field(default_factory=list)

    def write(self, out_dir) -> Path:
        out = _check_out(out_dir, self.capture.raw_path)
        try:
            out.mkdir(parents=True, exist_ok=True)
            for f in self.figures:
                if f.png is not None:
                    atomic_write(out / f.filename, f.png)
                else:  # a figure from an earlier report of this capture must not linger
                    try:
                        (out / f.filename).unlink()
                    except FileNotFoundError:
                        pass
            return atomic_write(out / REPORT_NAME, self.html)
        except OSError as e:
            raise BenchtoolError(f"cannot write the report to {out}: {e.strerror or e}") from e


def _check_out(out_dir, raw_path) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BenchtoolError(f"--out {out} exists and is not a directory")
    if Path(raw_path).exists() and out.resolve() == Path(raw_path).resolve():
        raise BenchtoolError(f"--out {out} is the capture itself")
    return out


def make_report(capture_path, *, method: str = "3d", profiles_dir=None, analysis=None,
                capture: Capture | None = None, figures: bool = True, fit_options: dict | None = None) -> Report:
    """Build the report of a capture (session directory or bare dump) in memory.

    ``analysis``: a precomputed :class:`benchtool.replay.Analysis` of this capture (the guided
    session's), used as is instead of refitting. ``profiles_dir``: where to find the previous
    profile of the same serial (never written). Raises :class:`BenchtoolError` only when the
    capture cannot be read at all; a session that ended early gets a report of what exists.
    ``figures=False`` leaves the figures out (not drawn: quick looks at the tables)."""
    from ..replay import METHODS

    if method not in METHODS:
        raise BenchtoolError(f"unknown fit method {method!r} (choose from {', '.join(METHODS)})")
    t0 = time.perf_counter()
    cap = capture if capture is not None else open_capture(capture_path)
    if analysis is None and method == "3d":
        from ..replay import check_prior

        check_prior((fit_options or {}).get("prior", "auto"), not cap.is_imported)  # before the samples are read
    S = _Session(cap, method, profiles_dir, analysis, fit_options)
    t1 = time.perf_counter()
    figs = _figures(S) if figures else []
    t2 = time.perf_counter()
    page = _html(S, figs)
    timings = dict(S.timings)
    timings["figures_s"] = t2 - t1
    timings["html_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    return Report(page, figs, timings, None if S.fit is not None else (S.st.no_fit or "no fit"), cap, S.serial,
                  S.tracks)


def write_report(capture_path, out_dir=None, *, method: str = "3d", profiles_dir=None, analysis=None,
                 fit_options: dict | None = None) -> Path:
    """Write the report of ``capture_path`` into ``out_dir`` (default :func:`default_out_dir`):
    ``report.html`` (self-contained) and the figures as PNG files. Returns the HTML's path.

    ``analysis``: a precomputed Analysis of this capture (e.g. the guided session's, from
    :func:`benchtool.replay.analyse`), used instead of refitting; ``method`` is then ignored."""
    out = _check_out(default_out_dir(capture_path) if out_dir is None else out_dir, capture_path)
    rep = make_report(capture_path, method=method, profiles_dir=profiles_dir, analysis=analysis,
                      fit_options=fit_options)
    return rep.write(out)


def cli_report(args) -> int:
    """``benchtool report CAPTURE|SESSION [--out DIR] [--method 3d|paper] [--profiles DIR]``."""
    t0 = time.perf_counter()
    out_dir = Path(args.out) if getattr(args, "out", None) else default_out_dir(args.capture)
    _check_out(out_dir, args.capture)
    rep = make_report(args.capture, method=getattr(args, "method", "3d") or "3d",
                      profiles_dir=getattr(args, "profiles", None),
                      fit_options={"prior": getattr(args, "prior", None) or "auto",
                                   "g_sensitivity": bool(getattr(args, "g_sensitivity", False)),
                                   "bias_instability_dps": getattr(args, "bias_instability", None)})
    path = rep.write(out_dir)
    wall = time.perf_counter() - t0
    drawn = [f for f in rep.figures if f.png is not None]
    size = path.stat().st_size
    print(f"report written: {path} ({size / 1024:.0f} KiB, self-contained) and {len(drawn)} PNG figures in {out_dir}")
    for f in rep.figures:
        if f.png is None:
            print(f"  not drawn: {f.title} ({f.missing})")
    if rep.no_fit:
        print(f"no fit: {rep.no_fit}")
    tm = rep.timings
    print(f"report took {wall:.2f} s (decode {tm.get('decode_s', 0):.2f} s, fit {tm.get('analysis_s', 0):.2f} s, "
          f"noise {tm.get('noise_s', 0):.2f} s, tracks {tm.get('tracks_s', 0):.2f} s, "
          f"figures {tm.get('figures_s', 0):.2f} s)")
    return 0


# --- the committed example -------------------------------------------------------------------

def make_example(out_dir, work_dir, seed: int = 1) -> Path:
    """The example under docs/: a simulated session (``seed``) reported against the profile of an
    earlier simulated session of the same unit (same error set, other noise and motions), the way
    a second calibration of a unit looks. ``work_dir`` holds the captures and profiles (not
    committed)."""
    from ..replay import replay_capture
    from ..sources.simulated.files import write_simulated
    from ..sources.simulated.physics import SimErrors
    from ..sources.simulated.session import simulate_session

    work = Path(work_dir)
    earlier = work / "earlier-session"
    session = work / f"sim-seed{seed}"
    prof = work / "profiles"
    for p in (earlier, session, prof):
        if p.exists():
            raise BenchtoolError(f"{p} exists: give an empty work directory")
    ses0 = simulate_session(1000 + seed, serial=f"SIM-{seed:05d}", errors=SimErrors.random(seed))
    write_simulated(ses0, earlier, 1000 + seed)
    ses = simulate_session(seed)
    write_simulated(ses, session, seed)
    replay_capture(earlier, profiles_dir=prof)
    replay_capture(session, profiles_dir=prof)
    return write_report(session, out_dir, profiles_dir=prof)
