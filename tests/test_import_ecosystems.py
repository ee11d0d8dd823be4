"""Imports of ROS bags (rosbags), PX4 ULog (pyulog) and ArduPilot DataFlash (pymavlink): files written
by the libraries themselves (or to the published format), read back by the real library, and the
replay of a simulated session written into each format against its native capture (within 0.2 sigma)."""

from __future__ import annotations

import json
import shutil
import tomllib

import numpy as np
import pytest

from benchtool import cli
from ecowriters import write_bag

SERIAL = "ECO-1"


def run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A simulated session at 102.4 Hz (not the default rate), its native capture and native profile."""
    from benchtool.protocol import decode_bytes
    from benchtool.sources import simulated as sim

    d = tmp_path_factory.mktemp("eco")
    ses = sim.simulate_session(32, tracks=4, warmup_s=0.0, static_s=10.0, attitude_s=1.0, track_s=15.0, final_s=2.0,
                               start_temp_c=34.0, nominal_rate_hz=102.4, serial=SERIAL)
    sim.write_simulated(ses, d / "native", 32)
    assert cli.main(["replay", str(d / "native"), "--profiles", str(d / "p_native"), "--prior", "wide"]) == 0
    prof = tomllib.loads((d / "p_native" / SERIAL / "current.toml").read_text())
    return {"dir": d, "batch": decode_bytes(ses.data).batch, "profile": prof}


def same_profile(a: dict, b: dict, k_sigma: float = 0.2) -> float:
    """Largest |difference| / sigma over the gyro's bias, scale and cross-coupling."""
    worst = 0.0
    for k, s in (("bias_dps", "bias_sigma_dps"), ("scale", "scale_sigma"), ("cross", "cross_sigma")):
        x, y, sg = (np.asarray(a["gyro"][k]), np.asarray(b["gyro"][k]), np.asarray(a["gyro"][s]))
        m = sg > 0
        worst = max(worst, float((np.abs(x - y)[m] / sg[m]).max()))
    assert worst <= k_sigma, f"profiles differ by {worst:.3f} sigma"
    return worst


def native_for(session, imported: dict) -> dict:
    """The native capture's profile replayed with the in-run bias instability the import measured
    (``replay --bias-instability``) and the accelerometer allowance it used (``--accel-allowance``): the
    imported recording is another IMU to benchtool, so its bias
    sigma carries its own measured figure, not the ADIS16405 datasheet's the native replay would use;
    given the same figure, the two fits are the same problem (apples to apples)."""
    f = imported["fit"]
    assert f["bias_instability_source"].startswith("measured"), f["bias_instability_source"]
    bi = float(f["bias_instability_dps"])
    # the references' accelerometer allowance likewise: the import's wide one (no datasheet)
    assert f["accel_allowance_source"] == "wide: imported IMU, no datasheet", f["accel_allowance_source"]
    ag = float(f["accel_allowance_g"])
    cache = session.setdefault("native_by_bi", {})
    if (bi, ag) not in cache:
        pdir = session["dir"] / f"p_native_bi_{len(cache)}"
        assert cli.main(["replay", str(session["dir"] / "native"), "--profiles", str(pdir), "--prior", "wide",
                         "--bias-instability", repr(bi), "--accel-allowance", repr(ag)]) == 0
        prof = tomllib.loads((pdir / SERIAL / "current.toml").read_text())
        assert prof["fit"]["bias_instability_dps"] == bi
        assert prof["fit"]["bias_instability_source"] == "given (--bias-instability)"
        assert prof["fit"]["accel_allowance_g"] == ag and prof["fit"]["accel_allowance_source"] == "given"
        cache[(bi, ag)] = prof
    return cache[(bi, ag)]


def replay_profile(session, cap, capsys, name):
    pdir = session["dir"] / f"p_{name}"
    rc, _, err = run(["replay", str(cap), "--profiles", str(pdir), "--prior", "wide"], capsys)
    assert rc == 0, err
    return tomllib.loads((pdir / SERIAL / "current.toml").read_text())


