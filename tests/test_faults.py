"""The fault battery: bad paths, bad files, bad profiles, bad write targets, read-only and full
filesystems, kills, concurrent writers, bad serial numbers and a full disk in a live session, over
every subcommand.

Every case: no traceback, one line on stderr when something is wrong, a non-zero exit where an error
is due, and nothing already written lost or overwritten. Real files, real processes, a real tmpfs
(as root; where mounting is not allowed the filesystem cases inject ENOSPC/EROFS at the write call).
"""

from __future__ import annotations

import errno
import json
import os
import random
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from benchtool import BenchtoolError
from benchtool import profiles as pr
from benchtool.capture import CaptureWriter, open_capture, read_events
from benchtool.summary import summarize
from benchtool.cli import main
from benchtool.safeio import WriteError, atomic_write
from benchtool.sources.simulated import simulate_session, write_simulated

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SERIAL = "SIM-00007"
CAPTURE_CMDS = ["inspect", "replay", "noise", "report", "apply"]


def cases(cmds, kinds, report_kinds, noise_kinds=None):
    """(cmd, kind) pairs: every command with every kind, except ``report`` (a full fit and figures,
    seconds each) only with the kinds in ``report_kinds`` and ``noise`` (an Allan deviation, about
    a second) only with ``noise_kinds`` (default: all)."""
    return [(c, k) for c in cmds for k in kinds
            if (not c.startswith("report") or k in report_kinds)
            and (not c.startswith("noise") or noise_kinds is None or k in noise_kinds)]


# --- helpers ---------------------------------------------------------------------------------

def run(capsys, *argv) -> tuple[int, str, str]:
    """Run the CLI in-process: an uncaught exception (a traceback) fails the test right here."""
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "Traceback" not in cap.out
    return rc, cap.out, cap.err


def one_error_line(rc: int, err: str, *needles: str) -> None:
    assert rc != 0, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "error" in lines[0] or "interrupted" in lines[0], err
    for n in needles:
        assert n.lower() in lines[0].lower(), (n, lines[0])


def capture_argv(cmd: str, path, tmp: Path) -> list:
    if cmd == "inspect":
        return ["inspect", path]
    if cmd == "replay":
        return ["replay", path, "--profiles", tmp / "p-replay"]
    if cmd == "noise":
        return ["noise", path]
    if cmd == "report":
        return ["report", path, "--out", tmp / "rep", "--profiles", tmp / "p-report"]
    return ["apply", path, "--profile", SERIAL, "--profiles", tmp / "profiles", "--out", tmp / "out.csv"]


def sub(*argv, stdout=subprocess.PIPE, timeout=120, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "benchtool.cli", *map(str, argv)], stdout=stdout, stderr=subprocess.PIPE,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


def tree_state(d: Path) -> dict:
    """Every file under ``d`` with its bytes (to prove nothing changed)."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# --- shared data (module scope: made once) --------------------------------------------------

@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A short simulated session (at 34 °C from the start) with a profile fitted from it."""
    d = tmp_path_factory.mktemp("faults")
    ses = simulate_session(7, tracks=3, serial=SERIAL, warmup_s=2.0, static_s=20.0, final_s=3.0,
                           ambient_c=34.0, start_temp_c=34.0)
    write_simulated(ses, d / "session", 7)
    assert main(["replay", str(d / "session"), "--profiles", str(d / "profiles")]) == 0
    return d


@pytest.fixture
def work(base, tmp_path) -> Path:
    """A private copy: the session, its profile."""
    shutil.copytree(base / "session", tmp_path / "session")
    shutil.copytree(base / "profiles", tmp_path / "profiles")
    return tmp_path


# --- filesystems: a real small tmpfs, read-only or full ------------------------------------

def _can_mount() -> bool:
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    return True


@contextmanager
def small_fs(tmp: Path, size_kib: int, *, ro: bool = False):
    """A real tmpfs of ``size_kib`` (read-only when ``ro``) at ``tmp/mnt``; None if not allowed."""
    mnt = tmp / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k,mode=0777", "tmpfs", str(mnt)],
                       capture_output=True)
    if r.returncode != 0:
        yield None
        return
    try:
        if ro:
            (mnt / "seed.txt").write_text("kept\n")
            subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True, capture_output=True)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(mnt: Path, leave_bytes: int = 0) -> None:
    """Fill a filesystem up to ``leave_bytes`` free."""
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize - leave_bytes
    if free > 0:
        with open(mnt / "filler", "wb") as f:
            try:
                f.write(b"\0" * free)
            except OSError:
                pass


