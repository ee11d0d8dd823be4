"""The sensor description: one SensorModel per model, a registry, and a second (fake) model run
through the decode -> replay path with no edit outside its own file (tests/fake_sensor_model.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchtool import protocol, sensors
from benchtool.sensors import adis16405 as adis
from benchtool.sensors.model import DeviceInfo

import fake_sensor_model

FAKE = fake_sensor_model.SENSOR


@pytest.fixture
def fake():
    sensors.register(FAKE)
    try:
        yield FAKE
    finally:
        sensors.unregister(FAKE.name)


def test_registry_knows_the_adis16405_by_name_and_product_id():
    assert sensors.get("ADIS16405") is adis.SENSOR is sensors.default()
    assert sensors.get("adis16405") is adis.SENSOR
    assert sensors.by_product_id(adis.PROD_ID) is adis.SENSOR
    assert sensors.by_product_id(adis.PROD_ID_DATASHEET_TYPO) is adis.SENSOR
    # a PROD_ID no model claims: the default model, whose policy then refuses it
    assert sensors.by_product_id(0x1234) is adis.SENSOR
    with pytest.raises(KeyError):
        sensors.get("ADIS16xxx-FAKE")
    with pytest.raises(ValueError):
        sensors.unregister("ADIS16405")


def test_the_adis16405_description_holds_its_module_facts():
    s = adis.SENSOR
    assert s.gyro_dps_per_lsb == adis.GYRO_DPS_PER_LSB and s.accel_g_per_lsb == adis.ACCEL_G_PER_LSB
    assert s.temp_c_per_lsb == adis.TEMP_C_PER_LSB and s.bias_stability_dps == adis.BIAS_STABILITY_DPS
    assert s.gyro_to_accel_alignment_deg == adis.GYRO_TO_ACCEL_ALIGNMENT_DEG
    assert s.prior_cross_sigma_alignment == pytest.approx(math.radians(1.0) / math.sqrt(3.0))
    assert math.isclose(s.nominal_rate_hz(0x0001), 819.2, rel_tol=1e-4)
    assert adis.DEFAULT_INFO.sensor is s


def test_registering_a_second_model(fake):
    assert sensors.get(fake.name) is fake
    assert sensors.by_product_id(fake.product_id) is fake
    info = DeviceInfo(fake.product_id, 0x0001, fake.sens_avg_for_range(450), 0x0006, "fw", "F-1")
    assert info.sensor is fake and info.prod_id_ok
    assert info.gyro_range_dps == 450 and info.gyro_dps_per_lsb == 0.075
    assert info.nominal_rate_hz == pytest.approx(1000.0)
    assert info.to_dict()["model"] == fake.name
    assert fake.identity_findings(fake.product_id, info.sens_avg) == []
    assert sensors.identify(fake.product_id, info.sens_avg) == []
    # a range code the fake has not (the ADIS16405's ±300 °/s code): refused, even forced
    with pytest.raises(Exception, match="not a gyro range code"):
        sensors.identify(fake.product_id, 0x0402, force=True)
    with pytest.raises(ValueError, match="already"):
        sensors.register(type(fake)(**{**fake.__dict__, "name": "OTHER", "product_id_aliases": {}}))


def test_a_second_models_wire_bytes_decode_with_its_layout_and_scales(fake):
    rng = np.random.default_rng(3)
    n = 500
    g, a, m = rng.integers(-6000, 6000, (n, 3)), rng.integers(-400, 400, (n, 3)), rng.integers(-900, 900, (n, 3))
    temp, sup = rng.integers(0, 200, n), np.full(n, 2500)
    words = fake.encode_burst(g, a, m, temp, sup)
    info = DeviceInfo(fake.product_id, 0x0001, fake.sens_avg_for_range(225), 0x0006, "fw", "F-2")
    data = protocol.encode_info(info) + protocol.encode_samples(np.arange(n), np.arange(n) * 1000, words)
    d = protocol.decode_bytes(data)
    b = d.batch
    assert d.info == info and b.sensor is fake
    np.testing.assert_array_equal(b.gyro_lsb, g)
    np.testing.assert_allclose(b.gyro_dps, g * 0.0375)
    np.testing.assert_allclose(b.accel_g, a * 0.0025)
    np.testing.assert_allclose(b.mag_gauss, m * 0.0004)
    np.testing.assert_allclose(b.temp_c, 20.0 + temp * 0.07)
    np.testing.assert_allclose(b.supply_v, 2500 * 0.002)
    assert not b.stale.any() and not b.alarm.any()
    # the same words read as the ADIS16405's would be other channels: the layouts differ
    assert not np.array_equal(adis.SENSOR.gyro_lsb(words), g)
    # the stream decoder picks the same model
    dec = protocol.Decoder()
    out = dec.feed(data[:1000]).batch
    assert out.sensor is fake and out.gyro_dps_per_lsb == 0.0375


def test_a_second_model_through_simulate_decode_replay_to_a_profile(fake, tmp_path):
    from benchtool.replay import replay_capture
    from benchtool.sources.simulated import simulate_session
    from benchtool.sources.simulated.files import write_simulated

    ses = simulate_session(5, model=fake, range_dps=450, serial="FAKE-00005")
    assert ses.info.sensor is fake and ses.truth.to_dict()["model"] == fake.name
    write_simulated(ses, tmp_path / "cap", 5)
    out = replay_capture(tmp_path / "cap", profiles_dir=tmp_path / "profiles")
    prof, fit = out.profile, out.analysis.fit
    # the device facts are the fake model's, from its INFO frame and its description
    assert prof["device"]["model"] == fake.name
    assert prof["device"]["prod_id"] == fake.product_id and prof["device"]["gyro_range_dps"] == 450
    assert out.analysis.data.sensor is fake
    assert prof["fit"]["bias_instability_dps"] == fake.bias_stability_dps
    assert prof["fit"]["bias_instability_source"] == f"{fake.name} datasheet"
    assert prof["fit"]["prior"] == "alignment"
    notes = "\n".join(prof["fit"]["notes"])
    assert f"the {fake.name}'s: scale 1.5 %" in notes and "ADIS16405" not in notes
    assert f"cross ±{fake.prior_cross_sigma_alignment:.3g}" in notes
    # 1 kHz: the fake's sample clock (the ADIS16405's default is 819.2 Hz)
    assert out.analysis.data.sample_rate_hz == pytest.approx(1000.0, rel=1e-3)
    # its scales decoded right: the fit finds the simulated unit's errors
    truth = ses.truth.errors
    assert fit.tracks_used == 3
    z_bias = (fit.bias_dps - truth.gyro_bias_dps) / fit.bias_sigma_dps
    z_scale = (fit.scale - truth.gyro_scale) / fit.scale_sigma
    assert np.all(np.abs(z_bias) < 3.5) and np.all(np.abs(z_scale) < 3.5), (z_bias, z_scale)
    assert fit.residual_after_deg < fit.residual_before_deg / 3
    assert abs(fit.temperature_c - 34.0) < 0.5


def test_a_guided_session_on_a_second_model_uses_its_facts(fake, tmp_path):
    """The engine takes its model from the INFO frame: the warm-up's judging window and band
    hysteresis use the fake's TEMP_OUT step (0.07 °C, not the ADIS16405's 0.14 °C), and an empty
    read of the session's store has the fake's burst length."""
    from benchtool.capture import CaptureWriter
    from benchtool.procedure import Engine, SimFeed, SimulatedHand, load_procedure
    from benchtool.procedure.definition import default_procedure_path
    from benchtool.sources.simulated import SimulatedADIS16405

    proc = load_procedure(default_procedure_path())
    sen = SimulatedADIS16405(5, model=fake, range_dps=450, serial="FAKE-00005")
    cw = CaptureWriter(tmp_path / "cap")
    eng = Engine(proc, cw, profiles_dir=tmp_path / "profiles", hand=SimulatedHand(sen), auto=True,
                 emit_interval_s=0.0)
    assert eng.sensor_model is sensors.get(None)  # before any INFO frame: the default model
    SimFeed(sen, cw).run(eng, until=lambda e: e.step("connect").status in ("done", "failed"), max_s=30)
    try:
        assert eng.step("connect").status == "done"
        assert eng.sensor_model is fake
        w = proc.warmup
        lim = w.limits["slope_c_per_min"]
        hi = min(abs(x) for x in (lim.low, lim.high) if x is not None)
        expect = max(w.stability_window_s, 1.5 * fake.temp_c_per_lsb / (hi / 60.0))
        assert fake.temp_c_per_lsb != adis.TEMP_C_PER_LSB
        assert eng.step("warmup").judging_window_s() == pytest.approx(expect)
        assert eng.batch(0, 0).words.shape[1] == fake.n_words
    finally:
        eng.handle_command("abort")
        cw.close()