# --- ROS ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["ros1", "ros2", "mcap", "mcap-file"])
def test_rosbag_import_and_replay(session, capsys, kind):
    d, b = session["dir"], session["batch"]
    name = {"ros1": "s.bag", "ros2": "s_db3", "mcap": "s_mcap", "mcap-file": "f_mcap"}[kind]
    bag = write_bag(d / name, "mcap" if kind == "mcap-file" else kind, b.t_s, b.gyro_dps, b.accel_g, b.mag_gauss,
                    b.temp_c, mag_every=2)
    if kind == "mcap-file":  # a bare .mcap file, without the bag directory's metadata.yaml
        src = next(bag.glob("*.mcap"))
        bag = d / "bare.mcap"
        shutil.copy(src, bag)
    cap = d / f"cap_{kind}"
    rc, o, err = run(["import", str(bag), "--out", str(cap), "--serial", SERIAL, "--temp-topic", "/imu/temperature"],
                     capsys)
    assert rc == 0, err
    meta = json.loads((cap / "meta.json").read_text())
    assert meta["source_format"] == "rosbag" and meta["topic"] == "/imu/data" and meta["mag_topic"] == "/imu/mag"
    assert meta["temp_topic"] == "/imu/temperature" and meta["units"]["time"] == "header.stamp"
    assert meta["frame_id"] == "imu_link" and len(meta["sources"][0]["sha256"]) == 64
    z = np.load(cap / "samples.npz")
    assert np.allclose(z["t_s"], b.t_s - b.t_s[0], atol=2e-6)  # header stamps at 1.7e9 s carry ~0.2 µs
    assert np.allclose(z["gyro_dps"], b.gyro_dps, rtol=1e-12, atol=1e-12)
    assert np.allclose(z["accel_g"], b.accel_g, rtol=1e-12, atol=1e-12)
    # the magnetometer was published at half rate: interpolated, exact on its own samples
    assert np.allclose(z["mag_gauss"][::2], b.mag_gauss[::2], atol=1e-12)
    assert np.allclose(z["temp_c"][::10], b.temp_c[::10], atol=1e-9)  # published every 10th sample
    prof = replay_profile(session, cap, capsys, kind)
    same_profile(native_for(session, prof), prof)


