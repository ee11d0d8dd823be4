"""Analog Devices' EVAL-ADIS-FX3 (iSensor FX3) evaluation board over pyusb.

Our own driver for ADI's open-source board firmware, written from its sources (nothing copied).
Every protocol fact below was checked in analogdevicesinc's iSensor-FX3-API repository (read from the
stored mirror ``xsparc/iSensor-FX3-API``); the file each one comes from is named next to it.

Connecting
    The board boots ADI's second-stage bootloader from its EEPROM and enumerates as 0456:EF02
    (``boot_fw/usb_descriptors.c``). The application firmware (``FX3_Firmware.img``, which ADI ships
    with the API and benchtool does not) is loaded into RAM with the Cypress vendor request 0xA0:
    wValue = address bits 15:0, wIndex = address bits 31:16, at most 4 KiB per request, addresses
    32-bit aligned, and a zero-length 0xA0 jumps to the entry point (``boot_fw/usb_boot.c``,
    ``myVendorCmdHandler``; the .NET API calls Cypress' ``DownloadFw(path, RAM)``,
    ``FX3Programming.vb``). The board then re-enumerates as 0456:EF03 with the same serial number
    (``cyfxusbenumdscr.c``; ``FX3Programming.vb`` ``Connect`` finds it again by serial). Give the
    image with ``firmware=PATH`` or the ``BENCHTOOL_FX3_FIRMWARE`` environment variable; a board in
    bootloader mode without one is refused with a message saying so. The image is the Cypress boot
    format (AN76405 section 4.4): ``"CY"``, bImageCTL (bit 0 clear: executable), bImageType 0xB0
    (firmware with checksum), then sections ``{u32 length in words, u32 address, data}``, a section
    of length 0 whose address is the entry point, and a u32 checksum (the 32-bit sum of all section
    words, little endian); checked by :func:`parse_image` before anything is sent.

Vendor requests of the application firmware (``FX3_Firmware/main.h``, handled in ``main.c``
``AdiControlEndpointHandler``; directions and layouts from the API's ``FX3Api.vb``,
``FX3IRegInterface.vb``, ``FX3DataStreaming.vb``)
    0xF0 IN  read register: wIndex = address, 6 bytes: u32 LE status, u16 LE value
             (``SpiFunctions.c`` ``AdiReadRegBytes``)
    0xF1 IN  write byte: wIndex = address, wValue = byte, 4 bytes status (``AdiWriteRegByte``)
    0xB0 IN  firmware id, 32 bytes, NUL terminated (e.g. ``ADI FX3 REV 2.7.0-PUB``)
    0xB5 IN  board serial, 32 bytes UTF-16LE (16 hex digits of the FX3 die id, ``AppThread.c``)
    0xB2 OUT SPI/data-ready setting: wIndex selects it, wValue is the value, 4 data bytes (the clock,
             index 0, big endian); 1 CPOL, 2 CPHA, 4 chip-select control (1 = hardware, end of
             transfer, which the burst stream needs), 8 word length, 9 stall time (µs),
             11 data-ready polarity (1 = rising), 12 data-ready active, 13 data-ready GPIO
             (``SpiFunctions.c`` ``AdiSpiUpdate``)
    0xB7 IN  DUT supply: wValue 0 off, 1 3.3 V, 2 5 V (``PinFunctions.h`` ``DutVoltage``), 4 bytes status
    0xBA IN  board type and pin map, 22 bytes: u32 type, then u16 GPIO numbers of RESET, DIO1..4
             (``main.c`` ``AdiGetBoardPinInfo``). DIO1 is GPIO 5 on the ADI board, GPIO 4 on the
             Cypress Explorer kit, and the firmware's default data-ready pin is DIO2 (``main.c``), so
             the pin is always set explicitly here.
    0xC1     burst stream (``StreamFunctions.c`` ``AdiBurstStreamStart``): OUT, wIndex 1 (start),
             payload u32 LE buffer count, u32 LE bytes per burst including the trigger word (26 for
             the ADIS16405's 12 words, ``FX3Burst.vb``), then the trigger bytes sent on MOSI
             (``3E 00``: the ADIS16405 burst command); IN, wIndex 2 (stop), 4 bytes status (0, or 0x42
             when no stream ran) (``StreamFunctions.h``).

Stream data
    Bulk IN endpoint 0x81 (``main.h`` ``ADI_STREAMING_ENDPOINT``): on every data-ready edge the
    firmware clocks 26 bytes through SPI in 8-bit mode straight into an automatic DMA channel to USB
    (``StreamThread.c`` ``AdiBurstStreamWork``), so the stream is the bytes back to back with no
    header: per burst 2 bytes read during the trigger word (meaningless, dropped, as the API's
    ``StripBurstTriggerWord`` does) then the 12 burst words big endian. USB packets (512 bytes at high
    speed) do not align with bursts, and a packet leaves the board only once full (the channel is
    wrapped up only when the stream ends, ``StreamThread.c``), so one is read per transfer. SPI runs
    at 1 MHz (the ADIS16405's burst limit; the kernel driver bursts at the same,
    ``ADIS16400_SPI_BURST`` in ``drivers/iio/imu/adis16400.c``), mode 3 (CPOL = CPHA = 1, also the
    firmware's default in ``main.c``).

Time and sequence: what the board offers, and what this source derives
    The burst stream carries no timestamp and no counter: the firmware sends only the SPI bytes and
    the ADIS16405's burst has no sample counter. The only clock is the host's. ``t_us`` is therefore
    reconstructed: each USB packet's arrival time (host monotonic clock) is paired with the sample
    position at which that packet completed (its last byte / 26), a line ``t = a + b * position``
    is fitted by least squares over the last ``window_s`` (robustly, late arrivals dropped), and each
    sample gets the line's value at its position. The slope is the sensor's real sample period as
    measured by the host clock over the window (not the nominal rate); the per-sample times are a
    smooth reconstruction, so individual data-ready jitter is not visible and the time of a sample is
    uncertain by the host's USB latency jitter divided by the square root of the packets in the
    window (tens of µs), plus the host clock's own rate error. The first ``warmup_s`` (1 s) of data
    is held back until the line can be fitted.

    ``seq`` counts the bursts received from 0. Lost bursts (the board misses data-ready edges when
    the host does not read fast enough and its eight DMA buffers fill) are not flagged by the board;
    they show only as a lasting step in the packet arrival times. A packet is emitted once
    ``gap_lookahead`` newer packets have arrived; if those packets arrive at the normal pace but all
    later than the line by more than one sample period (and three times the arrival noise), the
    step is taken as ``round(step / period)`` lost samples: ``seq`` skips them (the decoder reports
    them as dropped) and the times after it stay on the sensor's clock. Losses of one sample, and
    losses within the arrival noise, are not detectable; the position of a detected gap is known to
    one USB packet (about 20 samples).

Faults
    A stalled streaming endpoint (pipe error) is cleared and the stream restarted once; a second
    stall before any data ends the source with status ``error``. A board that disappears (no such
    device) ends it with ``disconnected``. Either way the capture holds every burst received until
    then. Note from ``StreamThread.c``: the firmware waits for each data-ready edge without a
    timeout, so if the sensor stops producing data-ready the board cannot stop the stream either; the
    source reports ``stalled`` and a power cycle of the board clears it.

Untested on real hardware: everything here ran only against ``tests/fx3_emulator.py``, an emulation
written from the same sources; not the USB timing on a real host, the firmware's behaviour after a
stall, or the board serial in bootloader mode. Linux needs a udev rule for 0456:EF02/EF03, e.g.
``SUBSYSTEM=="usb", ATTRS{idVendor}=="0456", ATTRS{idProduct}=="ef0[23]", MODE="0660", GROUP="plugdev"``.
"""