@pytest.fixture
def full_dir(tmp_path, monkeypatch):
    """A directory on a full filesystem: a real tmpfs filled up, else ENOSPC injected at the write
    calls (os.write) of benchtool's write paths."""
    with small_fs(tmp_path, 256) as mnt:
        if mnt is not None:
            d = mnt / "out"
            d.mkdir()
            fill(mnt)
            yield d
            return
        d = tmp_path / "full"
        d.mkdir()
        real = os.write

        def write(fd, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(os, "write", write)
        yield d
        monkeypatch.setattr(os, "write", real)


@pytest.fixture
def ro_dir(tmp_path, monkeypatch):
    """A directory on a read-only filesystem (a tmpfs remounted ro), else EROFS injected."""
    with small_fs(tmp_path, 256, ro=True) as mnt:
        if mnt is not None:
            yield mnt
            return
        d = tmp_path / "ro"
        d.mkdir()
        orig = os.open

        def op(path, flags, *a, **k):
            if str(path).startswith(str(d)) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
            return orig(path, flags, *a, **k)

        monkeypatch.setattr(os, "open", op)
        yield d


# --- 1. bad paths, over every subcommand that reads a capture --------------------------------

BAD_PATHS = {
    "missing": lambda t: t / "no-such-capture",
    "empty dir": lambda t: (t / "emptydir").mkdir() or t / "emptydir",
    "char device": lambda t: Path("/dev/null"),
    "fifo": lambda t: os.mkfifo(t / "fifo") or t / "fifo",
    "nul byte": lambda t: str(t / "a") + "\x00b",
    "file in place of dir": lambda t: (t / "f").write_text("x") or t / "f" / "raw.bin",
}


@pytest.mark.parametrize("cmd", CAPTURE_CMDS)
@pytest.mark.parametrize("kind", list(BAD_PATHS))
def test_bad_capture_path(work, capsys, cmd, kind):
    path = BAD_PATHS[kind](work)
    rc, out, err = run(capsys, *capture_argv(cmd, path, work))
    one_error_line(rc, err)
    assert not (work / "out.csv").exists() and not (work / "p-replay").exists()


# --- 2. empty, random, truncated, text files (as a bare dump and as raw.bin) ------------------

def _bad_bytes(kind: str, good: bytes) -> bytes:
    rng = random.Random(kind)
    return {"empty": b"", "random": bytes(rng.randrange(256) for _ in range(20000)),
            "text": b"time,gx,gy,gz\n0,1,2,3\n" * 100, "one partial frame": good[:20],
            "nul": b"\0" * 4096}[kind]


@pytest.mark.parametrize("cmd", CAPTURE_CMDS)
@pytest.mark.parametrize("kind", ["empty", "random", "text", "one partial frame", "nul"])
@pytest.mark.parametrize("where", ["dump", "session"])
def test_bad_capture_bytes(work, capsys, cmd, kind, where):
    good = (work / "session" / "raw.bin").read_bytes()
    if where == "dump":
        path = work / "bad.bin"
        path.write_bytes(_bad_bytes(kind, good))
    else:
        path = work / "session"
        (path / "raw.bin").write_bytes(_bad_bytes(kind, good))
    before = tree_state(work / "profiles")
    rc, out, err = run(capsys, *capture_argv(cmd, path, work))
    if cmd == "inspect" and where == "session":
        assert rc == 0  # a session directory is shown even when its raw data hold no frames
    else:
        one_error_line(rc, err)
    assert tree_state(work / "profiles") == before


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=hs.binary(max_size=3000))
def test_random_dump_never_crashes(tmp_path, data):
    p = tmp_path / "h.bin"
    p.write_bytes(data)
    try:
        summarize(open_capture(p))
    except BenchtoolError as e:
        assert "\n" not in str(e)


@pytest.mark.parametrize("cmd,cut", cases(CAPTURE_CMDS, [0.05, 0.5, 0.93, 0.999], [0.93]))
def test_raw_shorter_than_events(work, capsys, cmd, cut):
    raw = work / "session" / "raw.bin"
    with open(raw, "r+b") as f:
        f.truncate(int(raw.stat().st_size * cut))
    rc, out, err = run(capsys, *capture_argv(cmd, work / "session", work))
    if rc == 0:
        if cmd in ("inspect", "replay"):
            assert "before" in out and "events" in out  # the warning: the samples end before the events
    else:
        one_error_line(rc, err)
        if cmd == "replay":
            assert "before its events" in err
    assert "IndexError" not in out + err


# --- 3. corrupt and wrong-typed meta.json / events.jsonl -------------------------------------

EVENT_LINES = {
    "step is a list": lambda e: {**e, "step": [1]},
    "sample is text": lambda e: {**e, "sample": "x"},
    "sample negative": lambda e: {**e, "sample": -5},
    "sample float": lambda e: {**e, "sample": 1.5},
    "sample bool": lambda e: {**e, "sample": True},
    "event number": lambda e: {**e, "event": 5},
    "kind dict": lambda e: {**e, "kind": {"a": 1}},
    "not an object": lambda e: [1, 2],
    "null": lambda e: None,
    "not json": lambda e: "{garbage",
    "deep nesting": lambda e: "[" * 100000 + "]" * 100000,
    "binary": lambda e: b"\xff\xfe\x00",
}


# Every kind of bad line is skipped by read_events, the one reader of events.jsonl (asserted below for
# each kind: the events left are exactly the good ones), so past it every kind is the same input;
# the commands that only consume events (replay, noise, report: a second or more each) run with one
# kind, inspect (which shows the warning) with every kind.
@pytest.mark.parametrize("cmd,kind", [("inspect", k) for k in EVENT_LINES]
                         + [(c, "step is a list") for c in ("replay", "noise", "report")])
def test_bad_event_lines(work, capsys, cmd, kind):
    ev = work / "session" / "events.jsonl"
    lines = ev.read_bytes().splitlines()
    good = [json.loads(ln) for i, ln in enumerate(lines) if i not in (1, 2) and ln.strip()]
    for i in (1, 2):  # two real step events replaced by their corrupt versions
        bad = EVENT_LINES[kind](json.loads(lines[i]))
        lines[i] = bad if isinstance(bad, bytes) else (bad if isinstance(bad, str) else json.dumps(bad)).encode()
    ev.write_bytes(b"\n".join(lines) + b"\n")
    warnings: list = []
    events = read_events(ev, warnings)
    assert len(warnings) == 1 and "bad line" in warnings[0] and all(isinstance(e, dict) for e in events)
    assert events == good  # the bad lines skipped, nothing else
    rc, out, err = run(capsys, *capture_argv(cmd, work / "session", work))
    if rc != 0:
        one_error_line(rc, err)
    if cmd == "inspect":
        assert rc == 0 and "bad line" in out and "samples x" not in out


META_BODIES = {
    "not json": b"{not json",
    "a list": b"[1, 2, 3]",
    "binary": b"\xff\xfe\xfd",
    "empty": b"",
    "wrong types": json.dumps({"serial": 3, "outcome": [1], "procedure": 7, "device": "x", "samples": "many",
                               "gyro_range_dps": "wide", "target_temp_c": "warm"}).encode(),
    "deep nesting": b"[" * 100000 + b"]" * 100000,
}


