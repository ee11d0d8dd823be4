"""``benchtool import``: foreign recordings as captures of physical arrays (never ADIS16405 words).

Round trips (CSV with and without a header, units, time units, fixed rate, counts, gzip, imu_tk's
two-file format), the capture that comes out (``open_capture``, ``.decoded.batch`` a physical
SampleBatch that slices, concatenates and flags saturation), the fit through ``replay`` (gravity
only without a magnetometer), and malformed inputs: each one clear line on stderr, exit status 2,
no traceback, nothing written.
"""

from __future__ import annotations

import gzip
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from benchtool import cli, importer
from benchtool.batch import SampleBatch
from benchtool.capture import IMPORTED_FORMAT, open_capture
from benchtool.summary import summarize

DEG = math.pi / 180.0


def run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def one_error(argv, capsys, *needles):
    """The CLI fails with exactly one line on stderr, exit 2, naming every needle."""
    rc, out, err = run(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, out, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("benchtool import: error: ")
    for nd in needles:
        assert nd.lower() in lines[0].lower(), (nd, lines[0])
    return lines[0]


def _rows(n=400, fs=100.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs + 12.5
    g = rng.normal(0, 0.1, (n, 3)) + [0.3, -0.2, 0.1]
    a = rng.normal(0, 0.002, (n, 3)) + [0.0, 0.0, 1.0]
    m = rng.normal(0, 0.001, (n, 3)) + [0.2, 0.0, -0.4]
    temp = 25.0 + rng.normal(0, 0.05, n)
    return t, g, a, m, temp


def _write_csv(path, cols, header=None, delim=",", fmt="%.9g"):
    data = np.column_stack(cols)
    with open(path, "w") as f:
        if header is not None:
            f.write(delim.join(header) + "\n")
        for row in data:
            f.write(delim.join(fmt % v for v in row) + "\n")
    return path


# --- round trips ---------------------------------------------------------------------------------------


def test_csv_with_header_guesses_mapping_and_units(tmp_path, capsys):
    t, g, a, m, temp = _rows()
    hdr = ["Time (s)", "Gyroscope X (deg/s)", "Gyroscope Y (deg/s)", "Gyroscope Z (deg/s)",
           "Accelerometer X (g)", "Accelerometer Y (g)", "Accelerometer Z (g)",
           "Magnetometer X (uT)", "Magnetometer Y (uT)", "Magnetometer Z (uT)", "Temperature (C)"]
    src = _write_csv(tmp_path / "log.csv", [t, g, a, m * 100.0, temp], hdr)  # field in µT
    out = tmp_path / "cap"
    rc, o, err = run(["import", str(src), "--out", str(out), "--serial", "XIO-1", "--model", "x-io NGIMU"], capsys)
    assert rc == 0, err
    assert "mag unit ut taken from the header" in o
    cap = open_capture(out)
    assert cap.is_imported and cap.is_session and cap.meta["format"] == IMPORTED_FORMAT
    assert cap.meta["serial"] == "XIO-1" and cap.meta["model"] == "x-io NGIMU"
    src_meta = cap.meta["sources"][0]
    import hashlib

    assert src_meta["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert cap.meta["mapping"]["gx"] == "Gyroscope X (deg/s)"
    b = cap.decoded.batch
    assert isinstance(b, SampleBatch) and b.is_physical and len(b) == len(t)
    assert np.allclose(b.t_s, t - t[0], atol=1e-12) and cap.meta["units"]["t0_source"] == pytest.approx(12.5)
    assert np.allclose(b.gyro_dps, g, rtol=1e-8) and np.allclose(b.accel_g, a, rtol=1e-8)
    assert np.allclose(b.mag_gauss, m, rtol=1e-8) and np.allclose(b.temp_c, temp, rtol=1e-8)
    assert cap.decoded.info is None and cap.decoded.stats.frames == len(t)
    s = summarize(cap)
    assert s["kind"] == "imported" and s["imported"]["has_mag"] and s["frames"] == len(t)
    assert (out / "events.jsonl").read_text() == ""
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())  # written atomically, no leftovers
    rc, o, _ = run(["inspect", str(out)], capsys)
    assert rc == 0 and "imported recording" in o and "x-io NGIMU serial XIO-1" in o


def test_csv_without_header_by_indices_units_and_time_units(tmp_path, capsys):
    t, g, a, m, _ = _rows()
    # accel first, rad/s, m/s^2, time in ms, semicolon separated, gzip'd
    cols = [a * importer.G0, t * 1e3, np.radians(g), m * 1e5]
    path = tmp_path / "raw.txt.gz"
    text = "\n".join(";".join(f"{v:.12g}" for v in row) for row in np.column_stack(cols)) + "\n"
    path.write_bytes(gzip.compress(text.encode()))
    out = tmp_path / "cap"
    rc, o, err = run(["import", str(path), "--out", str(out), "--columns",
                      "ax=0,ay=1,az=2,t=3,gx=4,gy=5,gz=6,mx=7,my=8,mz=9", "--time-unit", "ms",
                      "--gyro-unit", "rps", "--accel-unit", "mps2", "--mag-unit", "nt"], capsys)
    assert rc == 0, err
    cap = open_capture(out)
    b = cap.decoded.batch
    assert np.allclose(b.t_s, t - t[0], atol=1e-9)
    assert np.allclose(b.gyro_dps, g, rtol=1e-9) and np.allclose(b.accel_g, a, rtol=1e-9)
    assert np.allclose(b.mag_gauss, m, rtol=1e-9)
    assert not np.isfinite(b.temp_c).any()  # no temperature: NaN, not invented
    assert cap.meta["sources"][0]["compression"] == "gzip"
    assert cap.meta["serial"].startswith("imported-")


def test_counts_with_offset_and_scale_and_a_fixed_rate(tmp_path, capsys):
    t, g, a, _, _ = _rows()
    gc = np.rint(g / 0.01 + 2048)
    ac = np.rint(a / 0.001 + 512)
    src = _write_csv(tmp_path / "c.tsv", [gc, ac], delim="\t", fmt="%d")
    out = tmp_path / "cap"
    rc, _, err = run(["import", str(src), "--out", str(out), "--columns", "gx=0,gy=1,gz=2,ax=3,ay=4,az=5",
                      "--rate", "200", "--gyro-unit", "counts", "--gyro-scale", "0.01", "--gyro-offset", "2048",
                      "--accel-unit", "counts", "--accel-scale", "0.001", "--accel-offset", "512"], capsys)
    assert rc == 0, err
    b = open_capture(out).decoded.batch
    assert np.allclose(np.diff(b.t_s), 1 / 200.0)
    assert np.allclose(b.gyro_dps, (gc - 2048) * 0.01) and np.allclose(b.accel_g, (ac - 512) * 0.001)
    assert np.all(b.mag_gauss == 0.0)  # no magnetometer: zeros (the fit goes gravity only)


def _imu_tk_files(tmp_path, n=300, names=("acc.mat", "gyro.mat")):
    t = 0.02984 + np.arange(n) * 0.01
    rng = np.random.default_rng(1)
    acc = np.rint(32768 + rng.normal(0, 3, (n, 3)) + [0, 0, 4060])
    gyr = np.rint(32768 + rng.normal(0, 5, (n, 3)) + [9, -308, -256])
    pa, pg = tmp_path / names[0], tmp_path / names[1]
    for p, x in ((pa, acc), (pg, gyr)):
        np.savetxt(p, np.column_stack([t, x]), fmt="%.7e", delimiter="   ")
    return pa, pg, t, acc, gyr


def test_imu_tk_two_files_with_documented_defaults(tmp_path, capsys):
    pa, pg, t, acc, gyr = _imu_tk_files(tmp_path)
    out = tmp_path / "cap"
    # the gyro file first: recognised by its name
    rc, o, err = run(["import", "--format", "imu_tk", str(pg), str(pa), "--out", str(out)], capsys)
    assert rc == 0, err
    cap = open_capture(out)
    b = cap.decoded.batch
    k = 180 / math.pi / importer.IMU_TK_GYRO_LSB_PER_RPS
    assert np.allclose(b.gyro_dps, (gyr - 32768) * k)
    assert np.allclose(b.accel_g, (acc - 32768) / (importer.IMU_TK_ACCEL_LSB_PER_MPS2 * importer.G0))
    assert cap.meta["units"]["gyro"] == "counts" and cap.meta["scales"]["gyro_offset"] == 32768
    assert cap.meta["gyro_range_dps"] == pytest.approx(32767 * k)
    assert {s["role"] for s in cap.meta["sources"]} == {"accel", "gyro"}
    assert "by file name" in " ".join(cap.meta["notes"])
    # given scales and offsets win
    out2 = tmp_path / "cap2"
    rc, _, err = run(["import", "--format", "imu_tk", str(pa), str(pg), "--out", str(out2),
                      "--gyro-scale", "0.01", "--gyro-offset", "32700"], capsys)
    assert rc == 0, err
    assert np.allclose(open_capture(out2).decoded.batch.gyro_dps, (gyr - 32700) * 0.01)


def test_physical_batch_slices_concatenates_and_flags_saturation():
    t, g, a, m, temp = _rows(100)
    g[10, 1] = 500.0
    b = SampleBatch.from_physical(t, g, a, m, temp, gyro_range_dps=400.0)
    assert b.saturated.sum() == 1 and not b.stale.any() and not b.alarm.any()
    part = b[5:50]
    assert part.is_physical and np.array_equal(part.gyro_dps, g[5:50]) and np.array_equal(part.t_s, t[5:50])
    assert np.array_equal(b[::7].accel_g, a[::7])
    c = SampleBatch.concat([b[:30], b[30:]])
    assert c.is_physical and np.array_equal(c.mag_gauss, m) and np.array_equal(c.temp_c, temp)
    assert np.array_equal(b.gyro_lsb, np.rint(g / 0.05).astype(np.int32))  # the raw view for legacy readers
    nb = SampleBatch.from_physical(t, g, a)
    assert np.all(nb.mag_gauss == 0) and np.all(np.isnan(nb.temp_c)) and not nb.saturated.any()


def test_imported_recording_replays_gravity_only(tmp_path, capsys):
    """A simulated many-pose session at 102.4 Hz, exported as CSV without its magnetometer,
    imported and replayed: the fit goes gravity only, calibrates the accelerometer from the rests
    and writes a profile with [accel] beside [gyro]."""
    sim = pytest.importorskip("benchtool.sources.simulated")
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(5, tracks=16, track_s=5.0, track_rest_s=1.0, warmup_s=0.0, static_s=20.0,
                               attitude_s=0.0, final_s=2.0, start_temp_c=34.0, nominal_rate_hz=102.4)
    b = decode_bytes(ses.data).batch
    src = _write_csv(tmp_path / "sim.csv", [b.t_s, b.gyro_dps, b.accel_g, b.temp_c],
                     ["t", "gx", "gy", "gz", "ax", "ay", "az", "temp"], fmt="%.10g")
    out = tmp_path / "cap"
    rc, _, err = run(["import", str(src), "--out", str(out), "--serial", "SIM-CSV"], capsys)
    assert rc == 0, err
    rc, o, err = run(["replay", str(out), "--profiles", str(tmp_path / "profiles")], capsys)
    assert rc == 0, err
    assert "no magnetic field measured" in o and "gravity only" in o
    import tomllib

    prof = tomllib.loads((tmp_path / "profiles" / "SIM-CSV" / "current.toml").read_text())
    assert prof["device"]["model"] == "imported"
    assert prof["accel"]["level"] == "full" and len(prof["accel"]["scale_sigma"]) == 3
    assert "mag" not in prof
    e = ses.truth.errors
    assert np.all(np.abs(np.array(prof["gyro"]["scale"]) - e.gyro_scale) < 4 * np.array(prof["gyro"]["scale_sigma"]))
    # the noise figures of an imported capture (temperature present)
    rc, o, err = run(["noise", str(out), "--json"], capsys)
    assert rc == 0, err
    assert json.loads(o)["rate_hz"] == pytest.approx(102.4, rel=0.01)


# --- malformed inputs: one clear line each ---------------------------------------------------------------


def _ok_csv(tmp_path, n=50):
    t, g, a, _, _ = _rows(n)
    return _write_csv(tmp_path / "ok.csv", [t, g, a], ["t", "gx", "gy", "gz", "ax", "ay", "az"])


def test_malformed_files_are_one_clear_line_each(tmp_path, capsys):
    out = str(tmp_path / "cap")
    imp = lambda *files, extra=(): ["import", *map(str, files), "--out", out, *extra]  # noqa: E731

    empty = tmp_path / "empty.csv"
    empty.write_text("")
    one_error(imp(empty), capsys, "empty.csv is empty")

    comments = tmp_path / "comments.csv"
    comments.write_text("# nothing here\n\n% nor here\n")
    one_error(imp(comments), capsys, "no data lines")

    hdr_only = tmp_path / "hdr.csv"
    hdr_only.write_text("t,gx,gy,gz,ax,ay,az\n")
    one_error(imp(hdr_only), capsys, "header line but no data lines")

    lines = _ok_csv(tmp_path).read_text().splitlines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:5] + ["1.0,2.0,3.0"] + lines[5:]) + "\n")
    one_error(imp(short), capsys, "short.csv line 6 has 3 fields", "header has 7")

    bad = tmp_path / "bad.csv"
    rows = lines[:8] + [lines[8].replace(lines[8].split(",")[4], "abc", 1)] + lines[9:]
    bad.write_text("\n".join(rows) + "\n")
    one_error(imp(bad), capsys, "bad.csv line 9, column 5 ('ax')", "'abc' is not a number")

    nan = tmp_path / "nan.csv"
    nan.write_text("\n".join(lines[:3] + [lines[3].replace(lines[3].split(",")[2], "nan", 1)] + lines[4:]) + "\n")
    one_error(imp(nan), capsys, "nan.csv line 4, column 3 ('gy')", "not a finite number")

    back = tmp_path / "back.csv"
    r = [ln.split(",") for ln in lines]
    r[20][0] = r[10][0]
    back.write_text("\n".join(",".join(x) for x in r) + "\n")
    one_error(imp(back), capsys, "back.csv line 21", "time goes backwards")

    rep = tmp_path / "rep.csv"
    r = [ln.split(",") for ln in lines]
    r[30][0] = r[29][0]
    rep.write_text("\n".join(",".join(x) for x in r) + "\n")
    one_error(imp(rep), capsys, "rep.csv line 31", "time repeats")

    ok = _ok_csv(tmp_path)
    one_error(imp(ok, extra=["--columns", "t=t,gx=gx,gy=gy,gz=gz,ax=ax,ay=ay,az=accel_z"]), capsys,
              "maps az to 'accel_z', which is not a column of ok.csv")
    one_error(imp(ok, extra=["--columns", "t=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=12"]), capsys,
              "maps az to column 12", "has 7 columns")
    one_error(imp(ok, extra=["--columns", "t=0,gx=1,gy=2,gz=3,ax=4,ay=5"]), capsys, "no az")
    one_error(imp(ok, extra=["--columns", "t=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6,mx=1"]), capsys, "magnetometer needs mx, my and mz")
    one_error(imp(ok, extra=["--columns", "t=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6,q=2"]), capsys, "unknown field 'q'")
    one_error(imp(ok, extra=["--columns", "t=0,gx=1,gy=1,gz=3,ax=4,ay=5,az=6"]), capsys, "both gx and gy to column 1")
    one_error(imp(ok, extra=["--rate", "100"]), capsys, "either a time column or --rate")
    one_error(imp(ok, extra=["--gyro-unit", "counts"]), capsys, "needs --gyro-scale")
    one_error(imp(ok, extra=["--gyro-unit", "furlongs"]), capsys, "unknown gyro unit 'furlongs'")

    nohdr = tmp_path / "nohdr.csv"
    nohdr.write_text("\n".join(lines[1:]) + "\n")
    one_error(imp(nohdr), capsys, "no header to take the columns from", "--columns")
    noguess = tmp_path / "noguess.csv"
    noguess.write_text("\n".join(["a,b,c,d,e,f,g"] + lines[1:]) + "\n")
    one_error(imp(noguess), capsys, "cannot tell the columns of noguess.csv from its header")

    corrupt = tmp_path / "corrupt.csv.gz"
    corrupt.write_bytes(gzip.compress(ok.read_bytes())[:40])
    one_error(imp(corrupt), capsys, "gzip-compressed but cannot be decompressed")
    binary = tmp_path / "rec.npz"
    binary.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    one_error(imp(binary), capsys, "not a text file")
    one_error(imp(tmp_path / "missing.csv"), capsys, "no such file")
    one_error(imp(tmp_path), capsys, "is a directory")
    one_error(imp(ok, ok), capsys, "takes one file")
    one_error(imp(ok, extra=["--serial", "a/b"]), capsys, "invalid serial number")

    assert not Path(out).exists()  # nothing written by any failed import
    Path(out).mkdir()
    (Path(out) / "x").write_text("x")
    one_error(imp(ok), capsys, "exists and is not empty")