from __future__ import annotations

import collections
import errno
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import BenchtoolError
from .. import sensors
from ..sensors.model import BRIDGE_WORDS, DeviceInfo, from_register, to_register
from .base import STATUS_ERROR, DeviceGone, FramingSource

try:
    import usb.core
    import usb.util
except ImportError:  # pragma: no cover - pyusb is a declared dependency
    usb = None

ADI_VID = 0x0456
PID_BOOTLOADER = 0xEF02  # boot_fw/usb_descriptors.c
PID_APPLICATION = 0xEF03  # cyfxusbenumdscr.c
FIRMWARE_ENV = "BENCHTOOL_FX3_FIRMWARE"

REQ_CYPRESS_RW = 0xA0  # boot_fw/usb_boot.c: RAM write / read / jump
BOOT_MAX_CHUNK = 4096  # boot_fw/usb_boot.c: USB_DATA_BUF_SIZE
REQ_FIRMWARE_ID = 0xB0
REQ_SET_SPI = 0xB2
REQ_READ_SPI = 0xB3
REQ_SERIAL = 0xB5
REQ_DUT_SUPPLY = 0xB7
REQ_BOARD_TYPE = 0xBA
REQ_BURST_STREAM = 0xC1
REQ_READ_REG = 0xF0
REQ_WRITE_BYTE = 0xF1
STREAM_DONE, STREAM_START, STREAM_STOP = 0, 1, 2  # FX3_Firmware/StreamFunctions.h
STATUS_NOT_STARTED = 0x42  # FX3DataStreaming.vb: "not started (0x42)" is fine after a cancel

SPI_CLOCK, SPI_CPOL, SPI_CPHA, SPI_SSN_CTRL, SPI_WORD_LEN, SPI_STALL_US = 0, 1, 2, 4, 8, 9
DR_POLARITY, DR_ACTIVE, DR_PIN = 11, 12, 13  # SpiFunctions.c AdiSpiUpdate
SSN_HW_END_OF_XFER = 1  # CyU3PSpiSsnCtrl_t; FX3DataStructures.vb SpiChipselectControl
DUT_OFF, DUT_3V3, DUT_5V = 0, 1, 2  # PinFunctions.h DutVoltage

STREAM_EP = 0x81  # main.h ADI_STREAMING_ENDPOINT
BURST_BYTES = 2 + 2 * BRIDGE_WORDS  # 26: the trigger word's readback, then 12 words (FX3Burst.vb)
BURST_TRIGGER = bytes((sensors.default().burst_command >> 8, sensors.default().burst_command & 0xFF))  # 3E 00
BURST_COUNT_FOREVER = 0xFFFFFFFF  # ~60 days at 819.2 SPS: the firmware counts buffers in a u32
DEFAULT_DIO1_GPIO = 5  # main.c pin map of the ADI iSensor FX3 board (the Cypress kit uses 4)
SCLK_HZ = sensors.default().spi_sclk_hz  # ADIS16405 burst mode limit, 1 MHz
STALL_US = 25

