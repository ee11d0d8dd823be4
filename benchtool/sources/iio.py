"""The Linux kernel's adis16400 IIO driver (e.g. on a Raspberry Pi): ``iio:deviceN``.

Buffered capture from ``/dev/iio:deviceN`` with the scan elements enabled through sysfs
(``/sys/bus/iio/devices/iio:deviceN/scan_elements/*_en``, ``buffer/length``, ``buffer/enable``,
``trigger/current_trigger``, ``current_timestamp_clock``). How to bind the driver and give it a
trigger is in ``docs/iio.md``. Facts below were checked in the kernel sources (torvalds/linux):

Record layout (``drivers/iio/imu/adis16400.c``, ``adis_buffer.c``)
    The ADIS16400/16405 channels have scan indices in burst order: supply (0), gyro x/y/z (1-3),
    accel x/y/z (4-6), magn x/y/z (7-9), temperature (``ADIS16350_SCAN_TEMP_X`` = 11), aux ADC
    (``ADIS16400_SCAN_ADC`` = 16), timestamp (17); all data channels are ``storagebits`` 16,
    ``IIO_BE``; the driver only accepts all data channels together (``available_scan_masks``),
    because it reads them with one burst (command ``GLOB_CMD`` 0x3E, 24 bytes) and pushes the burst
    buffer unchanged, flags included (``adis16400_trigger_handler`` ->
    ``iio_push_to_buffers_with_timestamp``). IIO places each element at a multiple of its own size
    and the 64-bit timestamp (CPU endian) at a multiple of 8, so a record is 12 x 2 bytes, then the
    timestamp at offset 24: 32 bytes. This source computes the layout from the ``_index`` and
    ``_type`` files and refuses any other.

Time and sequence
    ``t_us`` is the kernel's 64-bit timestamp of each scan, in µs. With the driver's own data-ready
    trigger (``adis_trigger.c``, named ``<name>-dev<N>``, e.g. ``adis16405-dev0``) it is taken in the
    hard interrupt of the DIO1 edge (``iio_pollfunc_store_time``), the best clock available. The
    clock is CLOCK_REALTIME by default (``industrialio-core.c``: the device is zero-allocated and
    CLOCK_REALTIME is 0), which NTP can step; this source selects ``monotonic`` (option
    ``timestamp_clock``). ``seq`` counts the records; an interval longer than 1.5 sample periods
    (the period being the running median of the intervals) means records were lost (a full kernel
    buffer drops scans) and ``seq`` skips ``round(interval / period) - 1`` numbers there, so the
    decoder reports them as dropped. With an hrtimer trigger the timestamps are the timer's, not the
    sensor's, and samples read twice show as stale (ND clear).

The driver's known faults, and what this source does about them (each checked in
``drivers/iio/imu/adis16400.c``; older kernels have the same lines in ``adis16400.h``)
    * New-data and alarm bits: ``#define ADIS16400_ERROR_ACTIVE (1<<14)`` and
      ``#define ADIS16400_NEW_DATA (1<<14)``: the same bit, while the ADIS16405 datasheet puts ND in
      bit 15 and EA in bit 14. Nothing here uses the driver's reading of the flags (nor the
      ``in_*_raw`` attributes, which are sign-extended from ``realbits`` and lose them): the buffer
      carries the words exactly as the sensor sent them, and the decoder takes ND = bit 15,
      EA = bit 14 from ``benchtool.sensors.adis16405``.
    * Gyro scale: ``in_anglvel_scale`` is the chip variant's fixed ``gyro_scale_micro``
      (0.05 °/s for the ADIS16400/16405) whatever SENS_AVG[10:8] selects, so at ±150 or ±75 °/s it is
      2x or 4x too large. The scale used here comes from SENS_AVG itself, read on connect through
      the IIO debugfs register interface (``/sys/kernel/debug/iio/iio:deviceN/direct_reg_access``,
      root only); without debugfs, give the range with ``range_dps`` (else the power-on default
      ±300 °/s is assumed, with a warning in the capture).
    * Temperature offset: ``temp_offset = 25000000 / 140000`` is integer division, 178 instead of
      178.57 LSB, so ``(raw + offset) * scale`` reads 0.08 °C low. The decoder converts TEMP_OUT
      itself (0 LSB = 25 °C, 0.14 °C/LSB); ``in_temp0_offset`` is only recorded.

Identification: ``name`` must be ``adis16405``; PROD_ID, SMPL_PRD, SENS_AVG and MSC_CTRL are read
through debugfs when it is readable (root) and checked like the other sources (refused unless an
ADIS16405, see :func:`benchtool.sensors.adis16405.identify`); without debugfs the driver's own probe check
stands (it compares PROD_ID with the number in the device name and logs a warning, see ``dmesg``),
SMPL_PRD is recomputed from ``sampling_frequency`` (the driver's ``adis16400_get_freq`` inverted)
and the capture records that the registers were not read.

Untested on real hardware: all of it. The tests run against a fake sysfs tree and a FIFO standing
in for the character device; the kernel's exact attribute contents, permissions, the Pi's SPI and
interrupt timing and the debugfs register access are untried.
"""