def test_malformed_imu_tk_files(tmp_path, capsys):
    out = str(tmp_path / "cap")
    pa, pg, t, acc, gyr = _imu_tk_files(tmp_path)
    one_error(["import", "--format", "imu_tk", str(pa), "--out", out], capsys, "takes two files")
    short = tmp_path / "g_short.mat"
    short.write_text("\n".join(pg.read_text().splitlines()[:-3]) + "\n")
    one_error(["import", "--format", "imu_tk", str(pa), str(short), "--out", out], capsys, "has 300 rows", "297")
    shifted = tmp_path / "g_shift.mat"
    np.savetxt(shifted, np.column_stack([t + np.where(np.arange(t.size) >= 100, 0.005, 0.0), gyr]), fmt="%.7e")
    one_error(["import", "--format", "imu_tk", str(pa), str(shifted), "--out", out], capsys, "differ at row 101")
    five = tmp_path / "g5.mat"
    np.savetxt(five, np.column_stack([t, gyr, gyr[:, :1]]), fmt="%.7e")
    one_error(["import", "--format", "imu_tk", str(pa), str(five), "--out", out], capsys, "has 5 columns", "4 (t x y z)")
    assert not Path(out).exists()


def test_real_imu_tk_data_imports_when_present(tmp_path, capsys):
    d = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "imu_tk_xsens"
    if not (d / "xsens_acc.mat.gz").is_file():
        pytest.skip("../shared/realdata/imu_tk_xsens not present")
    out = tmp_path / "xsens"
    rc, o, err = run(["import", "--format", "imu_tk", str(d / "xsens_acc.mat.gz"), str(d / "xsens_gyro.mat.gz"),
                      "--out", str(out)], capsys)
    assert rc == 0, err
    cap = open_capture(out)
    assert len(cap.decoded.batch) == 51175
    assert cap.meta["sources"][0]["sha256_uncompressed"] == \
        "335a234736ff4dd8741118283d5d4cd389ac54b04d00e6cd8d48ca3e532b7510"


