"""benchtool device write-offsets: the profile's biases into the ADIS16405's offset registers over the
FX3 board (pyusb core on the emulating backend, whose part adds its offset registers to its outputs)
and over IIO (fake sysfs calibbias attributes), read back, a static capture confirms the residual,
and the new profile version carries the remainders and [device_offsets]."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from benchtool import BenchtoolError, device
from benchtool.profiles import correct_rates, history, load_profile, save_profile
from benchtool.sensors import adis16405 as adis
from benchtool.sources.simulated import SimulatedADIS16405
from fx3_emulator import EmulatedBoard, FX3Backend

SERIAL = "OFS-1"


def static_words(n: int, bias_dps, seed: int = 5, accel_bias_g=(0.0, 0.0, 0.0)):
    """A still unit: noise around a gyro bias (words as the part sends them)."""
    rng = np.random.default_rng(seed)
    g = np.rint((np.asarray(bias_dps) + rng.normal(0, 0.9, (n, 3))) / 0.05).astype(int)
    a = np.rint((np.array([0.0, 0.0, 1.0]) + np.asarray(accel_bias_g) + rng.normal(0, 0.003, (n, 3)))
                / adis.ACCEL_G_PER_LSB).astype(int)
    m = np.rint(np.tile([0.2, 0.0, 0.4], (n, 1)) / adis.MAG_GAUSS_PER_LSB).astype(int)
    return adis.encode_burst(g, a, m, np.full(n, 65), np.full(n, 2068))


def profile(pdir, bias, accel_bias=(0.004, -0.006, 0.0), hard=(0.021, -0.013, 0.0085)):
    p = {"device": {"model": "ADIS16405", "serial": SERIAL, "gyro_range_dps": 300},
         "conditions": {"temperature_c": 34.0},
         "gyro": {"bias_dps": list(bias), "bias_sigma_dps": [0.006] * 3, "scale": [0.002, -0.001, 0.003],
                  "scale_sigma": [1e-3] * 3, "cross": np.zeros((3, 3)).tolist(), "cross_sigma": np.zeros((3, 3)).tolist()},
         "accel": {"level": "bias", "bias_g": list(accel_bias)},
         "mag": {"hard_iron_gauss": list(hard), "soft_iron": np.eye(3).tolist()},
         "fit": {"method": "3d", "tracks_used": 3, "residual_before_deg": 1.0, "residual_after_deg": 0.1},
         "capture": {"sha256": "0" * 64}}
    save_profile(pdir, p)
    return load_profile(pdir, SERIAL)


def test_plan_counts_and_device_facts(tmp_path):
    p = profile(tmp_path, [0.1, -0.0731, 0.26])
    deltas, removed, _ = device.plan(p)
    assert deltas["XGYRO_OFF"] == -8 and deltas["YGYRO_OFF"] == 6 and deltas["ZGYRO_OFF"] == -21  # 0.0125 °/s counts
    assert deltas["XACCL_OFF"] == round(-0.004 / 0.00333) and deltas["XMAGN_HIF"] == -42  # 0.5 mgauss
    assert np.allclose(removed["gyro_bias_dps"], [0.1, -0.075, 0.2625])
    assert adis.to_register(-8, 13) == 0x1FF8 and adis.from_register(0x1FF8, 13) == -8
    with pytest.raises(ValueError):
        adis.to_register(4096, 13)
    imported = dict(p, device={"model": "imported", "serial": SERIAL})
    with pytest.raises(BenchtoolError, match="not an ADIS16405"):
        device.plan(imported)


def test_write_offsets_over_fx3(tmp_path):
    bias = np.array([0.61, -0.437, 0.29])
    n = 6000
    words = static_words(n, bias)
    board = EmulatedBoard(mode="application", words=words, apply_offsets=True)
    board.regs[0x1A] = adis.to_register(12, 13)  # an earlier write left XGYRO_OFF at +12 counts
    be = FX3Backend(board)
    # the profile was fitted with those 12 counts in place: its x bias is what remains
    measured = bias + np.array([12 * 0.0125, 0, 0])
    pdir = tmp_path / "profiles"
    profile(pdir, measured)
    r = device.write_offsets(pdir, SERIAL, "fx3", verify_s=2.0,
                             options={"backend": be, "clock": board.clock, "startup_s": 0, "stall_s": 0.5})
    regs = r["registers"]
    want = np.rint(-measured / 0.0125).astype(int)
    assert regs["XGYRO_OFF"]["before"] == 12 and regs["XGYRO_OFF"]["written"] == 12 + want[0]
    assert [regs[f"{a}GYRO_OFF"]["readback"] for a in "XYZ"] == [12 + want[0], want[1], want[2]]
    assert adis.from_register(board.regs[0x1C], 13) == want[1] and board.regs[0x26] != 0  # hard iron written
    assert {(a, v) for a, v in board.writes if a in (0x1A, 0x1B)}  # byte writes, low then high
    res = r["residual"]
    assert res["ok"] and res["samples"] >= 1000, res
    assert np.all(np.abs(np.array(res["mean_dps"])) < 0.06), res  # the bias is gone (noise 0.9 °/s per sample)
    p2 = load_profile(pdir, SERIAL)
    assert np.all(np.abs(np.array(p2["gyro"]["bias_dps"])) <= 0.0125 / 2 + 1e-12)  # the rounding remainder
    do = p2["device_offsets"]
    assert do["registers"]["XGYRO_OFF"] == 12 + want[0] and do["port"] == "fx3" and do["residual_ok"]
    assert np.allclose(do["gyro_bias_dps_in_device"], -want * 0.0125)  # the bias the registers remove
    assert len(history(pdir, SERIAL)) == 2  # the earlier version stays
    # not subtracted twice: what the part sends now (bias plus all its offset counts) corrected with the
    # new profile is near zero; with the old profile it would be off by the whole bias again
    after = static_words(4000, measured + want * 0.0125, seed=9)
    g = (((after[:, 1:4].astype(np.int64) & 0x3FFF) ^ 0x2000) - 0x2000) * 0.05
    assert np.all(np.abs(correct_rates(p2, g).mean(axis=0)) < 0.06)
    old = history(pdir, SERIAL)[0]["profile"]
    assert np.abs(correct_rates(old, g).mean(axis=0) + measured).max() < 0.06


def test_write_offsets_over_iio(tmp_path, monkeypatch):
    from test_iio import FakeIIO, REGS, patch_registers

    fake = FakeIIO(tmp_path / "iio", registers=dict(REGS))
    patch_registers(monkeypatch, fake)
    for a in "xyz":
        for kind in ("anglvel", "accel"):
            (fake.devdir / f"in_{kind}_{a}_calibbias").write_text("0\n")
    bias = np.array([-0.33, 0.12, 0.052])
    pdir = tmp_path / "profiles"
    profile(pdir, bias)
    n = 5000

    def kernel():
        """The driver's part: once the calibbias attributes are written and the buffer enabled, stream
        what the part sends (waited on, however long the command takes to get there; 60 s bounds a hang)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            vals = [int((fake.devdir / f"in_anglvel_{a}_calibbias").read_text() or 0) for a in "xyz"]
            if all(vals) and fake.attr("buffer/enable") == "1":  # (all three biases are non-zero counts)
                break
            time.sleep(0.01)
        offs = np.array(vals) * 0.0125
        words = static_words(n, bias + offs, seed=11)
        ts = (1_700_000_000_000_000_000 + np.arange(n) * 1_220_703).astype(np.int64)
        fake.feed(words, ts)

    th = threading.Thread(target=kernel, daemon=True)
    th.start()
    try:
        r = device.write_offsets(pdir, SERIAL, "iio:device0", verify_s=2.0, options=fake.options())
    finally:
        fake.close()
    th.join(60)
    assert [int((fake.devdir / f"in_anglvel_{a}_calibbias").read_text()) for a in "xyz"] == \
        [int(v) for v in np.rint(-bias / 0.0125)]
    assert "XMAGN_HIF" not in r["registers"] and any("IIO driver has no attribute" in x for x in r["notes"])
    assert r["residual"]["ok"], r["residual"]
    p2 = load_profile(pdir, SERIAL)
    assert p2["device_offsets"]["port"] == "iio:device0"
    assert p2["mag"]["hard_iron_gauss"] == pytest.approx([0.021, -0.013, 0.0085])  # not written: unchanged


def test_write_offsets_errors_are_one_line(tmp_path, capsys):
    from benchtool import cli

    profile(tmp_path, [0.1, 0.1, 0.1])
    rc = cli.main(["device", "write-offsets", SERIAL, "--port", "/dev/ttyACM0", "--profiles", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "needs register access" in err and err.count("\n") == 1
    rc = cli.main(["device", "write-offsets", "NOPE", "--port", "fx3", "--profiles", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "no profile for serial NOPE" in err


def test_residual_check_fails_when_the_bias_stays(tmp_path):
    """A part whose output does not change after the write (here: an emulator that ignores the
    registers, as a moved unit or a wrong model would look): the check says so."""
    bias = np.array([0.5, -0.3, 0.2])
    board = EmulatedBoard(mode="application", words=static_words(5000, bias), apply_offsets=False)
    pdir = tmp_path / "profiles"
    profile(pdir, bias)
    r = device.write_offsets(pdir, SERIAL, "fx3", verify_s=2.0,
                             options={"backend": FX3Backend(board), "clock": board.clock, "startup_s": 0})
    assert not r["residual"]["ok"] and not load_profile(pdir, SERIAL)["device_offsets"]["residual_ok"]