from __future__ import annotations

import errno
import os
import re
import select
from pathlib import Path

import numpy as np

from .. import BenchtoolError
from .. import sensors
from ..sensors.model import DeviceInfo
from .base import DeviceGone, FramingSource, TimestampGaps

# the channels of one ADIS16405 burst, in burst order (= scan index order), and their scan types
CHANNELS = (
    ("in_voltage0_supply", "u", 14),
    ("in_anglvel_x", "s", 14), ("in_anglvel_y", "s", 14), ("in_anglvel_z", "s", 14),
    ("in_accel_x", "s", 14), ("in_accel_y", "s", 14), ("in_accel_z", "s", 14),
    ("in_magn_x", "s", 14), ("in_magn_y", "s", 14), ("in_magn_z", "s", 14),
    ("in_temp0", "s", 12),
    ("in_voltage1", "u", 12),
)
TIMESTAMP = "in_timestamp"
RECORD_BYTES = 32
NAME = "adis16405"
_TYPE = re.compile(r"^(be|le):([su])(\d+)/(\d+)(?:X(\d+))?>>(\d+)$")


def parse_scan_type(text: str) -> dict:
    """``be:s14/16>>0`` -> {endian, sign, bits, storage, repeat, shift} (IIO sysfs ABI)."""
    m = _TYPE.match(text.strip())
    if not m:
        raise ValueError(f"not an IIO scan type: {text!r}")
    return {"endian": m.group(1), "sign": m.group(2), "bits": int(m.group(3)), "storage": int(m.group(4)),
            "repeat": int(m.group(5) or 1), "shift": int(m.group(6))}