@pytest.mark.parametrize("cmd,kind", cases(["inspect", "replay", "noise", "report"], list(META_BODIES),
                                           ["wrong types"], ["wrong types", "not json"]))
def test_bad_meta(work, capsys, cmd, kind):
    (work / "session" / "meta.json").write_bytes(META_BODIES[kind])
    rc, out, err = run(capsys, *capture_argv(cmd, work / "session", work))
    if rc != 0:
        one_error_line(rc, err)
    if cmd == "inspect":
        assert rc == 0 and "meta.json" in out
    if cmd == "replay":
        assert rc == 0  # the INFO frames name the unit: the session replays without its metadata


# --- 4. invalid profiles: apply refuses, show names the key, list flags -----------------------

def _mut(path: str, value):
    def f(p):
        d = p
        keys = path.split(".")
        for k in keys[:-1]:
            d = d[k]
        if value is KeyError:
            del d[keys[-1]]
        else:
            d[keys[-1]] = value
    return f


PROFILE_FAULTS = {
    "bias text": (_mut("gyro.bias_dps", "abc"), "gyro.bias_dps"),
    "no gyro": (lambda p: p.pop("gyro"), "[gyro]"),
    "scale short": (_mut("gyro.scale", [1, 2]), "gyro.scale"),
    "cross ragged": (_mut("gyro.cross", [[0, 1, 2], [1, 0], [1, 2, 0]]), "gyro.cross"),
    "device a number": (lambda p: p.__setitem__("device", 3), "[device]"),
    "scale -1": (_mut("gyro.scale", [-1.0, 0.0, 0.0]), "gyro.scale"),
    "bias nan/inf": (_mut("gyro.bias_dps", [float("nan"), float("inf"), 1.0]), "gyro.bias_dps"),
    "scale 1e6": (_mut("gyro.scale", [1e6, 0.0, 0.0]), "gyro.scale"),
    "cross diagonal": (_mut("gyro.cross", [[0.3, 0, 0], [0, 0, 0], [0, 0, 0]]), "gyro.cross"),
    "temperature text": (_mut("conditions.temperature_c", "warm"), "temperature_c"),
    "temperature kelvin": (_mut("conditions.temperature_c", 307.15), "temperature_c"),
    "bias huge": (_mut("gyro.bias_dps", [5000.0, 0.0, 0.0]), "gyro.bias_dps"),
    "ill conditioned": (lambda p: (_mut("gyro.scale", [-0.2] * 3)(p),
                                   _mut("gyro.cross", [[0, -0.2, -0.2], [-0.2, 0, -0.2], [-0.2, -0.2, 0]])(p)),
                        "condition"),
    "serial mismatch": (_mut("device.serial", "OTHER-1"), "device.serial"),
    "sigma negative": (_mut("gyro.scale_sigma", [-1.0, 0, 0]), "gyro.scale_sigma"),
    "no sha": (_mut("capture.sha256", KeyError), "capture.sha256"),
}
RAW_PROFILE_FAULTS = {"not toml": b"this is = = not toml", "binary": b"\xff\xfe\x00\x01", "empty": b"",
                      "wrong schema": b'schema = "other/9"\n'}


def _write_bad_profile(work: Path, kind: str) -> Path:
    import tomllib

    from benchtool.tomlw import dumps

    cur = work / "profiles" / SERIAL / "current.toml"
    if kind in RAW_PROFILE_FAULTS:
        data = RAW_PROFILE_FAULTS[kind]
    else:
        p = tomllib.loads(cur.read_text())
        PROFILE_FAULTS[kind][0](p)
        data = dumps(p).encode()
    # both current.toml and the newest history entry carry the fault (else the reader recovers)
    for f in [cur, pr._history_files(cur.parent / "history")[-1][2]]:
        f.write_bytes(data)
    return cur


# apply, export and the previous-profile look-up of replay and report all read a profile through
# profiles.load_profile: apply proves for every kind that it refuses with one BenchtoolError line;
# replay and report catch exactly that error around the same call, so they run (a fit each) with one
# kind that parses and one that does not.
_REREAD = ["bias text", "not toml"]


@pytest.mark.parametrize("cmd,kind", [(c, k) for c in ("apply", "show", "show --history", "list")
                                      for k in list(PROFILE_FAULTS) + list(RAW_PROFILE_FAULTS)]
                         + [("replay", k) for k in _REREAD] + [("report", "not toml")])
def test_invalid_profile(work, capsys, cmd, kind):
    cur = _write_bad_profile(work, kind)
    prof = work / "profiles"
    if cmd == "apply":
        rc, out, err = run(capsys, "apply", work / "session", "--profile", SERIAL, "--profiles", prof,
                           "--out", work / "out.csv")
        one_error_line(rc, err, str(cur.parent))
        assert not (work / "out.csv").exists()
    elif cmd.startswith("show"):
        rc, out, err = run(capsys, "profile", "show", SERIAL, "--profiles", prof, *cmd.split()[1:])
        one_error_line(rc, err, str(cur.parent))
    elif cmd == "list":
        rc, out, err = run(capsys, "profile", "list", "--profiles", prof)
        assert rc == 0 and SERIAL in out and "unusable" in out and "profile" in err
    else:  # replay / report read the previous profile for the comparison: a bad one is not used
        argv = capture_argv(cmd, work / "session", work)
        argv[argv.index("--profiles") + 1] = prof
        if cmd == "replay":
            argv += ["--no-save"]
        rc, out, err = run(capsys, *argv)
        assert rc == 0, err
    if kind not in RAW_PROFILE_FAULTS:
        needle = PROFILE_FAULTS[kind][1]
        if cmd in ("apply",) or cmd.startswith("show"):
            assert needle in err, (needle, err)


def test_current_toml_is_a_directory(work, capsys):
    cur = work / "profiles" / SERIAL / "current.toml"
    cur.unlink()
    cur.mkdir()
    rc, out, err = run(capsys, "profile", "show", SERIAL, "--profiles", work / "profiles")
    assert rc == 0 and "history version" in out  # recovered from the newest history entry
    rc, out, err = run(capsys, "replay", work / "session", "--profiles", work / "profiles")
    one_error_line(rc, err, "current.toml", "directory")
    assert ".tmp" not in err


