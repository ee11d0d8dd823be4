"""The noise report as a Kalibr IMU noise block (YAML)."""

from __future__ import annotations

from .. import sensors
from .text import temp_range_text


def kalibr_yaml(rep: dict) -> str:
    """The Kalibr / VIO IMU noise block (flat YAML) with a comment header saying where it comes from."""
    k = rep["kalibr"]
    dev = rep.get("device") or {}
    lines = [
        "# IMU noise parameters for Kalibr and VIO estimators (continuous-time, SI units).",
        f"# Measured by benchtool noise from {rep.get('source') or '(capture)'}: {rep.get('static_part', '')},",
        f"# {rep['n_samples']} samples, {rep['duration_s']:.1f} s at {rep['rate_hz']:.3f} Hz, "
        f"mean temperature {temp_range_text(rep, mean=True, unit='degC')}; "
        f"{dev.get('model', sensors.DEFAULT_NAME)} serial {dev.get('serial') or '(unknown)'}.",
        "# Each value is the largest of the three axes (conservative).",
        "# *_noise_density: Allan deviation at tau = 1 s on the -1/2 slope line (white noise).",
        f"# gyroscope_random_walk: {k['gyroscope_random_walk_source']}.",
        f"# accelerometer_random_walk: {k['accelerometer_random_walk_source']}.",
        "# VIO users often inflate these (x2..x10) to cover unmodelled effects.",
        f"gyroscope_noise_density: {k['gyroscope_noise_density']:.6e}  # rad/s/sqrt(Hz)",
        f"gyroscope_random_walk: {k['gyroscope_random_walk']:.6e}  # rad/s^2/sqrt(Hz)",
        f"accelerometer_noise_density: {k['accelerometer_noise_density']:.6e}  # m/s^2/sqrt(Hz)",
        f"accelerometer_random_walk: {k['accelerometer_random_walk']:.6e}  # m/s^3/sqrt(Hz)",
        f"update_rate: {k['update_rate']:.4f}  # Hz",
        "rostopic: /imu0  # Kalibr needs it: set your IMU topic",
        "",
    ]
    return "\n".join(lines)