def scan_layout(elements: list[tuple[str, int, dict]]) -> tuple[list[tuple[str, int, dict]], int]:
    """Byte offsets of enabled elements [(name, index, type)] and the record size, with IIO's rules:
    elements in index order, each aligned to its own storage size, the record padded to the
    largest element."""
    offs, off, largest = [], 0, 1
    for name, idx, t in sorted(elements, key=lambda e: e[1]):
        size = t["storage"] // 8 * t["repeat"]
        align = t["storage"] // 8
        off = -(-off // align) * align
        offs.append((name, off, t))
        off += size
        largest = max(largest, align)
    return offs, -(-off // largest) * largest


def smpl_prd_from_frequency(hz: float) -> int:
    """SMPL_PRD the driver's ``adis16400_get_freq`` would report as ``hz`` (its milli-Hz
    arithmetic: 1638404 / (N + 1), or 52851 / (N + 1) with the slow time base)."""
    mhz = hz * 1000.0
    best, err = 0x0001, float("inf")
    for tb, base in ((0, 1638404), (0x80, 52851)):
        for n in range(128):
            e = abs(base // (n + 1) - mhz)
            if e < err:
                best, err = tb | n, e
    return best


class IIOSource(FramingSource):
    """``iio:deviceN``: an ADIS16405 bound to the kernel's adis16400 driver (module docstring).

    Options: ``sysfs_root`` (default ``/sys``; tests use a fake tree), ``dev_root`` (``/dev``),
    ``trigger`` (trigger name to select; default the driver's own data-ready trigger),
    ``timestamp_clock`` (``monotonic``; None leaves it), ``buffer_length`` (records in the kernel
    buffer, 4096), ``range_dps`` (gyro range when SENS_AVG cannot be read), ``force``,
    ``unit_serial``, and those of :class:`~benchtool.sources.base.FramingSource`.
    """

    kind = "iio"

    def __init__(self, spec: str, *, capture_writer=None, on_batch=None, stop_event=None,
                 sysfs_root: str | os.PathLike = "/sys", dev_root: str | os.PathLike = "/dev",
                 trigger: str | None = None, timestamp_clock: str | None = "monotonic",
                 buffer_length: int = 4096, range_dps: int | None = None, calibbias_deltas: dict | None = None,
                 **kw) -> None:
        super().__init__(spec, capture_writer=capture_writer, on_batch=on_batch, stop_event=stop_event, **kw)
        m = re.fullmatch(r"iio:device(\d+)", str(spec))
        if not m:
            raise BenchtoolError(f"not an IIO source name: {spec!r} (use iio:deviceN)")
        self.devnum = int(m.group(1))
        self.name = f"iio:device{self.devnum}"
        self.sysfs_root = Path(sysfs_root)
        self.dev_root = Path(dev_root)
        self.dir = self.sysfs_root / "bus" / "iio" / "devices" / self.name
        self.debug_dir = self.sysfs_root / "kernel" / "debug" / "iio" / self.name
        self.trigger = trigger
        self.timestamp_clock = timestamp_clock
        self.buffer_length = int(buffer_length)
        ranges = sensors.default().gyro_dps_per_lsb  # the driver's part (NAME)
        if range_dps is not None and range_dps not in ranges:
            raise BenchtoolError(f"range_dps must be one of {sorted(ranges)}, not {range_dps}")
        self.range_dps = range_dps
        self.fd: int | None = None
        self.registers: dict = {}
        self.registers_read = False
        self.sysfs: dict = {}
        self.layout: list = []
        self.record_bytes = RECORD_BYTES
        self._buf = bytearray()
        self._gaps: TimestampGaps | None = None
        self._last_us: int | None = None
        self._shift_us = 0
        self._enabled = False
        self.calibbias_deltas = dict(calibbias_deltas or {})  # write-offsets: NAME -> counts to add
        self.offset_registers: dict = {}

    # --- sysfs helpers -----------------------------------------------------------------------
    def _attr(self, rel: str, base: Path | None = None) -> str:
        p = (base or self.dir) / rel
        try:
            return p.read_text().strip()
        except OSError as e:
            raise BenchtoolError(f"{self.name}: cannot read {p}: {e.strerror or e}") from e

    def _attr_opt(self, rel: str) -> str | None:
        try:
            return (self.dir / rel).read_text().strip()
        except OSError:
            return None

    def _set_attr(self, rel: str, value, base: Path | None = None) -> None:
        p = (base or self.dir) / rel
        try:
            with open(p, "w") as f:
                f.write(f"{value}\n")
        except OSError as e:
            hint = " (run as root, or give this user the IIO sysfs files, see docs/iio.md)" \
                if e.errno in (errno.EACCES, errno.EPERM) else ""
            raise BenchtoolError(f"{self.name}: cannot write {value!r} to {p}: {e.strerror or e}{hint}") from e

    def _reg(self, addr: int) -> int | None:
        """A 16-bit register through debugfs ``direct_reg_access`` (write the address, read the
        value back as ``0x...``), or None if debugfs is not readable."""
        p = self.debug_dir / "direct_reg_access"
        try:
            with open(p, "w") as f:
                f.write(f"0x{addr:02X}\n")
            return int(p.read_text().strip(), 0)
        except (OSError, ValueError):
            return None

    # --- connecting --------------------------------------------------------------------------
    def _connect(self) -> None:
        if not self.dir.is_dir():
            raise BenchtoolError(f"no IIO device {self.name} under {self.dir.parent} (is the adis16400 driver "
                                 f"bound? see docs/iio.md)")
        name = self._attr("name")
        if name != NAME:
            raise BenchtoolError(f"{self.name} is {name!r}, not an {NAME}: this source reads only the ADIS16405 "
                                 f"(bind it as adi,adis16405, see docs/iio.md)")
        where = f"{self.name} ({NAME})"
        freq = float(self._attr("sampling_frequency"))
        self.sysfs = {k: self._attr_opt(k) for k in ("sampling_frequency", "in_anglvel_scale", "in_temp0_offset",
                                                     "in_temp0_scale", "current_timestamp_clock")}
        model = next((m for m in sensors.models() if NAME in m.iio_names), sensors.default())
        regs = {n: self._reg(model.registers[n]) for n in ("PROD_ID", "SMPL_PRD", "SENS_AVG", "MSC_CTRL")}
        if regs["PROD_ID"] is None:  # the driver's own debugfs file (adis16400_debugfs_init), decimal
            try:
                regs["PROD_ID"] = int((self.debug_dir / "product_id").read_text().strip(), 0)
            except (OSError, ValueError):
                pass
        self.registers_read = all(v is not None for v in regs.values())
        if self.registers_read:
            self.warnings += model.identify(regs["PROD_ID"], regs["SENS_AVG"], where=where, force=self.force)
            if self.range_dps is not None and model.gyro_range_dps(regs["SENS_AVG"]) != self.range_dps:
                self.warnings.append(f"{where}: range_dps={self.range_dps} given, but SENS_AVG 0x{regs['SENS_AVG']:04X} "
                                     f"selects ±{model.gyro_range_dps(regs['SENS_AVG'])} °/s; using the register")
        else:
            prod = regs["PROD_ID"]
            sens = model.sens_avg_for_range(self.range_dps) if self.range_dps else model.default_sens_avg
            if prod is not None:
                self.warnings += model.identify(prod, sens, where=where, force=self.force)
                pid = f"PROD_ID 0x{prod:04X} was read from debugfs product_id"
            else:
                pid = "PROD_ID is the driver's probe check only (dmesg)"
            regs = {"PROD_ID": model.product_id if prod is None else prod, "SMPL_PRD": smpl_prd_from_frequency(freq),
                    "SENS_AVG": sens, "MSC_CTRL": model.default_msc_ctrl}
            how = (f"±{self.range_dps} °/s as given (range_dps)" if self.range_dps
                   else "the power-on default ±300 °/s, unverified: give range_dps if the unit is set otherwise")
            self.warnings.append(
                f"{where}: registers not readable (debugfs {self.debug_dir}/direct_reg_access needs root): {pid}, "
                f"SMPL_PRD is derived from sampling_frequency {freq:g} Hz, and the gyro range is {how} "
                f"(the driver's in_anglvel_scale ignores the range)")
        self.registers = regs
        self.device_info = DeviceInfo(regs["PROD_ID"], regs["SMPL_PRD"], regs["SENS_AVG"], regs["MSC_CTRL"],
                                           f"linux-iio adis16400 {self.name}", self.unit_serial)
        if self.calibbias_deltas:
            self.offset_registers = self.apply_calibbias_deltas(self.calibbias_deltas)
        self._open_chardev()
        try:
            self._configure()
        except BaseException:
            self._disable()
            raise
        self._gaps = TimestampGaps(1e9 / max(freq, 1e-3))

    # the driver's calibbias attributes: the raw XGYRO_OFF ... ZACCL_OFF register counts (adis16400.c
    # writes the value as given and reads it back sign-extended from bit 11); no magnetometer ones
    CALIBBIAS = {"XGYRO_OFF": "in_anglvel_x_calibbias", "YGYRO_OFF": "in_anglvel_y_calibbias",
                 "ZGYRO_OFF": "in_anglvel_z_calibbias", "XACCL_OFF": "in_accel_x_calibbias",
                 "YACCL_OFF": "in_accel_y_calibbias", "ZACCL_OFF": "in_accel_z_calibbias"}

    def apply_calibbias_deltas(self, deltas: dict) -> dict:
        """Add signed counts to the offset registers through ``in_*_calibbias`` (``benchtool device
        write-offsets``): read, write the sum, read back; one line on any mismatch."""
        out = {}
        for name, delta in deltas.items():
            attr = self.CALIBBIAS.get(name)
            if attr is None:
                raise BenchtoolError(f"{self.name}: the adis16400 driver has no attribute for {name}")
            try:
                before = int(self._attr(attr))
            except ValueError as e:
                raise BenchtoolError(f"{self.name}: {attr} is not a number") from e
            want = before + int(delta)
            bits = sensors.default().offset_register_bits(name)  # the driver's part (NAME)
            if not -(1 << (bits - 1)) <= want < (1 << (bits - 1)):
                raise BenchtoolError(f"{self.name}: {name} would be {want} counts, outside its {bits}-bit range; "
                                     "nothing more written")
            self._set_attr(attr, want)
            try:
                back = int(self._attr(attr))
            except ValueError as e:
                raise BenchtoolError(f"{self.name}: {attr} is not a number after writing") from e
            if back != want:
                raise BenchtoolError(f"{self.name}: {attr} reads back {back} after writing {want}")
            out[name] = {"before": before, "written": want, "readback": back}
        return out

    def _open_chardev(self) -> None:
        path = self.dev_root / self.name
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as e:
            if e.errno == errno.EBUSY:
                raise BenchtoolError(f"{path} is in use by another program (the IIO buffer has one reader)") from e
            if e.errno in (errno.EACCES, errno.EPERM):
                raise BenchtoolError(f"cannot open {path}: permission denied (run as root or add a udev rule, "
                                     f"see docs/iio.md)") from e
            raise BenchtoolError(f"cannot open {path}: {e.strerror or e}") from e

    def _configure(self) -> None:
        self._set_attr("buffer/enable", 0)  # scan elements and trigger can change only while disabled
        scan = self.dir / "scan_elements"
        wanted = [c[0] for c in CHANNELS] + [TIMESTAMP]
        present = {p.name[:-3] for p in scan.glob("*_en")} if scan.is_dir() else set()
        missing = [w for w in wanted if w not in present]
        if missing:
            raise BenchtoolError(f"{self.name}: scan elements missing: {', '.join(missing)} (not the adis16400 "
                                 f"driver's ADIS16405 channel set?)")
        for el in sorted(present):
            self._set_attr(f"scan_elements/{el}_en", 1 if el in wanted else 0)
        elements = []
        for el in wanted:
            try:
                idx = int(self._attr(f"scan_elements/{el}_index"))
                t = parse_scan_type(self._attr(f"scan_elements/{el}_type"))
            except ValueError as e:
                raise BenchtoolError(f"{self.name}: cannot read the scan element {el}: {e}") from e
            elements.append((el, idx, t))
        layout, size = scan_layout(elements)
        order = [name for name, _, _ in layout]
        if order != wanted:
            raise BenchtoolError(f"{self.name}: scan order {order} is not the burst order {wanted}")
        for (name, off, t), (_, sign, bits) in zip(layout, CHANNELS):
            if t["endian"] != "be" or t["storage"] != 16 or t["sign"] != sign or t["bits"] != bits or t["shift"]:
                raise BenchtoolError(f"{self.name}: {name} has scan type {t}, expected be:{sign}{bits}/16>>0")
        ts = layout[-1][2]
        if ts["storage"] != 64 or ts["sign"] != "s":
            raise BenchtoolError(f"{self.name}: the timestamp has scan type {ts}, expected a 64-bit signed value")
        if [off for _, off, _ in layout[:-1]] != list(range(0, 24, 2)) or layout[-1][1] != 24 or size != RECORD_BYTES:
            raise BenchtoolError(f"{self.name}: record layout {[(n, o) for n, o, _ in layout]} ({size} bytes) is not "
                                 f"12 words then a timestamp at byte 24 ({RECORD_BYTES} bytes)")
        self.layout = layout
        self._ts_dtype = np.dtype("<i8" if ts["endian"] == "le" else ">i8")
        # trigger: the one asked for, else keep the current one, else the driver's data-ready trigger
        cur = self._attr_opt("trigger/current_trigger")
        if cur is None:
            raise BenchtoolError(f"{self.name} has no trigger/current_trigger (not a triggered-buffer device?)")
        want = self.trigger or cur or self._own_trigger()
        if not want:
            raise BenchtoolError(f"{self.name}: no trigger: the driver registers its data-ready trigger only when "
                                 f"the device tree gives it an interrupt (DIO1); otherwise create an hrtimer trigger "
                                 f"and pass trigger=NAME (docs/iio.md)")
        if want != cur:
            self._set_attr("trigger/current_trigger", want)
        self.trigger = want
        if self.timestamp_clock and (self.dir / "current_timestamp_clock").exists():
            self._set_attr("current_timestamp_clock", self.timestamp_clock)
        self._set_attr("buffer/length", self.buffer_length)
        self._set_attr("buffer/enable", 1)
        self._enabled = True

    def _own_trigger(self) -> str | None:
        want = f"{NAME}-dev{self.devnum}"  # adis_trigger.c: "%s-dev%d"
        for p in sorted((self.sysfs_root / "bus" / "iio" / "devices").glob("trigger*")):
            try:
                if (p / "name").read_text().strip() == want:
                    return want
            except OSError:
                continue
        return None

    # --- reading -----------------------------------------------------------------------------
    def _stall_message(self, idle_s: float) -> str:
        return (f"no samples from {self.name} for {idle_s:.1f} s (trigger {self.trigger!r}: is DIO1 reaching "
                f"the interrupt, or the hrtimer trigger's sampling_frequency set?)")

    def _gone(self, why: str) -> DeviceGone:
        return DeviceGone(f"{self.name} {why} after {self.samples_emitted} samples; capture kept")

    def _poll(self) -> int:
        try:
            r, _, _ = select.select([self.fd], [], [], self.read_timeout_s)
        except (OSError, ValueError) as e:
            raise self._gone(f"cannot be waited on ({e})") from e
        if not r:
            return 0
        return self._read_available()

    def _read_available(self) -> int:
        try:
            data = os.read(self.fd, 1 << 16)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as e:
            if e.errno == errno.ENODEV:
                raise self._gone("was removed (driver unbound or device gone: no such device)") from e
            raise self._gone(f"read failed: {e.strerror or e}") from e
        if not data:
            raise self._gone("closed (end of file on the character device)")
        self._ingest(data)
        return len(data)

    def _ingest(self, data: bytes) -> None:
        self._buf += data
        n = len(self._buf) // self.record_bytes
        if not n:
            return
        rec = np.frombuffer(bytes(self._buf[: n * self.record_bytes]), np.uint8).reshape(n, self.record_bytes)
        del self._buf[: n * self.record_bytes]
        words = np.ascontiguousarray(rec[:, :24]).view(">u2").astype(np.uint16)
        ts_ns = np.ascontiguousarray(rec[:, 24:32]).view(self._ts_dtype).reshape(n).astype(np.int64)
        gaps = self._gaps.gaps(ts_ns)
        t_us = ts_ns // 1000 + self._shift_us
        prev = self._last_us if self._last_us is not None else int(t_us[0]) - 1
        dt = np.diff(t_us, prepend=prev)
        back = dt <= 0
        if back.any():  # a clock stepped back: keep the intervals, never let time run backwards
            step = np.where(back, -dt + int(round(self._gaps.period_ns / 1000)), 0)
            t_us = t_us + np.cumsum(step)
            self._shift_us += int(step.sum())
            self._warn(f"{self.name}: the kernel timestamps went backwards at {int(back.sum())} samples; "
                       f"shifted to continue (use timestamp_clock='monotonic')")
        self._last_us = int(t_us[-1])
        self._emit_samples(words, t_us, gaps)

    def _disable(self) -> None:
        if self._enabled:
            self._enabled = False
            try:
                with open(self.dir / "buffer" / "enable", "w") as f:
                    f.write("0\n")
            except OSError:
                pass

    def _finish(self) -> None:
        if self.fd is not None:
            for _ in range(64):  # what the kernel buffer still holds
                try:
                    if not self._read_available():
                        break
                except DeviceGone:
                    break
        self._disable()

    def _close(self) -> None:
        self._disable()
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None