# --- 5. write targets: --out a device node, a FIFO, a directory, a symlink ----------------------

def _out_cases(work: Path):
    (work / "real.csv").write_text("keep me\n")
    os.symlink(work / "real.csv", work / "link.csv")
    os.symlink(work / "later.csv", work / "dangling.csv")
    os.symlink("/dev/null", work / "to-null.csv")
    os.mkfifo(work / "fifo.csv")
    (work / "adir").mkdir()
    return {"/dev/full": (Path("/dev/full"), False), "/dev/null": (Path("/dev/null"), False),
            "fifo": (work / "fifo.csv", False), "directory": (work / "adir", False),
            "symlink to file": (work / "link.csv", True), "dangling symlink": (work / "dangling.csv", True),
            "symlink to /dev/null": (work / "to-null.csv", False),
            "missing parent": (work / "nope" / "x.csv", False)}


OUT_KINDS = ["/dev/full", "/dev/null", "fifo", "directory", "symlink to file", "dangling symlink",
             "symlink to /dev/null", "missing parent"]


@pytest.mark.parametrize("cmd,kind", cases(["apply", "noise --kalibr", "report --out"], OUT_KINDS, OUT_KINDS,
                                           ["/dev/full", "fifo", "symlink to file", "symlink to /dev/null"]))
def test_out_targets(work, capsys, cmd, kind):
    target, ok = _out_cases(work)[kind]
    modes = {p: os.lstat(p).st_mode for p in (Path("/dev/full"), Path("/dev/null"), work / "fifo.csv",
                                              work / "link.csv", work / "to-null.csv")}
    if cmd == "apply":
        argv = ["apply", work / "session", "--profile", SERIAL, "--profiles", work / "profiles", "--out", target]
    elif cmd == "noise --kalibr":
        argv = ["noise", work / "session", "--kalibr", target]
    else:
        argv = ["report", work / "session", "--out", target, "--profiles", work / "profiles"]
        ok = kind in ("directory", "missing parent")  # a report's --out is a directory, made if need be
    if cmd == "noise --kalibr" and kind == "missing parent":
        ok = True  # noise makes the directory of its --kalibr file
    rc, out, err = run(capsys, *argv)
    if ok:
        assert rc == 0, err
    else:
        one_error_line(rc, err)
    # device nodes, the FIFO and the links are what they were
    for p, m in modes.items():
        assert os.lstat(p).st_mode == m, p
    if kind == "symlink to file" and ok:
        assert (work / "link.csv").is_symlink() and (work / "real.csv").read_text() != "keep me\n"
    if kind == "dangling symlink" and ok:
        assert (work / "dangling.csv").is_symlink() and (work / "later.csv").is_file()
    assert not list(work.glob(".*.tmp"))


def test_import_and_simulate_refuse_bad_targets(work, capsys):
    csv = work / "in.csv"
    csv.write_text("t,gx,gy,gz,ax,ay,az\n" + "".join(f"{i / 100},0,0,0,0,0,1\n" for i in range(500)))
    (work / "real.csv").write_text("keep\n")
    rc, out, err = run(capsys, "import", csv, "--out", work / "real.csv")
    one_error_line(rc, err)
    assert (work / "real.csv").read_text() == "keep\n"
    rc, out, err = run(capsys, "simulate", work / "session")  # exists, not empty
    one_error_line(rc, err, "not empty")


# --- 6. read-only and full filesystems -------------------------------------------------------

def test_replay_profiles_on_read_only_fs(work, capsys, ro_dir):
    rc, out, err = run(capsys, "replay", work / "session", "--profiles", ro_dir / "profiles")
    one_error_line(rc, err, "read-only")
    assert not (ro_dir / "profiles").exists()


def test_replay_profiles_on_full_fs(work, capsys, full_dir):
    rc, out, err = run(capsys, "replay", work / "session", "--profiles", full_dir / "profiles")
    one_error_line(rc, err, "no space left", "no profile was saved")
    assert not list(full_dir.rglob("*.tmp"))


@pytest.mark.parametrize("cmd", ["simulate", "simulate .bin", "import", "apply", "report", "noise --kalibr"])
def test_writes_on_full_fs(work, capsys, full_dir, cmd):
    csv = work / "in.csv"
    csv.write_text("t,gx,gy,gz,ax,ay,az\n" + "".join(f"{i / 100},0,0,0,0,0,1\n" for i in range(500)))
    argv = {"simulate": ["simulate", full_dir / "sim", "--tracks", "0"],
            "simulate .bin": ["simulate", full_dir / "sim.bin", "--tracks", "0"],
            "import": ["import", csv, "--out", full_dir / "imp"],
            "apply": ["apply", work / "session", "--profile", SERIAL, "--profiles", work / "profiles",
                      "--out", full_dir / "rates.csv"],
            "report": ["report", work / "session", "--out", full_dir / "rep"],
            "noise --kalibr": ["noise", work / "session", "--kalibr", full_dir / "k.yaml"]}[cmd]
    rc, out, err = run(capsys, *argv)
    one_error_line(rc, err, "no space left")
    assert not [p for p in full_dir.rglob("*") if p.name.endswith(".tmp")]


def test_apply_full_fs_keeps_the_old_file(work, capsys, tmp_path):
    with small_fs(tmp_path, 64) as mnt:
        if mnt is None:
            pytest.skip("cannot mount a tmpfs here (covered by the injected-ENOSPC cases)")
        (mnt / "rates.csv").write_text("the previous csv\n")
        fill(mnt)
        rc, out, err = run(capsys, "apply", work / "session", "--profile", SERIAL, "--profiles", work / "profiles",
                           "--out", mnt / "rates.csv")
        one_error_line(rc, err, "no space left", "unchanged")
        assert (mnt / "rates.csv").read_text() == "the previous csv\n"
        assert sorted(p.name for p in mnt.iterdir()) == ["filler", "rates.csv"]