def test_recording_without_temperature_goes_through_every_command(tmp_path, capsys):
    """No temperature column: replay, noise, report and apply say "not measured" (nan), no traceback;
    apply writes the imported floats, not values rounded to ADIS16405 steps."""
    sim = pytest.importorskip("benchtool.sources.simulated")
    from benchtool.protocol import decode_bytes

    ses = sim.simulate_session(6, tracks=12, track_s=5.0, track_rest_s=1.0, warmup_s=0.0, static_s=20.0,
                               attitude_s=0.0, final_s=2.0, start_temp_c=34.0, nominal_rate_hz=102.4)
    b = decode_bytes(ses.data).batch
    g = b.gyro_dps + 0.001234  # off the ADIS16405's 0.05 °/s grid
    src = _write_csv(tmp_path / "notemp.csv", [b.t_s, g, b.accel_g], ["t", "gx", "gy", "gz", "ax", "ay", "az"],
                     fmt="%.10g")
    cap = tmp_path / "cap"
    assert run(["import", str(src), "--out", str(cap), "--serial", "NT-1"], capsys)[0] == 0
    prof = tmp_path / "profiles"
    rc, _, err = run(["replay", str(cap), "--profiles", str(prof)], capsys)
    assert rc == 0, err
    rc, o, err = run(["noise", str(cap)], capsys)
    assert rc == 0 and "not measured" in o, err
    rc, _, err = run(["report", str(cap), "--out", str(tmp_path / "rep"), "--profiles", str(prof)], capsys)
    assert rc == 0 and "Traceback" not in err, err
    rc, _, err = run(["apply", "--profile", "NT-1", "--profiles", str(prof), str(cap), "--out",
                      str(tmp_path / "out.csv")], capsys)
    assert rc == 0, err
    rows = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    assert np.allclose(rows["raw_gyro_x_dps"][:50], g[:50, 0], atol=1e-6)
    assert np.all(np.isnan(rows["temp_c"]))


