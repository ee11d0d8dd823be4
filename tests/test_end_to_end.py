"""End to end over a real pseudo-terminal: the simulated ADIS16405 streams like a bridge on a serial
port, the serial source records a session (raw bytes and step events), and replay fits it."""

from __future__ import annotations

import time

import numpy as np

from benchtool.capture import CaptureWriter, open_capture
from benchtool.replay import replay_capture
from benchtool.sources.serial_source import SerialSource
from benchtool.sources.simulated import PtySimulator, SimulatedADIS16405, queue_plan, session_plan


HANG_S = 120.0


def test_pty_stream_record_replay(tmp_path):
    sensor = SimulatedADIS16405(5, ambient_c=34.0, start_temp_c=34.0)
    plan = session_plan(3, warmup_s=1.0, static_s=20.0, attitude_s=2.0, final_s=2.0)
    steps = queue_plan(sensor, plan)
    end_s = sensor.queue_end_s
    cap_dir = tmp_path / "session"
    cw = CaptureWriter(cap_dir, metadata={"procedure": "end-to-end test", "source": "pty"})
    updates = []
    # a bridge with 5 s of transmit buffer (at 20x, as SimBench's time-compressed bridges): the chain
    # under test is record -> replay, and a host stalled by a loaded machine must not turn into
    # dropped frames here (drops are tested in test_simulated and the dropouts variant)
    with PtySimulator(sensor, speed=20.0, duration_s=end_s, tx_buffer_s=5.0) as sim:
        src = SerialSource(sim.port, capture_writer=cw, on_batch=updates.append)
        src.start()
        sim.start()
        # waited on the stream's end and then on the reader having every frame sent (the bounds only
        # catch a hang: a loaded machine takes longer, it does not lose frames)
        assert sim.wait(timeout=HANG_S), "the simulated stream did not finish"
        deadline = time.monotonic() + HANG_S
        while src.stats().frames < sim.samples_sent and time.monotonic() < deadline:
            time.sleep(0.05)
        src.stop()
    st = src.stats()
    assert st.frames == sim.samples_sent and st.dropped == 0 and st.crc_errors == 0
    # the host's sample index = the sensor's sample index less the first one it saw
    first_seq = int(next(u.batch.seq[0] for u in updates if len(u.batch)))
    for s in steps:
        cw.event("step_start", step=s["step"], kind=s["kind"], sample=s["start"] - first_seq)
        cw.event("step_end", step=s["step"], kind=s["kind"], sample=s["end"] - first_seq, outcome="pass")
    cw.end("pass")
    # batches were coalesced, not one message per sample
    assert len(updates) < st.frames / 20

    cap = open_capture(cap_dir)
    assert cap.decoded.stats.frames == st.frames
    out = replay_capture(cap_dir, profiles_dir=tmp_path / "profiles")
    fit = out.analysis.fit
    assert fit.tracks_used == 3
    truth = sensor.errors
    z_bias = (fit.bias_dps - truth.gyro_bias_dps) / fit.bias_sigma_dps
    z_scale = (fit.scale - truth.gyro_scale) / fit.scale_sigma
    assert np.all(np.abs(z_bias) < 3) and np.all(np.abs(z_scale) < 3), (z_bias, z_scale)
    assert out.profile_path.exists()
    assert fit.residual_after_deg < fit.residual_before_deg / 3
