"""The ``benchtool`` command line: one subcommand per job, each with --help.

Every handler returns an exit code. A :class:`benchtool.BenchtoolError` (or a file that cannot be
read) becomes one clear line on stderr and exit status 2; nothing already captured is touched.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from . import BenchtoolError, __version__

# name -> (module, function, help)
COMMANDS = {
    "demo": ("benchtool.demo", "run", "simulate a paper-style session, replay it and fit it (the quickstart demo)"),
    "simulate": ("benchtool.sources.simulated.files", "cli_simulate", "write a simulated ADIS16405 session and its truth"),
    "stream": ("benchtool.sources.simulated.pty", "cli_stream", "stream the simulated ADIS16405 live on a pseudo-terminal"),
    "record": ("benchtool.sources.serial_source", "cli_record", "record a session from a serial bridge into a capture directory"),
    "inspect": ("benchtool.summary", "cli_inspect", "print what is in a capture (session directory or bare dump)"),
    "replay": ("benchtool.replay", "cli_replay", "fit a recorded session and write the unit's calibration profile"),
    "profile": ("benchtool.profiles", "cli_profile", "list calibration profiles or show one"),
    "apply": ("benchtool.apply", "cli_apply", "write calibrated rates of a capture to CSV using a profile"),
    "session": ("benchtool.session", "cli_session", "the guided calibration session (terminal UI, or --auto headless)"),
    "devices": ("benchtool.sources.discovery", "cli_devices", "list serial bridges, FX3 boards and IIO devices, with the argument to pass to session"),
    "report": ("benchtool.report.api", "cli_report", "write the calibration report (HTML with the paper's figures, plus PNGs)"),
    "import": ("benchtool.importer", "cli_import", "import another tool's or IMU's recording (CSV/text, imu_tk, ROS bag/MCAP, PX4 ULog, ArduPilot DataFlash) as a capture"),
    "noise": ("benchtool.noise.cli", "cli_noise", "Allan deviation and noise figures of a static capture, against the datasheet"),
    "device": ("benchtool.device", "cli_device", "the sensor itself: write-offsets puts a profile's biases into the ADIS16405's offset registers"),
    "export": ("benchtool.export", "cli_export", "write a unit's profile for Kalibr, PX4, ArduPilot, imucal, imu_tk, ROS or MATLAB"),
    "thermal": ("benchtool.thermal", "cli_thermal", "fit the unit's bias(T) model from a capture's still parts and add it to its profile"),
}


def _add_common_profiles(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profiles", default="profiles", metavar="DIR",
                   help="directory of calibration profiles (default: ./profiles)")


def _add_fit_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--g-sensitivity", action="store_true",
                   help="also fit the gyro's g-sensitivity (only where the data excite it: rests in >= 6 orientations or >= 4 g)")
    p.add_argument("--prior", choices=["auto", "alignment", "datasheet", "wide", "none"], default="auto",
                   help="prior on scale and cross-coupling (default auto: alignment for the ADIS16405, wide for imported data; "
                        "alignment: scale 2 %%, cross 0.0101 from both triads' axis-to-frame alignment, what the fit estimates; "
                        "datasheet: cross 0.001, the gyro's axis-to-axis figure only, the narrow prior of earlier profiles; "
                        "both are the sensor model's figures: refused for imported data, which has none)")
    p.add_argument("--bias-instability", type=float, default=None, metavar="DPS",
                   help="the gyro's in-run bias instability in °/s, added to the bias sigma (default: the ADIS16405 "
                        "datasheet's 0.007 for its captures; an imported IMU's own, measured from its static capture; "
                        "give your IMU's datasheet figure here). Recorded in the profile")
    p.add_argument("--accel-allowance", type=float, default=None, metavar="G",
                   help="the accelerometer's systematic error at a rest after its bias, g per axis, in the references' "
                        "sigma (default: the sensor model's, 0.0025 for the ADIS16405; wide, 0.02, for an imported IMU; "
                        "its own once the rests' poses calibrate it). Recorded in the profile")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command-line parser; with ``command`` (the subcommand about to be parsed) the export and
    thermal subcommands' own arguments are set up only when needed (their modules load the fit
    stack: 0.15-0.2 s of every other command's start-up)."""
    ap = argparse.ArgumentParser(prog="benchtool", description="Bench calibration of MEMS gyroscopes without a rate table.")
    ap.add_argument("--version", action="version", version=f"benchtool {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    ps = {name: sub.add_parser(name, help=h, description=h) for name, (_, _, h) in COMMANDS.items()}

    p = ps["demo"]
    p.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="where the demo writes its capture and profile (default out/demo)")

    p = ps["simulate"]
    p.add_argument("out", metavar="OUT", help="output: a session directory, or a bare byte dump if it ends in .bin")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--tracks", type=int, default=None, help="number of hand-moved tracks (default the variant's: paper 3, "
                                                               "most the default procedure's count)")
    p.add_argument("--serial", default=None, help="unit serial the simulated bridge reports (default from the seed)")
    p.add_argument("--variant", default="paper", metavar="NAME",
                   help="session shape (default paper): paper, warmup, stalled-heater, short-rests, long-tracks, "
                        "few-tracks, many-tracks, rates, hard-iron, misaligned, dropouts, worst-case")

    p = ps["stream"]
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--speed", type=float, default=1.0, help="time compression factor (default 1 = real time)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds of simulated time")
    p.add_argument("--tracks", type=int, default=3, help="number of hand-moved tracks in the schedule (default 3)")
    p.add_argument("--serial", default=None, help="unit serial the simulated bridge reports (default from the seed)")

    p = ps["record"]
    p.add_argument("port", metavar="DEVICE", help="serial port of the bridge, e.g. /dev/ttyACM0")
    p.add_argument("out", metavar="DIR", help="capture directory to create")
    p.add_argument("--baud", type=int, default=921600, help="baud rate (default 921600; ignored by USB CDC bridges)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl+C)")
    p.add_argument("--serial", default=None, help="unit serial, if the bridge does not report one")

    p = ps["inspect"]
    p.add_argument("capture", metavar="CAPTURE", help="session directory or bare byte dump")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")

    p = ps["replay"]
    p.add_argument("capture", metavar="CAPTURE", help="session directory or bare byte dump")
    p.add_argument("--serial", default=None, help="unit serial (default: the one in the INFO frames)")
    p.add_argument("--method", choices=["3d", "paper"], default="3d", help="fit method (default 3d)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--no-save", action="store_true", help="fit and print, but write no profile")
    _add_fit_options(p)
    _add_common_profiles(p)

    p = ps["profile"]
    psub = p.add_subparsers(dest="action", metavar="ACTION")
    psub.required = True
    pl = psub.add_parser("list", help="list serial numbers with a current profile")
    _add_common_profiles(pl)
    pshow = psub.add_parser("show", help="show the current profile of a serial number")
    pshow.add_argument("serial", metavar="SERIAL")
    pshow.add_argument("--history", action="store_true", help="also list earlier profiles")
    _add_common_profiles(pshow)

    p = ps["apply"]
    p.add_argument("capture", metavar="CAPTURE", help="session directory or bare byte dump")
    p.add_argument("--profile", required=True, metavar="SERIAL", help="serial number whose current profile to apply")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="CSV file to write")
    _add_common_profiles(p)

    p = ps["session"]
    src = p.add_mutually_exclusive_group()
    src.add_argument("--port", metavar="DEVICE", default=None,
                     help="the sensor: a serial port (e.g. /dev/ttyACM0), fx3[:BOARD_SERIAL] or iio:deviceN")
    src.add_argument("--simulate", action="store_true", help="use the built-in simulated ADIS16405 on a pseudo-terminal")
    p.add_argument("--baud", type=int, default=921600, help="serial baud rate (default 921600)")
    p.add_argument("--fx3-firmware", metavar="IMG", default=None,
                   help="ADI's FX3 application image, loaded when the board is in its bootloader (or $BENCHTOOL_FX3_FIRMWARE)")
    p.add_argument("--source-option", action="append", metavar="KEY=VALUE", default=None,
                   help="an option for the source, repeatable (e.g. IIO: trigger=hrtimer0, range_dps=300)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    p.add_argument("--speed", type=float, default=1.0, help="run the simulator and the procedure's clocks X times faster (tests)")
    p.add_argument("--procedure", metavar="FILE", default=None,
                   help="procedure definition (default procedures/adis16405-simulated-identification.toml)")
    p.add_argument("--serial", default=None, help="unit serial, if the bridge does not report one")
    p.add_argument("--run", metavar="NAME", default=None,
                   help="one of the procedure's [noise.runs] (adis16405-noise.toml: 1h, 3h, overnight): its static duration")
    p.add_argument("--auto", action="store_true", help="run headless with no operator (the simulated hand moves on its own)")
    p.add_argument("--captures", metavar="DIR", default="captures", help="where session captures go (default ./captures)")
    _add_common_profiles(p)

    p = ps["devices"]
    p.add_argument("--json", action="store_true", help="print JSON")

    p = ps["report"]
    p.add_argument("capture", metavar="CAPTURE|SESSION", help="session directory or bare byte dump")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (default: CAPTURE/report or CAPTURE.report/)")
    p.add_argument("--method", choices=["3d", "paper"], default="3d", help="fit method (default 3d)")
    _add_fit_options(p)
    _add_common_profiles(p)

    p = ps["import"]
    p.add_argument("inputs", nargs="+", metavar="FILE",
                   help="recording file(s): one CSV/text file, or imu_tk's ACC and GYRO files (names with acc/gyr are recognised in either order)")
    p.add_argument("--out", required=True, metavar="DIR", help="capture directory to create")
    p.add_argument("--format", choices=["csv", "imu_tk", "rosbag", "ulog", "dataflash"], default=None,
                   help="input format (default: from the file name, else csv; rosbag: ROS 1 .bag, ROS 2 bag directory or .mcap; ulog: PX4; dataflash: ArduPilot .bin)")
    p.add_argument("--topic", default=None, help="rosbag: the sensor_msgs/Imu topic (needed when the bag has several)")
    p.add_argument("--mag-topic", default=None, help="rosbag: the sensor_msgs/MagneticField topic (default: the only one)")
    p.add_argument("--temp-topic", default=None, help="rosbag: a sensor_msgs/Temperature topic to read")
    p.add_argument("--instance", type=int, default=None, help="ulog/dataflash: the sensor instance (needed when the log has several)")
    p.add_argument("--columns", metavar="MAP", default=None,
                   help="column mapping, e.g. 't=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6[,mx=7,my=8,mz=9][,temp=10]' (names or 0-based indices)")
    p.add_argument("--time-unit", choices=["s", "ms", "us", "ns"], default=None, help="unit of the time column (default s, or from the header)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="fixed sample rate when there is no time column")
    p.add_argument("--gyro-unit", default=None, help="gyro unit: dps, rps (rad/s) or counts (default dps, or from the header; imu_tk: counts)")
    p.add_argument("--accel-unit", default=None, help="accel unit: g, mps2 (m/s²) or counts (default g, or from the header; imu_tk: counts)")
    p.add_argument("--mag-unit", default=None, help="magnetometer unit: gauss, ut (µT) or counts (default gauss, or from the header)")
    p.add_argument("--gyro-scale", type=float, default=None, help="counts -> °/s scale (with --gyro-unit counts)")
    p.add_argument("--accel-scale", type=float, default=None, help="counts -> g scale (with --accel-unit counts)")
    p.add_argument("--mag-scale", type=float, default=None, help="counts -> gauss scale (with --mag-unit counts)")
    p.add_argument("--gyro-offset", type=float, default=None, help="counts subtracted before scaling (default 0; imu_tk: 32768)")
    p.add_argument("--accel-offset", type=float, default=None, help="counts subtracted before scaling (default 0; imu_tk: 32768)")
    p.add_argument("--mag-offset", type=float, default=None, help="counts subtracted before scaling (default 0)")
    p.add_argument("--gyro-range", type=float, default=None, metavar="DPS", help="the gyro's range, for saturation checks (default: none)")
    p.add_argument("--delimiter", default=None, help="field delimiter (default: comma, semicolon, tab or spaces, detected)")
    p.add_argument("--header", choices=["auto", "yes", "no"], default="auto", help="whether the first line is a header")
    p.add_argument("--serial", default=None, help="unit serial to record")
    p.add_argument("--model", default="imported", help="IMU model to record (default 'imported')")

    p = ps["noise"]
    p.add_argument("capture", metavar="CAPTURE", help="session directory or bare byte dump (its static part is used)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--kalibr", metavar="FILE", default=None, help="also write the Kalibr/VIO IMU noise block (YAML) to FILE")
    if command in (None, "export"):
        _add_export(ps["export"])
    _add_device(ps["device"])
    if command in (None, "thermal"):
        from .thermal import add_cli_arguments

        add_cli_arguments(ps["thermal"])
    return ap


def _add_device(p: argparse.ArgumentParser) -> None:
    dsub = p.add_subparsers(dest="action", metavar="ACTION")
    dsub.required = True
    w = dsub.add_parser("write-offsets", help="write the profile's gyro (and accel, mag hard-iron) biases into the "
                                              "ADIS16405's offset registers, read them back, check the residual")
    w.add_argument("serial", metavar="SERIAL", help="serial number whose current profile to write")
    w.add_argument("--port", required=True, metavar="fx3[:BOARD]|iio:deviceN", help="the sensor, with register access")
    w.add_argument("--verify-s", type=float, default=5.0, metavar="S",
                   help="static capture after writing, to measure the residual bias (default 5 s; keep the unit still)")
    w.add_argument("--fx3-firmware", metavar="IMG", default=None, help="ADI's FX3 application image (bootloader boards)")
    w.add_argument("--source-option", action="append", metavar="KEY=VALUE", default=None,
                   help="an option for the source, repeatable (as for session)")
    _add_common_profiles(w)


def _add_export(p: argparse.ArgumentParser) -> None:
    from .export import FORMATS

    p.add_argument("serial", metavar="SERIAL", help="serial number whose current profile to export")
    p.add_argument("--format", required=True, choices=FORMATS, help="target format (docs/ecosystems/: convention and units of each)")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="file to write (default SERIAL-<format>.<ext> here; imu_tk: a prefix for PREFIX_gyro.calib and PREFIX_acc.calib)")
    p.add_argument("--noise", metavar="CAPTURE", default=None,
                   help="static recording for the noise figures (kalibr, ros; default: the profile's capture)")
    p.add_argument("--topic", default="/imu0", help="kalibr: the IMU's ROS topic (default /imu0)")
    p.add_argument("--capture", metavar="CAPTURE", default=None, help="mat: also write this capture's samples, raw and calibrated")
    _add_common_profiles(p)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's flush at exit cannot fail a second time."""
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):
        pass