def test_rosbag_topic_choice_and_errors(session, capsys, tmp_path):
    b = session["batch"][:400]
    bag = write_bag(tmp_path / "two.bag", "ros1", b.t_s, b.gyro_dps, b.accel_g, extra_imu_topics=("/imu/raw",))
    rc, _, err = run(["import", str(bag), "--out", str(tmp_path / "c1")], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert "2 sensor_msgs/Imu topics: /imu/data (400 messages), /imu/raw (400 messages); choose one with --topic" in err
    rc, _, err = run(["import", str(bag), "--out", str(tmp_path / "c2"), "--topic", "/imu/raw"], capsys)
    assert rc == 0, err
    assert json.loads((tmp_path / "c2" / "meta.json").read_text())["topic"] == "/imu/raw"
    rc, _, err = run(["import", str(bag), "--out", str(tmp_path / "c3"), "--topic", "/nope"], capsys)
    assert rc == 2 and "--topic /nope: no sensor_msgs/Imu topic of that name" in err and "/imu/raw" in err
    rc, _, err = run(["import", str(bag), "--out", str(tmp_path / "c4"), "--topic", "/imu/raw", "--temp-topic", "/t"],
                     capsys)
    assert rc == 2 and "--temp-topic /t" in err
    not_a_bag = tmp_path / "x.bag"
    not_a_bag.write_bytes(b"#ROSBAG V2.0\nnot really")
    rc, _, err = run(["import", str(not_a_bag), "--out", str(tmp_path / "c5")], capsys)
    assert rc == 2 and "x.bag" in err and err.count("\n") == 1 and "Traceback" not in err


# --- PX4 ULog ------------------------------------------------------------------------------------


def test_ulog_import_and_replay(session, capsys):
    """sensor_gyro/sensor_accel/sensor_mag of instance 1 (instance 0 is another IMU) in a ULog written
    to the spec and read by pyulog; the accelerometer's own clock (150 µs later) and the
    magnetometer's are interpolated onto the gyro's times."""
    from pyulog import ULog

    from ecowriters import px4_topics, write_ulog

    d, b = session["dir"], session["batch"]
    other = px4_topics(b.t_s[:50], b.gyro_dps[:50] * 0, b.accel_g[:50], instance=0, device_ids=(1, 2, 3))
    # the magnetometer at the gyro's rate: a slower one is interpolated (the ROS test checks that), which
    # changes the data the magnetometer self-calibration sees during the tracks, not the import
    mine = px4_topics(b.t_s, b.gyro_dps, b.accel_g, b.mag_gauss, b.temp_c, instance=1, mag_every=1)
    path = write_ulog(d / "flight.ulg", other[:2] + mine, info={"sys_name": "PX4", "ver_sw": "test"})
    log = ULog(str(path))  # the real library reads what the fixture wrote
    assert sorted((x.name, x.multi_id) for x in log.data_list)[:3] == [("sensor_accel", 0), ("sensor_accel", 1),
                                                                         ("sensor_gyro", 0)]
    rc, _, err = run(["import", str(path), "--out", str(d / "ulg_x")], capsys)
    assert rc == 2 and "2 gyro instances (sensor_gyro 0 (device id 1), 1 (device id 2490378))" in err
    assert "--instance N" in err and err.count("\n") == 1
    cap = d / "cap_ulog"
    rc, o, err = run(["import", str(path), "--out", str(cap), "--instance", "1", "--serial", SERIAL], capsys)
    assert rc == 0, err
    meta = json.loads((cap / "meta.json").read_text())
    assert meta["source_format"] == "ulog" and meta["instance"] == 1 and meta["raw"] is True
    assert meta["device_ids"] == {"gyro": 2490378, "accel": 2621450, "mag": 396825}
    assert meta["device_ids_decoded"]["gyro"]["bus_type"] == "SPI" and meta["topics"]["mag"] == "sensor_mag[1]"
    z = np.load(cap / "samples.npz")
    assert np.allclose(z["gyro_dps"], b.gyro_dps, rtol=1e-6, atol=1e-5)  # float32 in the log
    assert np.allclose(z["temp_c"], b.temp_c, atol=1e-4)
    prof = replay_profile(session, cap, capsys, "ulog")
    same_profile(native_for(session, prof), prof)
    # the export writes the log's device ids
    rc, _, err = run(["export", SERIAL, "--format", "px4", "--out", str(d / "u.params"), "--profiles",
                      str(session["dir"] / "p_ulog")], capsys)
    assert rc == 0, err
    text = (d / "u.params").read_text()
    assert "\tCAL_GYRO0_ID\t2490378\t6" in text and "\tCAL_ACC0_ID\t2621450\t6" in text


def test_ulog_without_raw_topics_takes_sensor_combined_with_a_note(session, capsys, tmp_path):
    from ecowriters import write_ulog

    b = session["batch"][:300]
    ts = (1_000_000 + np.rint(b.t_s * 1e6)).astype(np.uint64)
    w = b.gyro_dps * np.pi / 180
    a = b.accel_g * 9.80665
    fields = [("uint64_t", "timestamp")] + [("float", f"gyro_rad[{i}]") for i in range(3)] + \
        [("uint32_t", "gyro_integral_dt"), ("int32_t", "accelerometer_timestamp_relative")] + \
        [("float", f"accelerometer_m_s2[{i}]") for i in range(3)]
    data = {"timestamp": ts, "gyro_integral_dt": np.full(len(ts), 4000, np.uint32),
            "accelerometer_timestamp_relative": np.zeros(len(ts), np.int32)}
    for i in range(3):
        data[f"gyro_rad[{i}]"] = w[:, i]
        data[f"accelerometer_m_s2[{i}]"] = a[:, i]
    path = write_ulog(tmp_path / "default.ulg", [("sensor_combined", 0, fields, data)])
    rc, o, err = run(["import", str(path), "--out", str(tmp_path / "cap")], capsys)
    assert rc == 0, err
    assert "sensor_combined, which PX4 has already calibrated" in o
    z = np.load(tmp_path / "cap" / "samples.npz")
    assert np.allclose(z["accel_g"], b.accel_g, atol=1e-6)


# --- ArduPilot DataFlash -----------------------------------------------------------------------------


AP_PARAMS = {"AHRS_ORIENTATION": 0, "INS_GYROFFS_X": 0.0012, "INS_GYROFFS_Y": -0.0021, "INS_GYROFFS_Z": 0.0007,
             "INS_ACCOFFS_X": 0.05, "INS_ACCOFFS_Y": -0.11, "INS_ACCOFFS_Z": 0.21, "INS_ACCSCAL_X": 1.004,
             "INS_ACCSCAL_Y": 0.997, "INS_ACCSCAL_Z": 1.001, "COMPASS_OFS_X": 12.0, "COMPASS_OFS_Y": -40.0,
             "COMPASS_OFS_Z": 25.0, "INS_GYR_ID": 2752522, "INS_ACC_ID": 2752522, "COMPASS_DEV_ID": 97539}


def test_dataflash_import_and_replay(session, capsys):
    """IMU and MAG messages of a DataFlash log written to its published format (FMT-described), read by
    pymavlink: the vehicle's offsets and scales in the log's PARM messages are undone."""
    from pymavlink import DFReader

    from ecowriters import ardupilot_messages, write_dataflash

    d, b = session["dir"], session["batch"]
    msgs = ardupilot_messages(b.t_s, b.gyro_dps, b.accel_g, b.mag_gauss, b.temp_c, params=AP_PARAMS, mag_every=1)
    path = write_dataflash(d / "00000042.BIN", msgs)
    log = DFReader.DFReader_binary(str(path))
    first = log.recv_match(type="IMU")
    assert first.I == 0 and abs(first.GyrX - (b.gyro_dps[0, 0] * np.pi / 180 - 0.0012)) < 1e-6
    cap = d / "cap_df"
    rc, o, err = run(["import", str(path), "--out", str(cap), "--serial", SERIAL], capsys)  # format from the header
    assert rc == 0, err
    assert "calibration undone" in o
    meta = json.loads((cap / "meta.json").read_text())
    assert meta["source_format"] == "dataflash" and meta["instance"] == 0
    assert meta["undone"]["INS_GYROFFS"] == pytest.approx([0.0012, -0.0021, 0.0007], rel=1e-6)  # float32 PARM
    assert meta["device_ids"] == {"gyro": 2752522, "accel": 2752522, "mag": 97539}
    z = np.load(cap / "samples.npz")
    assert np.allclose(z["gyro_dps"], b.gyro_dps, atol=2e-5)
    assert np.allclose(z["accel_g"], b.accel_g, atol=1e-6)
    assert np.allclose(z["mag_gauss"], b.mag_gauss, atol=6e-3)  # mGauss integers, 100 µs later
    assert np.allclose(z["temp_c"], b.temp_c, atol=1e-4)
    prof = replay_profile(session, cap, capsys, "dataflash")
    same_profile(native_for(session, prof), prof)


def test_dataflash_instances_listed(session, capsys, tmp_path):
    from ecowriters import ardupilot_messages, write_dataflash

    b = session["batch"][:200]
    msgs = ardupilot_messages(b.t_s, b.gyro_dps, b.accel_g, instance=0) + \
        ardupilot_messages(b.t_s, b.gyro_dps, b.accel_g, instance=1)
    msgs.sort(key=lambda m: m[1][0])
    path = write_dataflash(tmp_path / "two.bin", msgs)
    rc, _, err = run(["import", str(path), "--out", str(tmp_path / "c")], capsys)
    assert rc == 2 and "2 IMU instances (0 (200 samples), 1 (200 samples)); choose one with --instance N" in err
    rc, o, err = run(["import", str(path), "--out", str(tmp_path / "c"), "--instance", "1"], capsys)
    assert rc == 0 and "holds no INS_GYROFFS" in o, err
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\xa3\x95\x80" + b"\x00" * 40)
    rc, _, err = run(["import", str(bad), "--out", str(tmp_path / "c2")], capsys)
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