_ERR_PIPE = {errno.EPIPE, -9}  # errno, or libusb's LIBUSB_ERROR_PIPE as backend_error_code
_ERR_NODEV = {errno.ENODEV, -4}


class FX3Error(BenchtoolError):
    pass


# --- the Cypress boot image -------------------------------------------------------------------

@dataclass
class FX3Image:
    sections: list  # [(address, bytes)]
    entry: int
    checksum: int

    @property
    def size(self) -> int:
        return sum(len(d) for _, d in self.sections)


def parse_image(data: bytes, name: str = "firmware image") -> FX3Image:
    """Parse and check a Cypress FX3 boot image (AN76405 section 4.4)."""
    if len(data) < 4 or data[:2] != b"CY":
        raise FX3Error(f"{name} is not an FX3 boot image (it does not start with 'CY')")
    if data[2] & 0x01:
        raise FX3Error(f"{name} holds no executable code (bImageCTL bit 0 is set)")
    if data[3] != 0xB0:
        raise FX3Error(f"{name} has image type 0x{data[3]:02X}; expected 0xB0 (firmware with checksum)")
    off, total, sections = 4, 0, []
    while True:
        if off + 8 > len(data):
            raise FX3Error(f"{name} is truncated (section header at byte {off})")
        words, addr = struct.unpack_from("<II", data, off)
        off += 8
        if words == 0:
            entry = addr
            break
        end = off + 4 * words
        if end > len(data):
            raise FX3Error(f"{name} is truncated (section at 0x{addr:08X} needs {4 * words} bytes)")
        if addr & 3:
            raise FX3Error(f"{name} has a section at unaligned address 0x{addr:08X}")
        chunk = data[off:end]
        total = (total + int(np.frombuffer(chunk, "<u4").sum(dtype=np.uint64))) & 0xFFFFFFFF
        sections.append((addr, chunk))
        off = end
    if off + 4 > len(data):
        raise FX3Error(f"{name} has no checksum after its sections")
    (stored,) = struct.unpack_from("<I", data, off)
    if stored != total:
        raise FX3Error(f"{name} checksum mismatch (stored 0x{stored:08X}, computed 0x{total:08X}): damaged file")
    if not sections:
        raise FX3Error(f"{name} has no sections")
    return FX3Image(sections, entry, total)