# --- device facts belong to their device ----------------------------------------------------------------


def test_imported_imu_gets_its_own_figures_never_the_adis16405s(tmp_path, capsys):
    """Another IMU (its gyro bias wanders 0.03 °/s, four times the ADIS16405's 0.007) recorded with a
    magnetometer and imported from CSV: replay's profile, its notes, the noise report and the HTML
    report carry that IMU's own measured figures (or say the wide prior), never a number of the
    ADIS16405's datasheet; ``--bias-instability`` (the operator's datasheet figure) is used and recorded."""
    import re
    import tomllib

    sim = pytest.importorskip("benchtool.sources.simulated")
    from benchtool.protocol import decode_bytes
    from benchtool.sensors import adis16405 as adis

    ses = sim.simulate_session(11, tracks=4, warmup_s=0.0, static_s=30.0, attitude_s=1.0, final_s=2.0,
                               start_temp_c=34.0, nominal_rate_hz=102.4, bias_wander_sigma_dps=0.03)
    b = decode_bytes(ses.data).batch
    src = _write_csv(tmp_path / "other.csv", [b.t_s, b.gyro_dps, b.accel_g, b.mag_gauss, b.temp_c],
                     ["t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "temp"], fmt="%.10g")
    cap = tmp_path / "cap"
    rc, _, err = run(["import", str(src), "--out", str(cap), "--serial", "XS-7", "--model", "Xsens MTi-30"], capsys)
    assert rc == 0, err
    rc, o, err = run(["replay", str(cap), "--profiles", str(tmp_path / "p")], capsys)
    assert rc == 0, err
    text = (tmp_path / "p" / "XS-7" / "current.toml").read_text()
    prof = tomllib.loads(text)
    assert prof["device"]["model"] == "Xsens MTi-30"
    f = prof["fit"]
    assert f["bias_instability_source"].startswith("measured"), f["bias_instability_source"]
    bi = f["bias_instability_dps"]
    assert bi > 2 * adis.BIAS_STABILITY_DPS  # this IMU's own (about 0.03), not the ADIS16405's 0.007
    stat = np.array([float(x) for x in re.search(r"statistical only: ([-0-9., ]+) °/s", o).group(1).split(",")])
    assert np.allclose(prof["gyro"]["bias_sigma_dps"], np.hypot(stat, bi), rtol=2e-3, atol=2e-5)
    notes = " | ".join(f["notes"])
    assert f"in-run bias instability {bi:.4g} °/s (measured)" in notes
    # the accelerometer's systematic allowance of the references (5 poses: bias-only) is the wide
    # one, said so (the ADIS16405's is 2.5 mg), and no note names the ADIS16405
    assert "accelerometer systematic allowance 20.0 mg per axis at each rest (wide: imported IMU, no datasheet)" in notes
    assert "prior: wide" in notes and "imported IMU, no datasheet" in notes
    assert "ADIS16405" not in notes and "2.5 mg" not in notes, notes

    # no figure of the ADIS16405's datasheet anywhere in what the user reads about this unit
    sheet = [(adis.BIAS_STABILITY_DPS, "°/s"), (adis.ARW_DEG_PER_SQRT_HR, "°/√hr"), (adis.OUTPUT_NOISE_DPS_RMS, "°/s"),
             (adis.GYRO_AXIS_TO_AXIS_DEG, "°"), (adis.GYRO_TO_ACCEL_ALIGNMENT_DEG, "°"),
             (adis.BIAS_TEMPCO_DPS_PER_C, "°/s/°C")]

    def no_sheet(what: str, s: str) -> None:
        for v, unit in sheet:
            assert not re.search(rf"(?<![\d.]){re.escape(f'{v:g}')} {re.escape(unit)}(?![\w/])", s), (what, v, unit, s)

    no_sheet("profile", text)
    no_sheet("replay output", o)
    rc, o, err = run(["noise", str(cap), "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(o)
    assert rep["datasheet"] is None and rep["device"]["model"] == "Xsens MTi-30"
    assert all(rep["gyro"][a]["vs_datasheet"] is None for a in "xyz")
    rc, o, err = run(["noise", str(cap), "--kalibr", str(tmp_path / "imu.yaml")], capsys)
    assert rc == 0, err
    assert "imported recording" in o and "ADIS16405" not in (tmp_path / "imu.yaml").read_text()
    assert "Xsens MTi-30 serial XS-7" in (tmp_path / "imu.yaml").read_text()

    # the operator's own datasheet figure
    rc, o, err = run(["replay", str(cap), "--profiles", str(tmp_path / "p2"), "--bias-instability", "0.02"], capsys)
    assert rc == 0, err
    f2 = tomllib.loads((tmp_path / "p2" / "XS-7" / "current.toml").read_text())
    assert f2["fit"]["bias_instability_dps"] == 0.02 and f2["fit"]["bias_instability_source"] == "given (--bias-instability)"
    assert "in-run bias instability 0.02 °/s (given)" in o
    assert np.all(np.array(f2["gyro"]["bias_sigma_dps"]) >= 0.02)
    for bad in ("-1", "nan", "inf"):
        rc, _, err = run(["replay", str(cap), "--no-save", "--bias-instability", bad], capsys)
        assert rc == 2 and err.count("\n") == 1 and "--bias-instability" in err and ">= 0" in err, err


def test_adis16405_capture_keeps_its_datasheet_figure_and_says_so(tmp_path, capsys):
    """A native (ADIS16405) capture: the bias sigma's instability is the datasheet's, named as such."""
    import tomllib

    from benchtool.sources import simulated as sim

    ses = sim.simulate_session(12, tracks=3, warmup_s=0.0, static_s=10.0, attitude_s=1.0, final_s=2.0,
                               start_temp_c=34.0, nominal_rate_hz=102.4, serial="AD-1")
    sim.write_simulated(ses, tmp_path / "native", 12)
    rc, o, err = run(["replay", str(tmp_path / "native"), "--profiles", str(tmp_path / "p")], capsys)
    assert rc == 0, err
    f = tomllib.loads((tmp_path / "p" / "AD-1" / "current.toml").read_text())["fit"]
    assert f["bias_instability_dps"] == 0.007 and f["bias_instability_source"] == "ADIS16405 datasheet"
    assert "in-run bias instability 0.007 °/s (ADIS16405 datasheet)" in o
    assert not any("wide" in n or "imported" in n for n in f["notes"]), f["notes"]
    # its named priors stay its datasheet's (the gyro's axis-to-axis cross-coupling, 0.001)
    rc, o, err = run(["replay", str(tmp_path / "native"), "--no-save", "--prior", "datasheet"], capsys)
    assert rc == 0, err
    assert "prior: datasheet (scale ±0.02, cross ±0.001 1σ; the ADIS16405 gyro's axis-to-axis" in o, o


@pytest.mark.parametrize("prior", ["datasheet", "alignment"])
def test_a_named_prior_on_an_imported_recording_is_refused_at_the_start(tmp_path, capsys, prior):
    """``--prior datasheet`` and ``--prior alignment`` are a sensor model's datasheet figures; an
    imported recording (another IMU) has none: replay, report and the library's analyse refuse
    them in one line (exit 2) before the samples are read: the 50-sample recording here is too
    short for a calibration, and the refusal is still the prior's (before: the ADIS16405's
    figures were taken for this IMU)."""
    from benchtool import BenchtoolError
    from benchtool.replay import analyse

    cap = tmp_path / "cap"
    rc, _, err = run(["import", str(_ok_csv(tmp_path)), "--out", str(cap), "--serial", "X-1"], capsys)
    assert rc == 0, err
    said = f"--prior {prior}: this recording (imported IMU) has no datasheet figures; use --prior wide"
    for cmd in ("replay", "report"):
        rc, out, err = run([cmd, str(cap), "--prior", prior, "--profiles", str(tmp_path / "p")], capsys)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1 and lines[0].endswith(said), (cmd, rc, out, err)
    assert not (tmp_path / "p").exists() and not (cap / "report").exists()
    with pytest.raises(BenchtoolError, match=rf"^{re.escape(said)}$"):
        analyse(open_capture(cap).decoded.batch, prior=prior)


def test_device_facts_of_the_fit_come_from_the_sensor_model():
    """The accelerometer allowance and the g-sensitivity prior: the ADIS16405's own figures (the
    numbers its sessions always had), another model's its own, an imported IMU (no model) the wide
    ones, named as such."""
    from benchtool import sensors
    from benchtool.fit import common, threed
    from fake_sensor_model import SENSOR as FAKE

    adis = sensors.default()
    assert common.accel_allowance(adis) == (0.0025, 0.002, "ADIS16405 datasheet-sized")
    assert threed.prior_g_sigma_for(adis)[0] == threed.PRIOR_G_SIGMA == 0.5
    assert common.accel_allowance(None) == (0.02, 0.02, "wide: imported IMU, no datasheet")
    assert threed.prior_g_sigma_for(None) == (1.0, "wide: imported IMU, no datasheet")
    assert threed.prior_g_sigma_for(FAKE)[0] == 10 * FAKE.g_sensitivity_dps_per_g != 0.5
    assert "ADIS16405" not in threed.prior_note(0.1, 0.1, None)


@pytest.mark.parametrize("comp", ["", "gzip"])
def test_csv_read_in_chunks_is_the_same_table(tmp_path, monkeypatch, comp):
    """The text is parsed CSV_CHUNK_LINES lines at a time: rows, line numbers, the header, CRLF
    lines split across reads, comments, a Latin-1 byte after the first chunk and the line number of
    a bad cell are those of the whole file."""
    import gzip as gz

    from benchtool import BenchtoolError, importer

    rows = ["time_s,gx,gy,gz,ax,ay,az", "# a comment \xb0"] + [
        f"{k * 0.01:.2f},{k},{-k},{k * 2},0.1,0.2,{0.9 + k * 1e-3:.4f}" + ("" if k % 5 else "\r") for k in range(60)]
    rows.insert(30, "")
    text = "\n".join(rows) + "\n"
    raw = text.encode("latin-1")
    f = tmp_path / ("a.csv.gz" if comp else "a.csv")
    f.write_bytes(gz.compress(raw) if comp else raw)
    whole = importer.read_table(f)
    monkeypatch.setattr(importer, "CSV_CHUNK_LINES", 7)
    for bufsize in (1 << 22, 13):  # reads shorter than a line: partial lines carried over
        monkeypatch.setattr(importer, "_READ_BYTES", bufsize)
        tab = importer.read_table(f)
        assert tab.header == ["time_s", "gx", "gy", "gz", "ax", "ay", "az"]
        assert np.array_equal(tab.data, whole.data) and np.array_equal(tab.lines, whole.lines)
        assert tab.data.shape == (60, 7) and tab.lines[0] == 3 and tab.lines[-1] == 63
        assert tab.info["sha256"] == whole.info["sha256"] and tab.info.get("compression") == (comp or None)
    bad = tmp_path / "bad.csv"
    bad.write_text(text.replace("0.45,45,", "0.45,4x5,"), encoding="latin-1")
    with pytest.raises(BenchtoolError, match=r"line 49, column 2 \('gx'\): '4x5' is not a number"):
        importer.read_table(bad)