def _os_error_line(e: OSError) -> str:
    from .safeio import describe

    if isinstance(e, BenchtoolError):
        return str(e)
    if e.filename and e.errno in (errno.ENOSPC, errno.EROFS, errno.EDQUOT):
        return describe(e, e.filename, "")
    what = e.strerror or str(e)
    if e.filename and e.filename2:
        return f"{what}: {e.filename} -> {e.filename2}"
    return f"{what}: {e.filename}" if e.filename else what


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand. Every error is one line on stderr (exit 2): a BenchtoolError, any OSError
    (disk full, permission, read-only filesystem, ...), stdout on a full device or a closed pipe."""
    av = sys.argv[1:] if argv is None else list(argv)
    ap = build_parser(av[0] if av and av[0] in COMMANDS else None)
    args = ap.parse_args(av)
    mod, fn, _ = COMMANDS[args.command]
    name = f"benchtool {args.command}"
    try:
        handler = getattr(importlib.import_module(mod), fn)
        rc = int(handler(args) or 0)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        _quiet_stdout()  # the reader went away (| head): not an error of ours, nothing more to say
        return 1
    except BenchtoolError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        to_stdout = e.filename is None and e.errno in (errno.ENOSPC, errno.EIO, errno.EFBIG, errno.EPIPE)
        if to_stdout:
            _quiet_stdout()
            print(f"{name}: error: cannot write the output to stdout: {e.strerror or e}", file=sys.stderr)
        else:
            print(f"{name}: error: {_os_error_line(e)}", file=sys.stderr)
        return 2
    except ValueError as e:
        if "null byte" not in str(e):
            raise
        print(f"{name}: error: a path holds a NUL byte ({e})", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