def build_image(sections, entry: int) -> bytes:
    """The inverse of :func:`parse_image` (for tests and tools): bImageCTL 0x1C, type 0xB0."""
    out, total = bytearray(b"CY\x1c\xb0"), 0
    for addr, chunk in sections:
        chunk = bytes(chunk)
        if len(chunk) % 4:
            chunk += bytes(4 - len(chunk) % 4)
        out += struct.pack("<II", len(chunk) // 4, addr) + chunk
        total = (total + int(np.frombuffer(chunk, "<u4").sum(dtype=np.uint64))) & 0xFFFFFFFF
    out += struct.pack("<II", 0, entry) + struct.pack("<I", total)
    return bytes(out)


# --- finding boards ----------------------------------------------------------------------------

NO_BACKEND = ("no libusb backend for pyusb on this machine: FX3 boards cannot be listed or opened "
              "(install libusb-1.0, e.g. apt install libusb-1.0-0)")


def _find(backend, **match):
    if usb is None:  # pragma: no cover
        raise FX3Error("pyusb is not installed")
    try:
        return list(usb.core.find(find_all=True, backend=backend, **match))
    except usb.core.NoBackendError as e:
        raise FX3Error(NO_BACKEND) from e


def _serial_of(dev) -> str | None:
    try:
        return usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else None
    except (usb.core.USBError, ValueError, NotImplementedError):
        return None  # typically no permission to open the device


def find_boards(backend=None) -> list[dict]:
    """FX3 boards on the bus: [{mode, serial, vid_pid, bus, address, device}]; ``mode`` is
    ``"bootloader"`` (0456:EF02) or ``"application"`` (0456:EF03). FX3Error if pyusb has no backend."""
    out = []
    for dev in _find(backend, idVendor=ADI_VID):
        if dev.idProduct not in (PID_BOOTLOADER, PID_APPLICATION):
            continue
        out.append({"mode": "bootloader" if dev.idProduct == PID_BOOTLOADER else "application",
                    "serial": _serial_of(dev), "vid_pid": f"{dev.idVendor:04X}:{dev.idProduct:04X}",
                    "bus": dev.bus, "address": dev.address, "device": dev})
    return out


def _usb_reason(e: BaseException) -> str:
    en = getattr(e, "errno", None)
    if en == errno.EACCES:
        return ("permission denied (add a udev rule for 0456:ef02/ef03, see the benchtool.sources.fx3 "
                "docstring, or run as root)")
    return str(e)


def load_firmware(dev, image: FX3Image, *, backend=None, serial: str | None = None,
                  timeout_s: float = 10.0, verify: bool = True):
    """Load ``image`` into a bootloader-mode board's RAM with 0xA0, jump to its entry point and wait
    for the board to re-enumerate in application mode (0456:EF03, same serial); return that device."""
    try:
        for addr, chunk in image.sections:
            for off in range(0, len(chunk), BOOT_MAX_CHUNK):
                part = chunk[off:off + BOOT_MAX_CHUNK]
                a = addr + off
                n = dev.ctrl_transfer(0x40, REQ_CYPRESS_RW, a & 0xFFFF, a >> 16, part, 2000)
                if n != len(part):
                    raise FX3Error(f"firmware download: short write at 0x{a:08X} ({n} of {len(part)} bytes)")
                if verify:
                    back = bytes(dev.ctrl_transfer(0xC0, REQ_CYPRESS_RW, a & 0xFFFF, a >> 16, len(part), 2000))
                    if back != part:
                        raise FX3Error(f"firmware download: read-back mismatch at 0x{a:08X}")
    except usb.core.USBError as e:
        raise FX3Error(f"firmware download to the FX3 board failed: {_usb_reason(e)}") from e
    try:
        dev.ctrl_transfer(0x40, REQ_CYPRESS_RW, image.entry & 0xFFFF, image.entry >> 16, None, 1000)
    except usb.core.USBError:
        pass  # the board drops off the bus as it jumps: an error here is expected
    try:
        usb.util.dispose_resources(dev)
    except Exception:
        pass
    deadline = time.monotonic() + timeout_s
    while True:
        for d in _find(backend, idVendor=ADI_VID, idProduct=PID_APPLICATION):
            if serial is None or _serial_of(d) == serial:
                return d
        if time.monotonic() >= deadline:
            raise FX3Error(f"the FX3 board{' ' + serial if serial else ''} did not come back in application mode "
                           f"(0456:EF03) within {timeout_s:.0f} s after loading the firmware")
        time.sleep(0.1)


# --- the application firmware's vendor requests ------------------------------------------------

class FX3Board:
    """Vendor requests of ADI's FX3 application firmware on an opened pyusb device."""

    def __init__(self, dev, timeout_ms: int = 2000) -> None:
        self.dev = dev
        self.timeout_ms = int(timeout_ms)

    def _in(self, req: int, value: int, index: int, length: int) -> bytes:
        return bytes(self.dev.ctrl_transfer(0xC0, req, value, index, length, self.timeout_ms))

    def _out(self, req: int, value: int, index: int, data: bytes) -> int:
        return self.dev.ctrl_transfer(0x40, req, value, index, data, self.timeout_ms)

    @staticmethod
    def _status(data: bytes, what: str) -> None:
        if len(data) < 4:
            raise FX3Error(f"FX3 {what}: short reply ({len(data)} bytes)")
        (st,) = struct.unpack_from("<I", data)
        if st:
            raise FX3Error(f"FX3 {what}: firmware status 0x{st:X}")

    def firmware_id(self) -> str:
        return self._in(REQ_FIRMWARE_ID, 0, 0, 32).split(b"\0", 1)[0].decode("ascii", "replace").strip()

    def serial_number(self) -> str:
        raw = self._in(REQ_SERIAL, 0, 0, 32)
        return raw[: len(raw) // 2 * 2].decode("utf-16-le", "replace").split("\0", 1)[0].strip()

    def read_register(self, addr: int) -> int:
        d = self._in(REQ_READ_REG, 0, addr & 0x7F, 6)
        self._status(d, f"register read 0x{addr:02X}")
        if len(d) < 6:
            raise FX3Error(f"FX3 register read 0x{addr:02X}: short reply")
        return d[4] | (d[5] << 8)

    def write_register_byte(self, addr: int, value: int) -> None:
        self._status(self._in(REQ_WRITE_BYTE, value & 0xFF, addr & 0x7F, 4), f"register write 0x{addr:02X}")

    def set_spi(self, index: int, value: int = 0, clock_hz: int | None = None) -> None:
        data = int(clock_hz).to_bytes(4, "big") if clock_hz is not None else bytes(4)
        self._out(REQ_SET_SPI, value & 0xFFFF, index, data)

    def set_dut_supply(self, mode: int) -> None:
        self._status(self._in(REQ_DUT_SUPPLY, mode, 0, 4), "DUT supply")

    def board_pins(self) -> dict | None:
        """{"board_type", "reset", "dio1".."dio4"} from 0xBA, or None if the firmware lacks it."""
        try:
            d = self._in(REQ_BOARD_TYPE, 0, 0, 22)
        except usb.core.USBError as e:
            if getattr(e, "errno", None) in _ERR_NODEV or getattr(e, "backend_error_code", None) in _ERR_NODEV:
                raise
            return None
        if len(d) < 14:
            return None
        t, rst, d1, d2, d3, d4 = struct.unpack_from("<IHHHHH", d)
        return {"board_type": t, "reset": rst, "dio1": d1, "dio2": d2, "dio3": d3, "dio4": d4}

    def start_burst(self, count: int = BURST_COUNT_FOREVER, nbytes: int = BURST_BYTES,
                    trigger: bytes = BURST_TRIGGER) -> None:
        payload = struct.pack("<II", count & 0xFFFFFFFF, nbytes) + bytes(trigger)
        self._out(REQ_BURST_STREAM, 0, STREAM_START, payload)

    def stop_stream(self) -> int:
        d = self._in(REQ_BURST_STREAM, 0, STREAM_STOP, 4)
        (st,) = struct.unpack_from("<I", d) if len(d) >= 4 else (0,)
        return st

    def read_stream(self, size: int, timeout_ms: int) -> bytes:
        return bytes(self.dev.read(STREAM_EP, size, timeout_ms))


def _is(e: BaseException, codes: set) -> bool:
    return getattr(e, "errno", None) in codes or getattr(e, "backend_error_code", None) in codes


# --- time from the host clock ------------------------------------------------------------------

class PacketClock:
    """``t = a + b * position`` fitted to (sample position at which a packet completed, host
    arrival time in µs) over the last ``window_s``; late arrivals (host hiccups, backlogs) are
    trimmed in up to four passes, since USB latency only ever makes packets late."""

    def __init__(self, window_s: float = 60.0, warmup_s: float = 1.0, min_packets: int = 16) -> None:
        self.window_us = window_s * 1e6
        self.warmup_us = warmup_s * 1e6
        self.min_packets = int(min_packets)
        self.pos: collections.deque = collections.deque()
        self.t: collections.deque = collections.deque()
        self.a = 0.0
        self.b = 0.0
        self.sigma = 0.0
        self.ready = False

    def add(self, pos: float, t_us: float) -> None:
        self.pos.append(float(pos))
        self.t.append(float(t_us))
        while len(self.t) > 2 and self.t[-1] - self.t[0] > self.window_us:
            self.pos.popleft()
            self.t.popleft()
        if not self.ready and len(self.t) >= self.min_packets and self.t[-1] - self.t[0] >= self.warmup_us:
            self.ready = True
        if len(self.t) >= 2:
            self._fit()

    def _fit(self) -> None:
        p = np.fromiter(self.pos, float, len(self.pos))
        t = np.fromiter(self.t, float, len(self.t))
        p0, t0 = p.mean(), t.mean()
        if np.ptp(p) <= 0:
            return
        keep = np.ones(p.size, bool)
        b, a, mad = 0.0, 0.0, 0.0
        for _ in range(4):  # latency is one-sided (late, never early): trim the late tail, refit
            b, a = np.polyfit(p[keep] - p0, t[keep] - t0, 1)
            r = (t - t0) - (a + b * (p - p0))
            rk = r[keep]
            mad = float(np.median(np.abs(rk - np.median(rk)))) * 1.4826
            if p.size < 8 or mad <= 0:
                break
            new = r <= np.median(rk) + 3 * mad
            if new.sum() < 4 or np.ptp(p[new]) <= 0 or np.array_equal(new, keep):
                break
            keep = new
        if b > 0:
            self.b = float(b)
            self.a = float(t0 + a - b * p0)
            self.sigma = mad

    def at(self, pos) -> np.ndarray:
        return self.a + self.b * np.asarray(pos, dtype=float)


# --- the source --------------------------------------------------------------------------------

@dataclass
class _Packet:
    pos: float  # raw sample position at which it completed (bytes so far / 26 - 1)
    t_us: float  # host arrival time
    first: int  # raw index of the first complete sample it brought
    words: np.ndarray  # (n, 12) the complete samples it brought


class FX3Source(FramingSource):
    """``fx3`` or ``fx3:BOARD_SERIAL``: an ADIS16405 on ADI's EVAL-ADIS-FX3 board (see the module
    docstring for the protocol, the timing model and what is untested).

    Options: ``firmware`` (path of the FX3 application image, else ``$BENCHTOOL_FX3_FIRMWARE``),
    ``backend`` (a pyusb backend; default libusb), ``dut_supply`` ("5v" default, "3.3v", "off" or
    None to leave it), ``startup_s`` (wait after switching the supply on, 0.3 s), ``dr_pin`` (FX3
    GPIO of the data-ready line; default from the board's pin map), ``window_s``/``warmup_s`` (clock
    fit), ``gap_lookahead`` (packets), ``clock`` (callable returning host seconds; tests), ``force``,
    ``unit_serial``, and the timing options of :class:`~benchtool.sources.base.FramingSource`.
    """

    kind = "fx3"

    def __init__(self, spec: str = "fx3", *, capture_writer=None, on_batch=None, stop_event=None,
                 firmware: str | os.PathLike | None = None, backend=None, dut_supply: str | None = "5v",
                 startup_s: float = 0.3, dr_pin: int | None = None, sclk_hz: int = SCLK_HZ,
                 stall_us: int = STALL_US, window_s: float = 60.0, warmup_s: float = 1.0,
                 gap_lookahead: int = 4, enum_timeout_s: float = 10.0, clock=None,
                 register_deltas: dict | None = None, **kw) -> None:
        super().__init__(spec, capture_writer=capture_writer, on_batch=on_batch, stop_event=stop_event, **kw)
        head, _, tail = str(spec).partition(":")
        if head != "fx3":
            raise BenchtoolError(f"not an FX3 source name: {spec!r} (use fx3 or fx3:BOARD_SERIAL)")
        self.wanted_serial = tail or None
        self.firmware = firmware if firmware is not None else os.environ.get(FIRMWARE_ENV) or None
        self.backend = backend
        self.dut_supply = dut_supply
        self.startup_s = float(startup_s)
        self.dr_pin = dr_pin
        self.sclk_hz = int(sclk_hz)
        self.stall_us = int(stall_us)
        self.gap_lookahead = max(1, int(gap_lookahead))
        self.enum_timeout_s = float(enum_timeout_s)
        self._clock = clock or time.monotonic
        self.register_deltas = dict(register_deltas or {})  # write-offsets: NAME -> counts to add
        self.offset_registers: dict = {}  # NAME -> {"before", "written", "readback"} (signed counts)
        self.pclock = PacketClock(window_s=window_s, warmup_s=warmup_s)
        self.board: FX3Board | None = None
        self.board_serial: str | None = None
        self.firmware_id: str | None = None
        self.registers: dict = {}
        self.packet_size = 512
        self.gaps_inferred = 0
        self._buf = bytearray()
        self._stream_bytes = 0  # stream bytes counted from the first burst boundary
        self._raw_next = 0  # raw index of the next complete sample
        self._gap_offset = 0  # inferred lost samples so far (added to raw positions)
        self._lookahead: collections.deque = collections.deque()  # packets awaiting the gap look-ahead
        self._carry_gap = 0
        self._held: list = []  # packets received before the clock could be fitted
        self._last_t_emit = None
        self._recovered_at: float | None = None
        self._data_since_recovery = True

    # --- connecting --------------------------------------------------------------------------
    def _where(self) -> str:
        return f"FX3 board {self.board_serial or self.wanted_serial or '?'}"

    def _pick(self, boards: list[dict]) -> dict:
        if self.wanted_serial:
            hits = [b for b in boards if b["serial"] == self.wanted_serial]
            if not hits:
                seen = ", ".join(f"{b['serial'] or '?'} ({b['mode']})" for b in boards) or "none"
                raise BenchtoolError(f"no FX3 board with serial {self.wanted_serial} (found: {seen})")
            return hits[0]
        if not boards:
            raise BenchtoolError("no FX3 board found (0456:EF02 bootloader or 0456:EF03 application); "
                                 "is it plugged in, and may this user open it (udev rule)?")
        if len(boards) > 1:
            names = ", ".join(f"fx3:{b['serial']}" for b in boards)
            raise BenchtoolError(f"{len(boards)} FX3 boards found; name one: {names}")
        return boards[0]

    def _load_image(self) -> FX3Image:
        if not self.firmware:
            raise BenchtoolError(
                f"{self._where()} is in bootloader mode (0456:EF02) and needs ADI's application firmware loaded "
                f"into its RAM: pass firmware=PATH (FX3_Firmware.img from ADI's iSensor-FX3-API; benchtool does "
                f"not ship it) or set {FIRMWARE_ENV}")
        path = Path(self.firmware)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise BenchtoolError(f"cannot read the FX3 firmware image {path}: {e.strerror or e}") from e
        return parse_image(data, str(path))

    def _connect(self) -> None:
        try:
            boards = find_boards(self.backend)
        except FX3Error as e:
            raise BenchtoolError(str(e)) from e
        picked = self._pick(boards)
        self.board_serial = picked["serial"] or self.wanted_serial
        dev = picked["device"]
        try:
            if picked["mode"] == "bootloader":
                image = self._load_image()
                dev = load_firmware(dev, image, backend=self.backend, serial=picked["serial"],
                                    timeout_s=self.enum_timeout_s)
            self._setup(dev)
        except usb.core.USBError as e:
            raise BenchtoolError(f"{self._where()}: USB error while connecting: {_usb_reason(e)}") from e

    def _setup(self, dev) -> None:
        try:
            dev.get_active_configuration()
        except usb.core.USBError:
            dev.set_configuration()
        board = self.board = FX3Board(dev)
        fwid = self.firmware_id = board.firmware_id()
        if "FX3" not in fwid:  # FX3Programming.vb FX3CodeRunningOnTarget does the same check
            raise BenchtoolError(f"{self._where()} does not run ADI's FX3 application firmware (id {fwid!r})")
        sn = board.serial_number()
        if sn:
            self.board_serial = sn
        cfg = dev.get_active_configuration()
        ep = usb.util.find_descriptor(cfg[(0, 0)], bEndpointAddress=STREAM_EP)
        if ep is None:
            raise BenchtoolError(f"{self._where()} has no streaming endpoint 0x{STREAM_EP:02X}")
        self.packet_size = int(ep.wMaxPacketSize)
        # a stream left running by an earlier program: stop it and drop what it queued
        try:
            board.stop_stream()
        except usb.core.USBError:
            pass
        self._drain(limit=64)
        pins = board.board_pins()
        # SPI for the ADIS16405: mode 3, 1 MHz (burst limit), 16-bit words for register access,
        # hardware chip select per transfer (the burst stream requires it), stall between words
        board.set_spi(SPI_CLOCK, clock_hz=self.sclk_hz)
        board.set_spi(SPI_CPOL, 1)
        board.set_spi(SPI_CPHA, 1)
        board.set_spi(SPI_SSN_CTRL, SSN_HW_END_OF_XFER)
        board.set_spi(SPI_WORD_LEN, 16)
        board.set_spi(SPI_STALL_US, self.stall_us)
        supply = {"5v": DUT_5V, "3.3v": DUT_3V3, "off": DUT_OFF, None: None}
        key = self.dut_supply.lower() if isinstance(self.dut_supply, str) else self.dut_supply
        if key not in supply:
            raise BenchtoolError(f"dut_supply must be 5v, 3.3v, off or None, not {self.dut_supply!r}")
        if supply[key] is not None:
            board.set_dut_supply(supply[key])
            if supply[key] != DUT_OFF and self.startup_s > 0:
                time.sleep(self.startup_s)  # ADIS16405 power-on start-up
        # PROD_ID where the default model has it names the model, whose map gives the other registers
        prod = board.read_register(sensors.default().registers["PROD_ID"])
        model = sensors.by_product_id(prod)
        regs = {"PROD_ID": prod, **{name: board.read_register(model.registers[name])
                                    for name in ("SMPL_PRD", "SENS_AVG", "MSC_CTRL")}}
        self.registers = regs
        self.warnings += model.identify(regs["PROD_ID"], regs["SENS_AVG"], where=self._where(), force=self.force)
        msc = regs["MSC_CTRL"]
        if not msc & 0x0004:
            raise BenchtoolError(f"{self._where()}: the ADIS16405's data-ready output is disabled (MSC_CTRL "
                                 f"0x{msc:04X}, bit 2 clear); the FX3 burst stream is clocked by it")
        line = "dio2" if msc & 0x0001 else "dio1"
        if self.dr_pin is not None:
            pin = int(self.dr_pin)
        elif pins is not None:
            pin = pins[line]
        else:
            pin = DEFAULT_DIO1_GPIO if line == "dio1" else DEFAULT_DIO1_GPIO - 1
            self.warnings.append(f"{self._where()}: the firmware does not report its pin map; "
                                 f"using GPIO {pin} for {line.upper()} (the ADI board's wiring)")
        board.set_spi(DR_PIN, pin)
        board.set_spi(DR_POLARITY, 1 if msc & 0x0002 else 0)
        board.set_spi(DR_ACTIVE, 1)
        self.device_info = DeviceInfo(
            regs["PROD_ID"], regs["SMPL_PRD"], regs["SENS_AVG"], msc,
            f"EVAL-ADIS-FX3 {fwid} board {self.board_serial or '?'}"[:255], self.unit_serial)
        if self.register_deltas:
            self.offset_registers = self.apply_register_deltas(board, self.register_deltas)
        self._lookahead.clear()
        board.start_burst()

    def apply_register_deltas(self, board: "FX3Board", deltas: dict) -> dict:
        """Add signed counts to the ADIS16405's offset registers (``benchtool device write-offsets``):
        read each, write the sum low byte then high byte (register write is byte-wise), read it back.
        A read-back that differs, or a sum outside the register's width, stops with one line."""
        out = {}
        model = self.device_info.sensor if self.device_info is not None else sensors.default()
        for name, delta in deltas.items():
            addr = model.offset_registers[name]
            bits = model.offset_register_bits(name)
            before = from_register(board.read_register(addr), bits)
            want = before + int(delta)
            try:
                word = to_register(want, bits)
            except ValueError as e:
                raise BenchtoolError(f"{self._where()}: {name} would be {want} counts: {e}; nothing more written") from e
            board.write_register_byte(addr, word & 0xFF)
            board.write_register_byte(addr + 1, word >> 8)
            back = from_register(board.read_register(addr), bits)
            if back != want:
                raise BenchtoolError(f"{self._where()}: {name} reads back {back} counts after writing {want}")
            out[name] = {"before": before, "written": want, "readback": back}
        return out

    def _drain(self, limit: int = 16, timeout_ms: int = 20) -> bytes:
        out = bytearray()
        for _ in range(limit):
            try:
                d = self.board.read_stream(self.packet_size, timeout_ms)
            except usb.core.USBTimeoutError:
                break
            except usb.core.USBError as e:
                if _is(e, _ERR_NODEV):
                    raise
                break
            out += d
            if len(d) < self.packet_size:
                break
        return bytes(out)

    # --- reading -----------------------------------------------------------------------------
    def _stall_message(self, idle_s: float) -> str:
        return (f"no data from {self._where()} for {idle_s:.1f} s (is the sensor powered and its data-ready "
                f"reaching the board? the firmware waits for data-ready without a timeout)")

    def _gone(self, e: BaseException) -> DeviceGone:
        n = self.samples_emitted + sum(len(p.words) for p in self._held) + sum(len(p.words) for p in self._lookahead)
        if _is(e, _ERR_NODEV):
            return DeviceGone(f"{self._where()} disconnected (no such device) after {n} samples; capture kept")
        return DeviceGone(f"USB error on {self._where()} after {n} samples: {_usb_reason(e)}; capture kept")

    def _poll(self) -> int:
        try:
            data = self.board.read_stream(self.packet_size, max(1, int(self.read_timeout_s * 1000)))
        except usb.core.USBTimeoutError:
            return 0
        except usb.core.USBError as e:
            if _is(e, _ERR_PIPE):
                return self._recover_stall(e)
            raise self._gone(e) from e
        t_us = self._clock() * 1e6
        self._data_since_recovery = True
        self._ingest(data, t_us)
        return len(data)

    def _recover_stall(self, e: BaseException) -> int:
        if not self._data_since_recovery:
            n = self.samples_emitted + sum(len(p.words) for p in self._held) + sum(len(p.words) for p in self._lookahead)
            raise DeviceGone(
                f"{self._where()}: the streaming endpoint 0x{STREAM_EP:02X} stalled (USB pipe error) again after "
                f"a clear-halt and stream restart: the board stopped streaming after {n} samples; power-cycle it; "
                f"capture kept", STATUS_ERROR) from e
        self._data_since_recovery = False
        self._note(f"{self._where()}: streaming endpoint stalled (USB pipe error); clearing it and restarting the stream")
        got = 0
        try:
            self.board.dev.clear_halt(STREAM_EP)
            try:
                self.board.stop_stream()
            except usb.core.USBError as e3:
                if _is(e3, _ERR_NODEV):
                    raise
            tail = self._drain(limit=32, timeout_ms=30)  # the firmware wraps up its last packet
            if tail:
                self._ingest(tail, self._clock() * 1e6)
                got = len(tail)
            if self._buf:  # a partial burst that will never be completed: the restart begins a new one
                self._note(f"{self._where()}: {len(self._buf)} bytes of an incomplete burst lost in the stall")
                self._stream_bytes -= len(self._buf)
                self._buf.clear()
            self.board.start_burst()
        except usb.core.USBError as e2:
            if _is(e2, _ERR_NODEV):
                raise self._gone(e2) from e2
        return got

    def _ingest(self, data: bytes, t_us: float) -> None:
        self._buf += data
        self._stream_bytes += len(data)
        n = len(self._buf) // BURST_BYTES
        if n:
            rec = np.frombuffer(bytes(self._buf[: n * BURST_BYTES]), dtype=np.uint8).reshape(n, BURST_BYTES)
            words = np.ascontiguousarray(rec[:, 2:]).view(">u2").astype(np.uint16)
            del self._buf[: n * BURST_BYTES]
        else:
            words = np.zeros((0, BRIDGE_WORDS), np.uint16)
        pkt = _Packet(self._stream_bytes / BURST_BYTES - 1.0, t_us, self._raw_next, words)
        self._raw_next += n
        if not self.pclock.ready:
            self.pclock.add(pkt.pos + self._gap_offset, t_us)
            self._held.append(pkt)
            if self.pclock.ready:
                held, self._held = self._held, []
                for p in held:
                    self._emit_packet(p, 0, add_point=False)
            return
        self._lookahead.append(pkt)
        if len(self._lookahead) >= self.gap_lookahead:
            self._confirm(self._detect_gap())

    def _detect_gap(self) -> int:
        """Lost samples just before the oldest pending packet (0 if none), from the arrival times of
        it and the ``gap_lookahead - 1`` packets after it."""
        c = self.pclock
        pk = list(self._lookahead)[: self.gap_lookahead]
        if len(pk) < 2 or c.b <= 0:
            return 0
        pos = np.array([p.pos for p in pk]) + self._gap_offset
        t = np.array([p.t_us for p in pk])
        r = t - c.at(pos)
        dur = np.diff(pos) * c.b
        normal_pace = bool(np.all(np.diff(t) > 0.5 * dur))
        step = float(np.median(r))
        if normal_pace and step > max(c.b, 3 * c.sigma) and float(r.min()) > 0.5 * c.b:
            return max(1, int(round(step / c.b)))
        return 0

    def _confirm(self, gap: int) -> None:
        self._emit_packet(self._lookahead.popleft(), gap)

    def _emit_packet(self, p: _Packet, gap: int, add_point: bool = True) -> None:
        if gap:
            self._gap_offset += gap
            self.gaps_inferred += gap
        if add_point:
            self.pclock.add(p.pos + self._gap_offset, p.t_us)
        n = len(p.words)
        if n == 0:
            self._carry_gap += gap  # a packet without a complete burst: the next sample carries it
            return
        gaps = np.zeros(n, dtype=np.int64)
        gaps[0] = gap + self._carry_gap
        self._carry_gap = 0
        k = np.arange(p.first, p.first + n, dtype=float) + self._gap_offset
        t = np.rint(self.pclock.at(k)).astype(np.int64)
        if self._last_t_emit is not None and t[0] <= self._last_t_emit:
            t = np.maximum(t, self._last_t_emit + 1 + np.arange(n))
        t = np.maximum.accumulate(t)
        self._last_t_emit = int(t[-1])
        self._emit_samples(p.words, t, gaps)

    def _finish(self) -> None:
        tail = b""
        if self.board is not None:
            try:
                self.board.stop_stream()
                tail = self._drain(limit=32, timeout_ms=30)  # the firmware wraps up its last packet
            except usb.core.USBError:
                tail = b""
        if tail:
            self._ingest(tail, self._clock() * 1e6)
        if self._held:
            held, self._held = self._held, []
            c = self.pclock
            if len(c.t) < 2 or c.b <= 0:
                period_us = 1e6 / (self.device_info.nominal_rate_hz if self.device_info else 819.2)
                c.b = period_us
                c.a = held[-1].t_us - period_us * (held[-1].pos + self._gap_offset)
                self._warn(f"{self._where()}: too little data to measure the sample rate; the timestamps of "
                           f"the last {sum(len(p.words) for p in held)} samples use the nominal rate")
            for p in held:
                self._emit_packet(p, 0, add_point=False)
        while self._lookahead:
            self._confirm(0)

    def _close(self) -> None:
        if self.board is not None:
            try:
                usb.util.dispose_resources(self.board.dev)
            except Exception:
                pass