@pytest.mark.parametrize("argv", [["inspect", "--json"], ["replay", "--json", "--no-save"], ["inspect"],
                                  ["noise", "--json"]])
def test_stdout_on_a_full_device(work, argv):
    with open("/dev/full", "w") as full:
        r = sub(argv[0], work / "session", *argv[1:], stdout=full)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "Exception ignored" not in r.stderr
    assert r.stderr.count("\n") == 1 and "No space left" in r.stderr


def test_stdout_closed_pipe(work):
    p = subprocess.Popen([PY, "-m", "benchtool.cli", "inspect", "--json", str(work / "session")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    p.stdout.read(10)
    p.stdout.close()
    err = p.stderr.read().decode()
    p.wait(60)
    assert "Traceback" not in err and "Exception ignored" not in err


def test_session_refuses_unwritable_dirs_at_the_start(work, capsys, ro_dir):
    t0 = time.monotonic()
    rc, out, err = run(capsys, "session", "--simulate", "--auto", "--speed", "40", "--captures", work / "caps",
                       "--profiles", ro_dir / "profiles")
    one_error_line(rc, err, "--profiles")
    rc2, out2, err2 = run(capsys, "session", "--simulate", "--auto", "--speed", "40",
                          "--captures", ro_dir / "caps", "--profiles", work / "p")
    one_error_line(rc2, err2, "--captures")
    assert time.monotonic() - t0 < 10  # refused at once, not after the session's work
    assert not (work / "caps").exists() or not any((work / "caps").iterdir())


# --- 7. kills at random moments, including inside the profile save ----------------------------

def _fork(child) -> int:
    """A forked copy of this process (benchtool already imported, so no interpreter start-up) that
    runs ``child()`` once the parent is listening; returns its pid once it said it is ready. The
    child never returns into pytest: it ends with os._exit, or with the parent's SIGKILL."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 1
        try:
            os.close(r)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            sys.stdout = sys.stderr = open(os.devnull, "w")  # not pytest's capture, which is the parent's
            child(lambda: os.write(w, b"r"))
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    try:
        assert os.read(r, 1) == b"r", "the child died before it was ready"
    finally:
        os.close(r)
    return pid


def _save_loop(pdir: Path, src: Path):
    def child(ready):
        import tomllib

        base = tomllib.loads(src.read_text())
        ready()
        i = 0
        while True:
            i += 1
            base["gyro"]["bias_dps"] = [0.001 * i, 0.0, 0.0]
            pr.save_profile(pdir, base)
    return child


def check_profiles_consistent(pdir: Path, serial: str) -> int:
    """After any kill: list and show work (no traceback), versions are unique, the profile in use is
    the newest history entry. Returns the number of versions."""
    files = pr._history_files(pdir / serial / "history")
    ns = [n for n, _, _ in files]
    assert len(ns) == len(set(ns)), ns
    rows = pr.list_profiles(pdir)
    if not files:
        assert all("error" in r for r in rows if r["serial"] == serial)
        return 0
    prof, path, note = pr.current_entry(pdir, serial)
    newest = pr.read_profile_file(files[-1][2], serial)
    assert prof["gyro"]["bias_dps"] == newest["gyro"]["bias_dps"], (path, note)
    return len(ns)


def test_kills_during_profile_saves(work, tmp_path):
    """30 SIGKILLs at random moments of a process that saves profiles back to back (each save is
    ~1 ms, so most kills land inside one: between the history entry and current.toml, inside
    the temp file, ...). The process is a fork of this one, killed within 50 ms of its first save."""
    src = work / "profiles" / SERIAL / "current.toml"
    pdir = tmp_path / "kp"
    rng = random.Random(10)
    seen = 0
    for k in range(30):
        pid = _fork(_save_loop(pdir, src))
        time.sleep(rng.uniform(0.0, 0.05))
        os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
        n = check_profiles_consistent(pdir, SERIAL)
        assert n >= seen  # nothing lost
        seen = n
        assert main(["profile", "list", "--profiles", str(pdir)]) == 0
    assert seen > 0  # the kills did land among saves
    # a normal save after all that removes any stale temp file and leaves none of its own
    prof = pr.read_profile_file(src)
    pr.save_profile(pdir, prof)
    assert not [f for f in (pdir / SERIAL).rglob("*") if f.name.endswith(".tmp")]
    assert check_profiles_consistent(pdir, SERIAL) == seen + 1


def _cli(argv):
    """A forked process's life as a whole CLI command (its module imported before it says ready, so
    the kills below are timed from the start of the command's work, within a window about as long as
    the command takes)."""
    def child(ready):
        import importlib

        from benchtool.cli import COMMANDS

        importlib.import_module(COMMANDS[argv[0]][0])
        ready()
        main([str(a) for a in argv])
    return child


KILL_WINDOW_S = {"replay": (0.0, 0.5), "simulate": (0.0, 1.0), "import": (0.0, 0.4), "session": (0.3, 2.0)}


@pytest.mark.parametrize("cmd", ["replay", "simulate", "import", "session"])
def test_kills_of_writing_commands(work, tmp_path, capsys, cmd):
    """SIGKILL at random moments of whole commands: whatever is left is readable, nothing half-there
    is used, no traceback afterwards."""
    rng = random.Random(cmd)
    csv = work / "in.csv"
    csv.write_text("t,gx,gy,gz,ax,ay,az\n" + "".join(f"{i / 100},0,0,0,0,0,1\n" for i in range(20000)))
    kept = 0
    for k in range(6):
        out = tmp_path / f"o{k}"
        argv = {"replay": ["replay", work / "session", "--profiles", tmp_path / "kp"],
                "simulate": ["simulate", out, "--tracks", "1"],
                "import": ["import", csv, "--out", out],
                "session": ["session", "--simulate", "--auto", "--speed", "20", "--captures", out,
                            "--profiles", tmp_path / "sp"]}[cmd]
        pid = _fork(_cli(argv))
        time.sleep(rng.uniform(*KILL_WINDOW_S[cmd]))
        os.kill(pid, signal.SIGKILL)  # (a command that has already ended is a zombie until the wait)
        os.waitpid(pid, 0)
        if cmd == "replay":
            if (tmp_path / "kp" / SERIAL).exists():
                check_profiles_consistent(tmp_path / "kp", SERIAL)
        elif cmd == "session":
            for c in (out.iterdir() if out.exists() else []):
                rc, text, err = run(capsys, "inspect", c)  # a killed session's capture: readable, "no outcome"
                assert rc == 0, err
                kept += re.search(r"^frames\s+[1-9]\d* samples", text, re.M) is not None
        elif out.exists():
            rc, _, err = run(capsys, "inspect", out)
            assert rc == 0 or err.count("\n") == 1
    if cmd == "session":
        assert kept, "no kill landed while the session was recording"


# --- 8. eight concurrent writers -------------------------------------------------------------

def _save_n(args):
    pdir, src, k = args
    import tomllib

    p = tomllib.loads(Path(src).read_text())
    p["gyro"]["bias_dps"] = [0.01 * k, 0.0, 0.0]
    pr.save_profile(pdir, p)
    return k


def test_eight_concurrent_writers(work, tmp_path):
    import multiprocessing as mp

    src = work / "profiles" / SERIAL / "current.toml"
    pdir = tmp_path / "cp"
    ctx = mp.get_context("fork")
    with ctx.Pool(8) as pool:
        for rnd in range(5):
            pool.map(_save_n, [(pdir, src, rnd * 8 + i) for i in range(8)])
    ns = [n for n, _, _ in pr._history_files(pdir / SERIAL / "history")]
    assert sorted(ns) == list(range(1, 41))  # 40 saves, 40 distinct version numbers, none lost
    check_profiles_consistent(pdir, SERIAL)
    assert not [f for f in pdir.rglob("*") if f.name.startswith(".")]


def _replay_child(argv, err_path: Path) -> None:
    """A forked process's whole life: one ``benchtool replay``, its stderr kept in ``err_path``."""
    with open(err_path, "w") as err, open(os.devnull, "w") as out:
        sys.stdout, sys.stderr = out, err
        rc = main(argv)
    sys.exit(rc)


def test_eight_concurrent_replays(work, tmp_path, capsys):
    import multiprocessing as mp

    ctx = mp.get_context("fork")  # eight processes at once, each a whole replay
    argv = ["replay", str(work / "session"), "--profiles", str(tmp_path / "rp")]
    procs = [ctx.Process(target=_replay_child, args=(argv, tmp_path / f"err{i}")) for i in range(8)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(180)
    errs = [(tmp_path / f"err{i}").read_text() for i in range(8)]
    assert all(p.exitcode == 0 for p in procs), errs
    h = pr.history(tmp_path / "rp", SERIAL)
    assert sorted(e["n"] for e in h) == list(range(1, 9))
    rc, out, err = run(capsys, "profile", "show", SERIAL, "--history", "--profiles", tmp_path / "rp")
    assert rc == 0 and all(out.count(f"#{n} ") == 1 for n in range(1, 9))


# --- 9. serial numbers: one rule everywhere ----------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(s=hs.text(max_size=80))
def test_serial_rule(s):
    try:
        got = pr.validate_serial(s)
    except BenchtoolError as e:
        assert "invalid serial" in str(e) and "\n" not in str(e).replace(repr(s), "")
        return
    assert got == s and 1 <= len(s) <= 64 and s.isascii() and s.isprintable()
    assert "/" not in s and "\\" not in s and s[0] not in ".-" and not s.isspace()


@pytest.mark.parametrize("cmd", ["simulate", "stream", "record", "replay", "session", "import"])
@pytest.mark.parametrize("serial", ["x" * 300, "-rf", "../up", "a b", ""])
def test_bad_serial_everywhere(work, capsys, cmd, serial):
    if serial == "" and cmd == "replay":
        pytest.skip("empty --serial on replay means: use the capture's (tested below)")
    csv = work / "in.csv"
    csv.write_text("t,gx,gy,gz,ax,ay,az\n" + "".join(f"{i / 100},0,0,0,0,0,1\n" for i in range(200)))
    argv = {"simulate": ["simulate", work / "s"], "stream": ["stream", "--duration", "0.1"],
            "record": ["record", "/dev/null", work / "r"], "replay": ["replay", work / "session", "--profiles",
                                                                      work / "p"],
            "session": ["session", "--simulate", "--auto", "--captures", work / "c", "--profiles", work / "p"],
            "import": ["import", csv, "--out", work / "i"]}[cmd]
    rc, out, err = run(capsys, *argv, f"--serial={serial}")
    if serial == "" and cmd in ("simulate", "stream", "import", "session", "record"):
        if rc == 0:
            return
    one_error_line(rc, err, "serial")
    assert not (work / "-rf").exists() and not (work / "s").exists() and not (work / "i").exists()
    assert not list(work.rglob("-rf"))


def test_empty_serial_on_replay_uses_the_capture(work, capsys):
    rc, out, err = run(capsys, "replay", work / "session", "--serial=", "--profiles", work / "p")
    assert rc == 0 and f"unit {SERIAL}" in out


@pytest.mark.parametrize("bridge", ["bad serial", "../../etc", "-rf", "x" * 70])
def test_bridge_reports_an_invalid_serial(tmp_path, bridge):
    from benchtool.procedure import load_procedure
    from benchtool.session import SimBench, run_session

    from test_procedure import HangWatch

    proc = load_procedure(None)
    bench = SimBench(seed=2, speed=20.0, serial=bridge)
    eng = run_session(proc, bench=bench, capture_dir=tmp_path / "cap", profiles_dir=tmp_path / "p", auto=False)
    try:
        eng.start()
        # waits on the session's state (the identify step asking for the serial, or the session gone
        # past it), not on the wall clock; HangWatch fails a real hang, saying where the session is
        watch = HangWatch(eng)
        while True:
            st = watch.check()
            if st is not None and (st.finished or st.step not in ("connect", "identify")
                                   or (st.step == "identify" and st.status == "input")):
                break
            if st is not None and st.step == "connect" and "start" in st.commands:
                eng.command("start")
            elif st is not None and st.step == "connect" and "next" in st.commands:
                eng.command("next")
            time.sleep(0.05)
        assert st.step == "identify" and st.status == "input", (st.step, st.status, st.message)
        assert "bridge reports serial" in st.message and "refused" in st.message
        assert repr(bridge[:40])[1:-1] in st.message or bridge[:40] in st.message
        import threading

        taken = threading.Event()
        eng.command("serial", value="TYPED-01")
        eng.post(taken.set)  # runs in the engine's thread after the command (one queue, in order)
        while not taken.is_set() and not eng.finished.is_set():
            watch.check()
            time.sleep(0.05)
        assert eng.serial == "TYPED-01", (eng.latest.step, eng.latest.status, eng.latest.message)
    finally:
        eng.command("abort", reason="test over")
        eng.wait(10)
        eng.join(5)
        bench.stop()
        eng.capture.close()


# --- 10. the full disk in a live session --------------------------------------------------------

def test_full_disk_session_cli(tmp_path, capsys):
    """``session --auto`` with its captures on a 2 MiB tmpfs: the disk fills ~3 s in; one message,
    exit 2, no traceback, no reconnect loop, the capture inspects up to that point."""
    with small_fs(tmp_path, 2048) as mnt:
        if mnt is None:
            pytest.skip("cannot mount a tmpfs here (the writer's fault path is tested with ENOSPC injected)")
        try:  # a hang guard only (a loop of reconnects, a session going on): ~4 s of wall time quiet
            r = sub("session", "--simulate", "--auto", "--speed", "20", "--captures", mnt / "caps",
                    "--profiles", tmp_path / "p", timeout=300)
        except subprocess.TimeoutExpired as e:
            pytest.fail(f"the session did not end within {e.timeout:g} s after its disk filled: {e.output!r}")
        text = r.stdout + r.stderr
        assert r.returncode == 2, text
        assert "Traceback" not in text
        assert text.count("No space left on device") == 1, text
        assert "LINK" not in text and "reconnect" not in text.lower()
        cap = next((mnt / "caps").iterdir())
        raw = cap / "raw.bin"
        size = raw.stat().st_size
        assert f"{size} B of raw data" in text  # the message says exactly what is kept
        rc, out, err = run(capsys, "inspect", "--json", cap)
        assert rc == 0, err
        s = json.loads(out)
        assert s["frames"] > 1000 and s["bytes"] == size
        # the session stopped at the first failed write, in sample time whatever the host's speed: the
        # fault is its last log line, at the sample time the capture ends (nothing went on after it)
        log = [ln for ln in r.stdout.splitlines() if ln.startswith("[")]
        assert "RECORDING STOPPED" in log[-1], r.stdout
        at_s = float(re.match(r"\[\s*([0-9.]+) s\]", log[-1]).group(1))
        assert abs(at_s - s["duration_s"]) < 0.5, (at_s, s["duration_s"])


def test_full_disk_session_stops_within_a_second(tmp_path):
    from benchtool.procedure import load_procedure
    from benchtool.session import SimBench, run_session

    with small_fs(tmp_path, 1536) as mnt:
        if mnt is None:
            pytest.skip("cannot mount a tmpfs here")
        proc = load_procedure(None)
        bench = SimBench(seed=3, speed=20.0)
        eng = run_session(proc, bench=bench, capture_dir=mnt / "cap", profiles_dir=tmp_path / "p", auto=True)
        shown = []
        eng.on_state = lambda st: shown.append(st.link_problem) if st.link_problem else None
        try:
            eng.start()
            assert eng.wait(60), "the session did not end"
        finally:
            eng.join(5)
            bench.stop()
        cw = eng.capture
        assert cw.fault is not None and cw.fault.errno == errno.ENOSPC
        assert eng.write_fault_at - cw.fault_at < 1.0  # recording stopped, the session told, within 1 s
        assert eng.outcome == "aborted" and not (eng.source and eng.source._thread.is_alive())
        size = (mnt / "cap" / "raw.bin").stat().st_size
        time.sleep(1.0)
        assert (mnt / "cap" / "raw.bin").stat().st_size == size == cw.bytes_written  # nothing after the fault
        assert len(set(shown)) == 1 and "No space left" in shown[0] and str(mnt / "cap") in shown[0]
        assert "free there" in shown[0]
        cw.close()
        c = open_capture(mnt / "cap")
        assert c.decoded.stats.frames > 1000  # the capture replays up to the fault


def test_capture_writer_stops_at_the_first_failed_write(tmp_path, monkeypatch):
    """Without a tmpfs: ENOSPC injected at the write call; the fault is raised once and every later
    write fails at once without touching the disk; end/close do not raise."""
    cw = CaptureWriter(tmp_path / "c")
    cw.write(b"abc")
    calls = []
    real = os.write

    def w(fd, data):
        calls.append(fd)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", w)
    with pytest.raises(OSError) as ei:
        cw.write(b"def")
    assert ei.value is cw.fault and "3 B of raw data" in str(cw.fault) and str(tmp_path / "c") in str(cw.fault)
    n = len(calls)
    for _ in range(5):
        with pytest.raises(OSError):
            cw.write(b"x")
        with pytest.raises(OSError):
            cw.event("warning", message="x")
    assert len(calls) == n  # no more attempts
    monkeypatch.setattr(os, "write", real)  # room again: end() records the fault in meta.json
    cw.end("aborted")
    cw.close()
    assert (tmp_path / "c" / "raw.bin").read_bytes() == b"abc"
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta["outcome"] == "aborted" and "No space" in meta["write_fault"]


def test_atomic_write_refuses_non_regular(tmp_path):
    os.mkfifo(tmp_path / "f")
    for p in (Path("/dev/full"), tmp_path / "f", tmp_path):
        with pytest.raises(WriteError, match="not a regular file"):
            atomic_write(p, b"x")
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode) and stat.S_ISFIFO(os.stat(tmp_path / "f").st_mode)


# --- 11. readers under random records -------------------------------------------------------------

_json = hs.recursive(hs.none() | hs.booleans() | hs.integers(-10**6, 10**9) | hs.floats(allow_nan=True)
                     | hs.text(max_size=8), lambda c: hs.lists(c, max_size=3) | hs.dictionaries(hs.text(max_size=4), c,
                                                                                              max_size=3),
                     max_leaves=6)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(recs=hs.lists(hs.fixed_dictionaries({"event": hs.sampled_from(["step_start", "step_end", "warning", "end"])},
                                           optional={"step": _json, "kind": _json, "sample": _json, "outcome": _json,
                                                     "message": _json}), max_size=8),
       meta=hs.dictionaries(hs.sampled_from(["serial", "outcome", "procedure", "device", "samples", "started",
                                             "gyro_range_dps", "target_temp_c"]), _json, max_size=6))
def test_random_events_and_meta_never_crash(base, tmp_path, recs, meta):
    d = tmp_path / "h"
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    (d / "raw.bin").write_bytes((base / "session" / "raw.bin").read_bytes()[:40000])
    (d / "events.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (d / "meta.json").write_text(json.dumps(meta))
    cap = open_capture(d)
    s = summarize(cap)
    json.dumps(s, default=str)
    from benchtool.summary import format_summary
    from benchtool.replay import usable_steps
    from benchtool.capture import steps_from_events

    format_summary(s)
    steps = usable_steps(steps_from_events(cap.events), s["frames"], [])
    assert all(isinstance(x["start"], int) and x["end"] <= s["frames"] for x in steps)


def test_profile_with_unknown_extra_tables_is_accepted(work):
    import tomllib

    p = tomllib.loads((work / "profiles" / SERIAL / "current.toml").read_text())
    # ([gyro.thermal] is no longer unknown: benchtool/thermal.py validates it)
    p["gyro"]["vibration"] = {"model": "linear", "rectification_dps_per_g2": [0.001, 0.0, -0.002]}
    p["future"] = {"anything": "kept"}
    pr.save_profile(work / "profiles", p)
    got = pr.load_profile(work / "profiles", SERIAL)
    assert got["gyro"]["vibration"]["model"] == "linear" and got["future"] == {"anything": "kept"}


# --- 12. every subcommand: a bad argument is one line, and export under the write policy -------

EVERY = {
    "demo": lambda w, ro: ["demo", "--out", ro / "demo"],
    "simulate": lambda w, ro: ["simulate", w / "x", "--tracks", "-1"],
    "stream": lambda w, ro: ["stream", "--speed", "0"],
    "record": lambda w, ro: ["record", w / "no-such-port", w / "r"],
    "inspect": lambda w, ro: ["inspect", w / "missing"],
    "replay": lambda w, ro: ["replay", w / "missing"],
    "profile show": lambda w, ro: ["profile", "show", "NOPE-1", "--profiles", w / "profiles"],
    "profile list": lambda w, ro: ["profile", "list", "--profiles", w / "session" / "raw.bin"],
    "apply": lambda w, ro: ["apply", w / "session", "--profile", "NOPE-1", "--profiles", w / "profiles",
                            "--out", w / "o.csv"],
    "session": lambda w, ro: ["session", "--simulate", "--auto", "--speed", "0", "--captures", w / "c"],
    "report": lambda w, ro: ["report", w / "missing"],
    "import": lambda w, ro: ["import", w / "missing.csv", "--out", w / "i"],
    "noise": lambda w, ro: ["noise", w / "missing"],
    "export": lambda w, ro: ["export", "NOPE-1", "--format", "px4", "--profiles", w / "profiles", "--out", w / "e"],
}


@pytest.mark.parametrize("cmd", list(EVERY))
def test_every_subcommand_bad_argument(work, capsys, ro_dir, cmd):
    rc, out, err = run(capsys, *EVERY[cmd](work, ro_dir))
    if cmd == "profile list":
        assert rc == 0 and "no profiles" in out  # not a directory: nothing to list
        return
    one_error_line(rc, err)


def test_devices_json_on_a_full_stdout():
    with open("/dev/full", "w") as full:
        r = sub("devices", "--json", stdout=full)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1


@pytest.mark.parametrize("kind", OUT_KINDS)
def test_export_out_targets(work, capsys, kind):
    target, ok = _out_cases(work)[kind]
    rc, out, err = run(capsys, "export", SERIAL, "--format", "px4", "--profiles", work / "profiles", "--out", target)
    if ok:
        assert rc == 0, err
    else:
        one_error_line(rc, err)
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode) and os.path.islink(work / "link.csv")


@pytest.mark.parametrize("kind", ["bias text", "scale -1", "ill conditioned", "not toml"])
def test_export_refuses_an_invalid_profile(work, capsys, kind):
    cur = _write_bad_profile(work, kind)
    rc, out, err = run(capsys, "export", SERIAL, "--format", "kalibr", "--profiles", work / "profiles",
                       "--out", work / "k.yaml")
    one_error_line(rc, err, str(cur.parent))
    assert not (work / "k.yaml").exists()


def test_export_on_a_full_fs(work, capsys, full_dir):
    rc, out, err = run(capsys, "export", SERIAL, "--format", "px4", "--profiles", work / "profiles",
                       "--out", full_dir / "p.params")
    one_error_line(rc, err, "no space left")
