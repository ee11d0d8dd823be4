import os
import sys
from pathlib import Path

# One BLAS thread per test process, set before numpy is first imported (no plugin imports it
# earlier). OpenBLAS starts a thread per core by default; on the fits' small matrices (the thermal
# fit's 120 x 120 block covariances) with two xdist workers on two cores, the threads contend and
# spin: measured, the suite's CPU time with them was much larger (see the commit message). A
# caller's own setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).parent))


# --- xdist balance -------------------------------------------------------------------------------
# The longest tests (seconds, measured on a loaded 2-core host; a scheduling hint only: a stale or
# missing entry costs balance, never a result). They run first, the short ones fill in after them,
# so the two workers finish together instead of one running the last long sessions alone (with
# `--maxschedchunk 1` in pyproject.toml: each worker is handed one test at a time in this order).
LONG_S = {
    "tests/test_session_auto.py::test_replay_of_a_variant_units_bare_dump_gives_the_sessions_profile[worst-case-3]": 12,
    "tests/test_session_auto.py::test_replay_of_a_variant_units_bare_dump_gives_the_sessions_profile[warmup-2]": 5,
    "tests/test_tui.py::test_whole_session_with_a_rejected_track_redone": 18,
    "tests/test_session_auto.py::test_replay_of_the_bare_dump_gives_the_sessions_profile[0]": 7,
    "tests/test_session_long_static.py::test_long_static_holds_bounded_memory_and_computes_the_same": 5,
    "tests/test_procedure.py::test_unplugged_mid_step_clear_message_capture_kept_and_redone": 16,
    "tests/test_session_auto.py::test_replay_of_the_bare_dump_gives_the_sessions_profile[5]": 4,
    "tests/test_tui.py::test_pilot_small_defects_of_the_first_trial": 13,
    "tests/test_session_auto.py::test_auto_session_on_the_simulator_is_the_same_every_run": 13,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[rates]": 13,
    "tests/test_session_auto.py::test_replay_of_a_variant_units_bare_dump_gives_the_sessions_profile[rates-2]": 3,
    "tests/test_session_long_static.py::test_session_with_a_long_static_fits_as_replay_does": 5,
    "tests/test_session_auto.py::test_auto_session_profile_within_3_sigma_of_truth": 11,
    "tests/test_thermal_scale.py::test_cli_thermal_stores_the_tempco_and_apply_uses_it": 11,
    "tests/test_session_auto.py::test_replay_of_the_bare_dump_gives_the_sessions_profile[2]": 4,
    "tests/test_thermal_scale.py::test_fitted_tempco_against_the_truth[1]": 10,
    "tests/test_protocol.py::test_vector_incremental_any_chunking[1]": 10,
    "tests/test_session_auto.py::test_replay_of_a_variant_units_bare_dump_gives_the_sessions_profile[misaligned-1]": 6,
    "tests/test_session_long_static.py::test_the_store_returns_the_samples_as_decoded": 6,
    "tests/test_session_auto.py::test_auto_session_redoes_a_rejected_track": 9,
    "tests/test_procedure.py::test_pty_session_auto_with_a_rejected_track": 9,
    "tests/test_session_auto.py::test_replay_of_a_variant_units_bare_dump_gives_the_sessions_profile[rates-4]": 4,
    "tests/test_tui.py::test_screens_at_80x24_are_deterministic[warmup-expect0]": 9,
    "tests/test_faults.py::test_kills_of_writing_commands[session]": 8,
    "tests/test_thermal_scale.py::test_fitted_tempco_against_the_truth[2]": 8,
    "tests/test_procedure.py::test_motion_during_static_restarts_it": 7,
    "tests/test_faults.py::test_random_events_and_meta_never_crash": 7,
    "tests/test_faults.py::test_full_disk_session_cli": 7,
    "tests/test_tui.py::test_track_back_to_an_earlier_pose_says_so_in_one_line": 6,
    "tests/test_procedure.py::test_advice_after_each_track": 6,
    "tests/test_import.py::test_recording_without_temperature_goes_through_every_command": 6,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[paper]": 6,
    "tests/test_procedure.py::test_slow_warmup_shows_warming_then_passes": 6,
    "tests/test_procedure.py::test_sync_session_passes_and_records_steps": 6,
    "tests/test_faults.py::test_invalid_profile[report-not": 6,
    "tests/test_many_pose.py::test_gyro_parameters_within_three_sigma[magnetometer]": 6,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[long-tracks]": 6,
    "tests/test_stream.py::test_report_of_a_long_capture_streams_its_static_step_and_session": 6,
    "tests/test_tui.py::test_pilot_magnetic_disturbance_shown_at_the_attitude_and_in_a_track": 5,
    "tests/test_procedure.py::test_stalled_heater_goes_on_with_a_warning_saying_how_far_off": 5,
    "tests/test_procedure.py::test_heater_far_off_target_does_not_go_on": 5,
    "tests/test_faults.py::test_writes_on_full_fs[report]": 5,
    "tests/test_procedure.py::test_event_samples_are_sample_time_whatever_the_batch_size": 5,
    "tests/test_session_auto.py::test_failed_fit_gives_exit_1_and_no_profile": 5,
    "tests/test_report.py::test_saturating_track_rejected_with_fit": 5,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[short-rests]": 5,
    "tests/test_protocol.py::test_vector_incremental_any_chunking[2]": 5,
    "tests/test_faults.py::test_bad_meta[report-wrong": 4,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[hard-iron]": 4,
    "tests/test_end_to_end.py::test_pty_stream_record_replay": 4,
    "tests/test_faults.py::test_bad_event_lines[report-step": 4,
    "tests/test_tui.py::test_unplugged_cable_shows_a_message_and_reconnects": 4,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[many-tracks]": 4,
    "tests/test_faults.py::test_kills_during_profile_saves": 4,
    "tests/test_faults.py::test_out_targets[report": 4,
    "tests/test_variants.py::test_variant_bare_dumps_replay_to_honest_profiles[stalled-heater]": 4,
    "tests/test_faults.py::test_full_disk_session_stops_within_a_second": 4,
}


def pytest_collection_modifyitems(session, config, items):
    """Longest first (stable: the rest keep their order); the same order on every worker."""
    items.sort(key=lambda it: -LONG_S.get(it.nodeid, 0))
