"""``benchtool import``: another IMU's (or tool's) recording as a capture that replays like ours.

Foreign data are not ADIS16405 words and are never quantised into our wire frames: the capture is a
session directory holding ``samples.npz`` (physical float64 arrays), ``meta.json`` (format
``benchtool.imported/1``, model, serial, the source files with their SHA-256, the mapping and the
units used) and an empty ``events.jsonl`` (:func:`benchtool.capture.write_imported`). ``replay``,
``report``, ``noise`` and ``inspect`` read it through :func:`benchtool.capture.open_capture`; its
batch is a :meth:`benchtool.batch.SampleBatch.from_physical`. Without a magnetometer the field reads
as zeros and the fit goes gravity only.

Inputs
    ``csv`` (default): delimited text (comma, semicolon, tab or spaces; detected unless
    ``--delimiter``), a header line or none (``--header auto`` takes the first line as a header when
    one of its fields is not a number), lines starting with ``#`` or ``%`` skipped, gzip / bzip2 / xz
    compressed files read as they are. ``--columns`` maps the fields
    ``t, gx, gy, gz, ax, ay, az [, mx, my, mz] [, temp]`` to column names (from the header) or
    0-based indices; without it the mapping is guessed from a header (``time``, ``gyro... x``,
    ``acc... x``, ``mag... x``, ``temp...``), and a unit in a header name (``(deg/s)``, ``(rad/s)``,
    ``(g)``, ``(m/s^2)``, ``(uT)``, ``(gauss)``, ``(ms)`` ...) is used where the option is left at its
    default. Units: gyro ``dps`` / ``rps`` / ``counts`` (``--gyro-scale`` °/s per count after
    subtracting ``--gyro-offset``), accel ``g`` / ``mps2`` / ``counts`` (``--accel-scale`` g per
    count), magnetometer ``gauss`` / ``ut`` / ``nt`` / ``counts`` (``--mag-scale`` gauss per count),
    temperature °C; time in ``s`` / ``ms`` / ``us`` / ``ns`` (``--time-unit``) or, without a time
    column, a fixed ``--rate``. Times are stored relative to the first sample (the original first
    time is in meta.json) and must increase strictly.

    ``imu_tk``: the two-file ``t x y z`` text format of imu_tk (``--format imu_tk ACC GYRO``; files
    whose names say ``acc`` and ``gyr`` are recognised in either order), whitespace separated, time
    in seconds shared by both files, values raw ADC counts (16-bit unsigned, mid-scale 32768) unless
    ``--gyro-unit rps`` / ``--accel-unit mps2`` say they are physical. Defaults for counts (those of
    imu_tk's Xsens MTi example, ``../shared/realdata/imu_tk_xsens``): gyro 1/4770 rad/s per count
    (:data:`IMU_TK_GYRO_LSB_PER_RPS`; the Xsens factory figures are 4758-4778), accel 1/414 m/s² per
    count (:data:`IMU_TK_ACCEL_LSB_PER_MPS2`; factory 413-415), both offset 32768 counts (an offset of
    0, the option's default, counts as not given: a 16-bit unsigned count is never centred on 0). The
    scale only needs to be roughly right: the fit finds the gyro's scale errors, the accelerometer's
    are calibrated from the rests, and both biases are fitted. A count at 0 or 65535 marks the sample
    saturated; the gyro range is the distance from the offset to the nearer rail.

    ``rosbag``, ``ulog``, ``dataflash``: ROS bags and MCAP files, PX4 ULog and ArduPilot DataFlash
    logs, read with the ecosystems' own libraries (:mod:`benchtool.imports`). Without ``--format``
    the format is told from the file name (.bag/.mcap/.db3 or a ROS 2 bag directory, .ulg, a .bin
    that starts with a DataFlash FMT message), else csv.

Errors (one line each, :class:`benchtool.BenchtoolError`): an empty file, no data lines, rows with
the wrong number of fields, a cell that is not a finite number (its line and column named), time that
does not increase (its line named), a mapping naming a missing column, a missing scale for counts,
imu_tk files whose timestamps differ.
"""

from __future__ import annotations

import bz2
import gzip
import hashlib
import lzma
import math
import os
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import BenchtoolError
from .imports import opt as _opt, sha256_of

G0 = 9.80665  # m/s^2 per g (standard gravity)
IMU_TK_GYRO_LSB_PER_RPS = 4770.0
IMU_TK_ACCEL_LSB_PER_MPS2 = 414.0
IMU_TK_OFFSET = 32768.0
IMU_TK_FULL_SCALE = 65535.0

FIELDS = ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "temp")
ALIASES = {"time": "t", "temperature": "temp", "temp_c": "temp"}
GYRO_UNITS = {"dps": 1.0, "deg/s": 1.0, "rps": 180.0 / math.pi, "rad/s": 180.0 / math.pi}
ACCEL_UNITS = {"g": 1.0, "mps2": 1.0 / G0, "m/s2": 1.0 / G0, "m/s^2": 1.0 / G0}
MAG_UNITS = {"gauss": 1.0, "ut": 0.01, "nt": 1e-5, "mgauss": 1e-3, "t": 1e4}
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
DEFAULT_UNITS = {"gyro": "dps", "accel": "g", "mag": "gauss", "time": "s"}


# --- reading text ----------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    return sha256_of(path)[0]


def _check_file(p: Path) -> None:
    if not p.exists():
        raise BenchtoolError(f"no such file: {p}")
    if p.is_dir():
        raise BenchtoolError(f"{p} is a directory, not a recording file")


_COMPRESSIONS = (("gzip", b"\x1f\x8b", gzip), ("bzip2", b"BZh", bz2), ("xz", b"\xfd7zXZ\x00", lzma))


def _compression(head: bytes):
    """``(name, module)`` of the compression a file's first bytes show (gzip, bzip2, xz; each
    module has ``decompress`` and ``open``), or ``(None, None)``."""
    for name, magic, mod in _COMPRESSIONS:
        if head[:len(magic)] == magic:
            return name, mod
    return None, None


def _binary_error(p: Path) -> BenchtoolError:
    return BenchtoolError(f"{p} is not a text file (binary data; a .npz/.mat/.bag recording must be "
                          "exported to CSV or text first)")


def read_text(path: str | os.PathLike) -> tuple[str, dict]:
    """The text of a (possibly gzip/bzip2/xz compressed) file and facts about it (path, sha256 of
    the bytes as stored and, when compressed, of the uncompressed data)."""
    p = Path(path)
    _check_file(p)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise BenchtoolError(f"cannot read {p}: {e.strerror or e}") from e
    info = {"path": str(p.resolve()), "bytes": len(raw), "sha256": hashlib.sha256(raw).hexdigest()}
    if not raw:
        raise BenchtoolError(f"{p} is empty")
    comp, mod = _compression(raw)
    if comp is not None:
        try:
            raw = mod.decompress(raw)
        except (OSError, EOFError, zlib.error, lzma.LZMAError, ValueError) as e:
            raise BenchtoolError(f"{p} looks {comp}-compressed but cannot be decompressed ({e})") from e
        info["compression"] = comp
        info["sha256_uncompressed"] = hashlib.sha256(raw).hexdigest()
        if not raw:
            raise BenchtoolError(f"{p} is empty (after {comp} decompression)")
    if b"\x00" in raw[:65536]:
        raise _binary_error(p)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text, info


@dataclass
class Table:
    """Numeric columns of one text file."""

    path: str
    data: np.ndarray  # (rows, columns) float64
    header: list | None
    lines: np.ndarray  # (rows,) 1-based line number of each row in the file
    delimiter: str | None  # None: whitespace
    info: dict = field(default_factory=dict)

    @property
    def ncols(self) -> int:
        return int(self.data.shape[1])

    def col_name(self, j: int) -> str:
        if self.header is not None and j < len(self.header):
            return f"{j} ('{self.header[j]}')"
        return str(j)


_NUM_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _is_number(s: str) -> bool:
    s = s.strip()
    if _NUM_RE.match(s):
        return True
    return s.lower() in ("nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity")


def _split(line: str, delim: str | None) -> list[str]:
    if delim is None:
        return line.split()
    parts = [c.strip() for c in line.split(delim)]
    if parts and parts[-1] == "" and len(parts) > 1:  # a trailing delimiter
        parts = parts[:-1]
    return parts


def _detect_delimiter(lines: list[str]) -> str | None:
    sample = lines[:20]
    for d in (",", ";", "\t", "|"):
        counts = [ln.count(d) for ln in sample]
        if counts and min(counts) > 0:
            return d
    return None


def _parse_delimiter(d: str | None) -> str | None:
    if d is None:
        return None
    low = d.lower()
    if low in ("space", "spaces", "whitespace", "ws", " "):
        return None
    if low in ("tab", "\\t", "\t"):
        return "\t"
    if low in ("comma",):
        return ","
    if low in ("semicolon",):
        return ";"
    if len(d) != 1:
        raise BenchtoolError(f"--delimiter must be one character (or 'tab', 'space'), not {d!r}")
    return d


CSV_CHUNK_LINES = 200_000  # lines parsed at a time: the text is never held whole
_READ_BYTES = 1 << 22  # bytes read at a time


def _text_chunks(path, info: dict, encoding: str = "utf-8-sig"):
    """The lines of a (possibly gzip/bzip2/xz compressed) text file, ``CSV_CHUNK_LINES`` at a
    time, read as a stream (the same lines and numbering as ``str.splitlines`` of the whole text,
    decoded as ``encoding``: a UnicodeDecodeError escapes); fills ``info`` with the SHA-256 of the bytes as
    stored and, when compressed, of the uncompressed data."""
    import codecs

    p = Path(path)
    _check_file(p)
    try:
        digest, size = sha256_of(p)
        with open(p, "rb") as fh:
            head = fh.read(6)
    except OSError as e:
        raise BenchtoolError(f"cannot read {p}: {e.strerror or e}") from e
    info.update(path=str(p.resolve()), bytes=size, sha256=digest)
    if not size:
        raise BenchtoolError(f"{p} is empty")
    comp, mod = _compression(head)
    opener = open if mod is None else mod.open
    if comp is not None:
        info["compression"] = comp
    h = hashlib.sha256()
    dec = codecs.getincrementaldecoder(encoding)()
    carry, lines, first, total = "", [], True, 0
    with opener(p, "rb") as fh:
        while True:
            try:
                raw = fh.read(_READ_BYTES)
            except (OSError, EOFError, zlib.error, lzma.LZMAError, ValueError) as e:
                if comp is None:
                    raise BenchtoolError(f"cannot read {p}: {getattr(e, 'strerror', None) or e}") from e
                raise BenchtoolError(f"{p} looks {comp}-compressed but cannot be decompressed ({e})") from e
            if first:
                if comp is not None and not raw:
                    raise BenchtoolError(f"{p} is empty (after {comp} decompression)")
                if b"\x00" in raw[:65536]:
                    raise _binary_error(p)
                first = False
            h.update(raw)
            total += len(raw)
            text = carry + dec.decode(raw, final=not raw)
            pieces = text.splitlines(keepends=True)
            carry = ""
            if raw and pieces and (pieces[-1] == pieces[-1].rstrip("\r\n\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029")
                                   or pieces[-1].endswith("\r")):
                carry = pieces.pop()  # a partial line (or a \r its \n may follow)
            lines.extend(x.rstrip("\r\n\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029") if x[-1:] in
                         "\r\n\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029" else x for x in pieces)
            if len(lines) >= CSV_CHUNK_LINES or not raw:
                yield lines
                lines = []
            if not raw:
                break
    if comp is not None:
        info["sha256_uncompressed"] = h.hexdigest()


def read_table(path, *, delimiter: str | None = None, header: str = "auto", fmt_hint: str = "") -> Table:
    """Parse a delimited text file into numbers, with one clear error per problem. The file is read
    and parsed ``CSV_CHUNK_LINES`` lines at a time (the numbers are held, never the text)."""
    name = Path(path).name
    if header not in ("yes", "no", "auto"):
        raise BenchtoolError(f"--header must be auto, yes or no, not {header!r}")
    for encoding in ("utf-8-sig", "latin-1"):  # UTF-8, else the whole file again as Latin-1
        try:
            return _read_table(path, name, delimiter, header, encoding)
        except UnicodeDecodeError:
            continue
    raise AssertionError("latin-1 decodes any bytes")


def _read_table(path, name, delimiter, header, encoding) -> Table:
    info: dict = {}
    delim = hdr = ncol = None
    started = False
    datas, linenos = [], []
    base = 0
    pending: list = []  # kept (lineno, line) before the delimiter and header are known
    for lines in _text_chunks(path, info, encoding):
        keep = [(base + i + 1, ln) for i, ln in enumerate(lines)
                if ln.strip() and not ln.lstrip().startswith(("#", "%", "//"))]
        base += len(lines)
        if not started:
            pending.extend(keep)
            if len(pending) < 20 and len(lines) >= CSV_CHUNK_LINES:
                continue
            keep, pending = pending, []
            if not keep:
                continue
            delim = _parse_delimiter(delimiter) if delimiter is not None else \
                _detect_delimiter([ln for _, ln in keep])
            first = _split(keep[0][1], delim)
            has_header = header == "yes" or (header == "auto" and any(not _is_number(c) for c in first))
            if has_header:
                hdr = [c.strip().strip('"').strip("'") for c in first]
                keep = keep[1:]
            ncol = len(hdr) if hdr is not None else len(_split(keep[0][1], delim))
            started = True
        if keep:
            lineno = np.array([k for k, _ in keep], dtype=np.int64)
            body = [ln for _, ln in keep]
            del keep
            datas.append(_parse_chunk(name, body, lineno, delim, ncol, hdr))
            linenos.append(lineno)
    if not started:
        raise BenchtoolError(f"{name} holds no data lines (only blank or comment lines)")
    if not datas:
        raise BenchtoolError(f"{name} has a header line but no data lines")
    data = datas[0] if len(datas) == 1 else np.concatenate(datas)
    del datas
    lineno = linenos[0] if len(linenos) == 1 else np.concatenate(linenos)
    info["rows"] = int(data.shape[0])
    return Table(str(path), data, hdr, lineno, delim, info)


def _parse_chunk(name, body, lineno, delim, ncol, hdr) -> np.ndarray:
    data = None
    try:
        data = np.loadtxt(body, delimiter=delim, ndmin=2, dtype=np.float64, comments=None, quotechar='"')
    except (ValueError, IndexError):
        data = None
    if data is None or data.shape[1] != ncol or data.shape[0] != len(body):
        data = _slow_parse(name, body, lineno, delim, ncol, hdr)
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        cell = _split(body[r], delim)[c] if c < len(_split(body[r], delim)) else "?"
        raise BenchtoolError(f"{name} line {lineno[r]}, column {c + 1}{_hname(hdr, c)}: {cell!r} is not a finite number")
    return data


def _hname(hdr, c) -> str:
    return f" ('{hdr[c]}')" if hdr is not None and c < len(hdr) else ""


def _slow_parse(name, body, lineno, delim, ncol, hdr) -> np.ndarray:
    """Row by row, to name the first bad line and cell (only when the fast parse failed)."""
    out = np.empty((len(body), ncol))
    what = "the header" if hdr is not None else "the first line"
    for r, ln in enumerate(body):
        cells = _split(ln, delim)
        if len(cells) != ncol:
            sep = "whitespace" if delim is None else repr(delim)
            raise BenchtoolError(f"{name} line {lineno[r]} has {len(cells)} fields, {what} has {ncol} "
                                 f"(separator {sep})")
        for c, cell in enumerate(cells):
            s = cell.strip().strip('"')
            try:
                v = float(s)
            except ValueError:
                raise BenchtoolError(f"{name} line {lineno[r]}, column {c + 1}{_hname(hdr, c)}: {cell!r} is not a number"
                                     + (" (a decimal comma? benchtool reads decimal points only)"
                                        if re.fullmatch(r"[+-]?\d+,\d+", s) else "")
                                     ) from None
            out[r, c] = v
    return out


# --- column mapping ------------------------------------------------------------------------------


def parse_mapping(spec: str) -> dict:
    """``'t=0,gx=1,...'`` -> {field: name or index}."""
    out: dict = {}
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise BenchtoolError(f"--columns entry {part!r} is not FIELD=COLUMN (fields: {', '.join(FIELDS)})")
        k, v = (x.strip() for x in part.split("=", 1))
        k = ALIASES.get(k.lower(), k.lower())
        if k not in FIELDS:
            raise BenchtoolError(f"--columns: unknown field {k!r} (fields: {', '.join(FIELDS)})")
        if k in out:
            raise BenchtoolError(f"--columns names field {k!r} twice")
        if not v:
            raise BenchtoolError(f"--columns: no column given for {k!r}")
        out[k] = int(v) if re.fullmatch(r"\d+", v) else v
    return out


def _norm(h: str) -> str:
    return re.sub(r"[^a-z0-9]+", " ", h.lower()).strip()


_UNIT_RE = re.compile(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]")


def header_unit(h: str) -> str | None:
    """A unit named in a header cell, e.g. 'Gyroscope X (deg/s)' -> 'deg/s' (normalised)."""
    m = _UNIT_RE.search(h)
    if not m:
        return None
    u = m.group(1).strip().lower().replace("µ", "u").replace("μ", "u").replace("²", "^2").replace(" ", "")
    table = {"deg/s": "dps", "dps": "dps", "°/s": "dps", "degrees/s": "dps", "rad/s": "rps", "rps": "rps",
             "g": "g", "m/s^2": "mps2", "m/s2": "mps2", "mps2": "mps2", "ms^-2": "mps2",
             "ut": "ut", "microtesla": "ut", "nt": "nt", "gauss": "gauss", "ga": "gauss", "mgauss": "mgauss",
             "mg": None, "s": "s", "sec": "s", "ms": "ms", "us": "us", "ns": "ns",
             "c": "c", "°c": "c", "degc": "c"}
    return table.get(u)


def guess_mapping(hdr: list) -> dict:
    """Column mapping from header names; {} for what cannot be told."""
    out: dict = {}
    norm = [_norm(_UNIT_RE.sub("", h)) for h in hdr]

    def axis_of(n: str) -> str | None:
        m = re.search(r"(?:^|\s|_)([xyz])$", n) or re.search(r"([xyz])$", n)
        return m.group(1) if m else None

    for j, n in enumerate(norm):
        if not n:
            continue
        words = n.split()
        if "t" not in out and (n in ("t", "time", "timestamp", "ts", "t s", "time s", "stamp", "times")
                               or words[0] in ("time", "timestamp")):
            out["t"] = j
            continue
        ax = axis_of(n)
        if ax is None:
            if "temp" not in out and words[0].startswith("temp"):
                out["temp"] = j
            continue
        stem = n[:-1].strip()
        if stem.startswith(("gyr", "angular", "omega", "w ")) or stem in ("w", "g", "gyro", "rate"):
            key = "g" + ax
        elif stem.startswith(("acc", "lin")) or stem in ("a", "f"):
            key = "a" + ax
        elif stem.startswith("mag") or stem in ("m", "b", "compass"):
            key = "m" + ax
        else:
            continue
        out.setdefault(key, j)
    return out


def resolve_mapping(tab: Table, spec: dict) -> dict:
    """{field: column index}, checked against the table."""
    name = Path(tab.path).name
    out = {}
    for k, v in spec.items():
        if isinstance(v, int):
            if v >= tab.ncols:
                raise BenchtoolError(f"--columns maps {k} to column {v}, but {name} has {tab.ncols} columns "
                                     f"(0..{tab.ncols - 1})")
            out[k] = v
        else:
            if tab.header is None:
                raise BenchtoolError(f"--columns maps {k} to the name {v!r}, but {name} has no header line "
                                     "(use 0-based column numbers)")
            hits = [j for j, h in enumerate(tab.header) if h == v] or \
                   [j for j, h in enumerate(tab.header) if h.strip().lower() == v.strip().lower()]
            if not hits:
                shown = ", ".join(repr(h) for h in tab.header[:12]) + (" ..." if len(tab.header) > 12 else "")
                raise BenchtoolError(f"--columns maps {k} to {v!r}, which is not a column of {name} (columns: {shown})")
            out[k] = hits[0]
    return out


# --- the import ------------------------------------------------------------------------------------


@dataclass
class Imported:
    """Physical arrays of a recording and how they were obtained."""

    t_s: np.ndarray
    gyro_dps: np.ndarray
    accel_g: np.ndarray
    mag_gauss: np.ndarray | None
    temp_c: np.ndarray | None
    saturated: np.ndarray | None
    meta: dict

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])

    def batch(self):
        from .batch import SampleBatch

        rng = self.meta.get("gyro_range_dps")
        return SampleBatch.from_physical(self.t_s, self.gyro_dps, self.accel_g, self.mag_gauss, self.temp_c,
                                         gyro_range_dps=float(rng) if rng is not None else math.inf,
                                         saturated=self.saturated)

    def arrays(self) -> dict:
        d = {"t_s": self.t_s, "gyro_dps": self.gyro_dps, "accel_g": self.accel_g}
        if self.mag_gauss is not None:
            d["mag_gauss"] = self.mag_gauss
        if self.temp_c is not None:
            d["temp_c"] = self.temp_c
        if self.saturated is not None and self.saturated.any():
            d["saturated"] = self.saturated
        return d


def _unit(kind: str, given: str | None, from_header: str | None, notes: list) -> str:
    """The unit to use: the option if given (not its default), else a unit in the header, else the default."""
    default = DEFAULT_UNITS[kind]
    g = (given or default).lower().replace("µ", "u")
    if from_header and g == default and from_header != default:
        notes.append(f"{kind} unit {from_header} taken from the header")
        return from_header
    if from_header and g != from_header and g != "counts" and from_header != default:
        notes.append(f"{kind} unit {g} from the option, although the header says {from_header}")
    return g


def _times(tab: Table, col: int | None, unit: str, rate: float | None, n: int, name: str) -> tuple[np.ndarray, dict]:
    if col is None:
        if rate is None:
            raise BenchtoolError(f"{name}: no time column (map t=COLUMN in --columns) and no --rate HZ")
        if not (rate > 0 and math.isfinite(rate)):
            raise BenchtoolError(f"--rate must be a positive number of Hz, not {rate}")
        return np.arange(n) / float(rate), {"time": f"fixed rate {rate:g} Hz"}
    if rate is not None:
        raise BenchtoolError("give either a time column or --rate, not both")
    if unit not in TIME_UNITS:
        raise BenchtoolError(f"--time-unit must be one of {', '.join(TIME_UNITS)}, not {unit!r}")
    raw = tab.data[:, col]
    d = np.diff(raw)
    if d.size and not np.all(d > 0):
        i = int(np.flatnonzero(d <= 0)[0])
        how = "repeats" if d[i] == 0 else "goes backwards"
        raise BenchtoolError(f"{name} line {tab.lines[i + 1]}: time {how} ({raw[i + 1]:.9g} after {raw[i]:.9g} "
                             f"in column {tab.col_name(col)}); the samples must be in time order")
    t = (raw - raw[0]) * TIME_UNITS[unit]
    return t, {"time": f"column {tab.col_name(col)} in {unit}", "t0_source": float(raw[0])}


def _convert(x: np.ndarray, kind: str, unit: str, scale: float | None, offset: float | None, what: str) -> np.ndarray:
    units = {"gyro": GYRO_UNITS, "accel": ACCEL_UNITS, "mag": MAG_UNITS}[kind]
    opt = {"gyro": "--gyro-scale", "accel": "--accel-scale", "mag": "--mag-scale"}[kind]
    phys = {"gyro": "°/s", "accel": "g", "mag": "gauss"}[kind]
    if unit == "counts":
        if scale is None:
            raise BenchtoolError(f"{what} in counts needs {opt} ({phys} per count)")
        if not (math.isfinite(scale) and scale != 0):
            raise BenchtoolError(f"{opt} must be a finite non-zero number, not {scale}")
        return (x - (offset or 0.0)) * scale
    if unit not in units:
        raise BenchtoolError(f"unknown {kind} unit {unit!r} (choose from {', '.join(list(units) + ['counts'])})")
    if scale is not None:
        raise BenchtoolError(f"{opt} only applies to --{kind}-unit counts")
    return x * units[unit]


def import_csv(path, args) -> Imported:
    tab = read_table(path, delimiter=_opt(args, "delimiter"), header=_opt(args, "header", "auto"))
    name = Path(path).name
    notes: list = []
    if _opt(args, "columns"):
        spec = parse_mapping(args.columns)
    elif tab.header is not None:
        spec = guess_mapping(tab.header)
        miss = [k for k in ("gx", "gy", "gz", "ax", "ay", "az") if k not in spec]
        if miss:
            raise BenchtoolError(f"cannot tell the columns of {name} from its header (no {', '.join(miss)}); "
                                 "pass --columns 't=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6' (names or 0-based indices)")
        notes.append("column mapping guessed from the header")
    else:
        raise BenchtoolError(f"{name} has no header to take the columns from: pass --columns "
                             "'t=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6[,mx=7,my=8,mz=9][,temp=10]' (0-based indices)")
    cols = resolve_mapping(tab, spec)
    for need in (("gx", "gy", "gz"), ("ax", "ay", "az")):
        miss = [k for k in need if k not in cols]
        if miss:
            raise BenchtoolError(f"--columns has no {', '.join(miss)} (the gyro and accelerometer need all three axes)")
    mag_keys = [k for k in ("mx", "my", "mz") if k in cols]
    if mag_keys and len(mag_keys) != 3:
        raise BenchtoolError(f"--columns maps {', '.join(mag_keys)} only: a magnetometer needs mx, my and mz")
    used = {}
    for k, j in cols.items():
        if j in used:
            raise BenchtoolError(f"--columns maps both {used[j]} and {k} to column {tab.col_name(j)}")
        used[j] = k
    hu = lambda k: header_unit(tab.header[cols[k]]) if tab.header is not None and k in cols else None  # noqa: E731
    gu = _unit("gyro", _opt(args, "gyro_unit"), hu("gx"), notes)
    au = _unit("accel", _opt(args, "accel_unit"), hu("ax"), notes)
    mu = _unit("mag", _opt(args, "mag_unit"), hu("mx"), notes) if mag_keys else None
    tu = _unit("time", _opt(args, "time_unit"), hu("t"), notes) if "t" in cols else None
    n = tab.data.shape[0]
    if n < 2:
        raise BenchtoolError(f"{name} holds {n} data line(s): too short for a recording")
    t, tinfo = _times(tab, cols.get("t"), tu or "s", _opt(args, "rate"), n, name)
    D = tab.data
    pick = lambda ks: D[:, [cols[k] for k in ks]]  # noqa: E731
    gyro = _convert(pick(("gx", "gy", "gz")), "gyro", gu, _opt(args, "gyro_scale"), _opt(args, "gyro_offset", 0.0), "the gyro")
    accel = _convert(pick(("ax", "ay", "az")), "accel", au, _opt(args, "accel_scale"), _opt(args, "accel_offset", 0.0),
                     "the accelerometer")
    mag = _convert(pick(("mx", "my", "mz")), "mag", mu, _opt(args, "mag_scale"), _opt(args, "mag_offset", 0.0),
                   "the magnetometer") if mag_keys else None
    temp = D[:, cols["temp"]].astype(float) if "temp" in cols else None
    src = dict(tab.info, role="imu", rows=n)
    mapping = {k: (tab.header[j] if tab.header is not None else j) for k, j in cols.items()}
    meta = {"source_format": "csv", "sources": [src], "mapping": mapping,
            "mapping_indices": {k: int(j) for k, j in cols.items()},
            "units": {"gyro": gu, "accel": au, "mag": mu, "temp": "c" if temp is not None else None, **tinfo},
            "scales": {"gyro": _opt(args, "gyro_scale"), "accel": _opt(args, "accel_scale"), "mag": _opt(args, "mag_scale"),
                       "gyro_offset": _opt(args, "gyro_offset", 0.0), "accel_offset": _opt(args, "accel_offset", 0.0)},
            "delimiter": tab.delimiter or "whitespace", "header": tab.header, "gyro_range_dps": None, "notes": notes}
    return Imported(t, gyro, accel, mag, temp, None, meta)


def _imu_tk_roles(paths: list) -> tuple:
    if len(paths) != 2:
        raise BenchtoolError(f"--format imu_tk takes two files, the accelerometer's and the gyro's (ACC GYRO), "
                             f"not {len(paths)}")
    a, g = paths
    na, ng = Path(a).name.lower(), Path(g).name.lower()
    if ("gyr" in na or "omega" in na) and ("acc" in ng or "alpha" in ng):
        return g, a, "by file name"
    return a, g, "in the order given (ACC GYRO)"


def import_imu_tk(paths: list, args) -> Imported:
    pa, pg, how = _imu_tk_roles(paths)
    tabs = {}
    for role, p in (("accel", pa), ("gyro", pg)):
        tab = read_table(p, delimiter=None, header=_opt(args, "header", "auto"))
        if tab.ncols != 4:
            raise BenchtoolError(f"{Path(p).name} has {tab.ncols} columns; imu_tk's format is 4 (t x y z)")
        tabs[role] = tab
    ta, tg = tabs["accel"], tabs["gyro"]
    na, ng = ta.data.shape[0], tg.data.shape[0]
    if na != ng:
        raise BenchtoolError(f"{Path(pa).name} has {na} rows and {Path(pg).name} {ng}: imu_tk's accelerometer and "
                             "gyro files share their timestamps (one row per sample in both)")
    dtm = np.abs(ta.data[:, 0] - tg.data[:, 0])
    if dtm.size and dtm.max() > 1e-6 * max(1.0, float(np.abs(tg.data[:, 0]).max())):
        i = int(np.argmax(dtm > 1e-6 * max(1.0, float(np.abs(tg.data[:, 0]).max()))))
        raise BenchtoolError(f"the timestamps of {Path(pa).name} and {Path(pg).name} differ at row {i + 1} "
                             f"({ta.data[i, 0]:.9g} vs {tg.data[i, 0]:.9g} s): imu_tk's files share their timestamps")
    if ng < 2:
        raise BenchtoolError(f"{Path(pg).name} holds {ng} data line(s): too short for a recording")
    notes = [f"accelerometer and gyro files assigned {how}"]
    t, tinfo = _times(tg, 0, (_opt(args, "time_unit", "s")), None, ng, Path(pg).name)

    def conv(kind: str, x: np.ndarray, unit_opt: str | None, scale: float | None, offset: float | None):
        default = DEFAULT_UNITS[kind]
        unit = (unit_opt or default).lower()
        if unit == default:  # the option's default: imu_tk files hold counts
            unit = "counts"
        if unit != "counts":
            return _convert(x, kind, unit, scale, None, f"the {kind}"), unit, None, None, None
        if scale is None:
            scale = (180.0 / math.pi / IMU_TK_GYRO_LSB_PER_RPS) if kind == "gyro" else 1.0 / (IMU_TK_ACCEL_LSB_PER_MPS2 * G0)
            notes.append(f"{kind} scale {scale:.6g} {'°/s' if kind == 'gyro' else 'g'} per count (imu_tk Xsens default)")
        if not offset:
            offset = IMU_TK_OFFSET
        sat = (x <= 0.0).any(axis=1) | (x >= IMU_TK_FULL_SCALE).any(axis=1)
        rng = min(offset, IMU_TK_FULL_SCALE - offset) * abs(scale)
        return _convert(x, kind, "counts", scale, offset, f"the {kind}"), "counts", scale, offset, (sat, rng)

    gyro, gu, gs, go, gsat = conv("gyro", tg.data[:, 1:4], _opt(args, "gyro_unit"), _opt(args, "gyro_scale"),
                                  _opt(args, "gyro_offset"))
    accel, au, as_, ao, asat = conv("accel", ta.data[:, 1:4], _opt(args, "accel_unit"), _opt(args, "accel_scale"),
                                    _opt(args, "accel_offset"))
    sat = None
    rng = None
    if gsat is not None:
        sat, rng = gsat
    if asat is not None:
        sat = asat[0] if sat is None else (sat | asat[0])
    meta = {"source_format": "imu_tk",
            "sources": [dict(ta.info, role="accel", rows=na), dict(tg.info, role="gyro", rows=ng)],
            "mapping": {"t": "column 0 of both files", "gyro": "columns 1-3 of the gyro file",
                        "accel": "columns 1-3 of the accelerometer file"},
            "units": {"gyro": gu, "accel": au, "mag": None, "temp": None, **tinfo},
            "scales": {"gyro": gs, "accel": as_, "gyro_offset": go, "accel_offset": ao},
            "gyro_range_dps": rng, "notes": notes}
    return Imported(t, gyro, accel, None, None, sat, meta)


# the ecosystems' recordings, each read with its own library (benchtool.imports)
ECOSYSTEM_FORMATS = {"rosbag": ("benchtool.imports.rosbag", "import_rosbag"),
                     "ulog": ("benchtool.imports.ulog", "import_ulog"),
                     "dataflash": ("benchtool.imports.dataflash", "import_dataflash")}


def guess_format(inputs: list) -> str:
    """The input format from the file name when ``--format`` is not given: .bag/.mcap/.db3 or a
    ROS 2 bag directory -> rosbag, .ulg -> ulog, a .bin/.log that starts like a DataFlash log ->
    dataflash; else csv."""
    if len(inputs) == 1:
        p = Path(inputs[0])
        suf = p.suffix.lower()
        if suf in (".bag", ".mcap", ".db3") or (p.is_dir() and (p / "metadata.yaml").is_file()):
            return "rosbag"
        if suf == ".ulg":
            return "ulog"
        if suf in (".bin", ".log") and p.is_file():
            with open(p, "rb") as f:
                head = f.read(3)
            if head[:2] == b"\xa3\x95" and head[2:3] == b"\x80":  # the DataFlash FMT message header
                return "dataflash"
    return "csv"


def load(inputs: list, args) -> Imported:
    """Read the input files into physical arrays (no capture written)."""
    fmt = _opt(args, "format") or guess_format(inputs)
    if fmt == "imu_tk":
        return import_imu_tk(list(inputs), args)
    if fmt in ECOSYSTEM_FORMATS:
        import importlib

        mod, fn = ECOSYSTEM_FORMATS[fmt]
        return getattr(importlib.import_module(mod), fn)(list(inputs), args)
    if fmt != "csv":
        raise BenchtoolError(f"unknown input format {fmt!r} (csv, imu_tk, {', '.join(ECOSYSTEM_FORMATS)})")
    if len(inputs) != 1:
        raise BenchtoolError(f"--format csv takes one file (all columns in it), not {len(inputs)}; "
                             "imu_tk's two files need --format imu_tk")
    return import_csv(inputs[0], args)


def default_serial(imp: Imported, model: str) -> str:
    """A serial for a unit whose recording names none: the model and the first source's hash."""
    from .profiles import validate_serial

    base = re.sub(r"[^A-Za-z0-9._-]+", "-", model or "imported").strip("-.") or "imported"
    s = f"{base[:48]}-{imp.meta['sources'][0]['sha256'][:8]}"
    return validate_serial(s)


def import_recording(inputs: list, out, args) -> tuple[Path, Imported]:
    """Read the inputs and write the capture directory ``out`` (atomically)."""
    from .capture import write_imported
    from .profiles import validate_serial

    imp = load(inputs, args)
    model = _opt(args, "model", "imported") or "imported"
    serial = _opt(args, "serial")
    serial = validate_serial(serial) if serial else default_serial(imp, model)
    dt = np.diff(imp.t_s)
    md = dict(imp.meta)
    md.update(model=model, serial=serial, samples=imp.n, duration_s=float(imp.t_s[-1] - imp.t_s[0]),
              rate_hz=float(1.0 / np.median(dt)) if dt.size else None, has_mag=imp.mag_gauss is not None,
              has_temp=imp.temp_c is not None, procedure="imported recording")
    rng = md.get("gyro_range_dps")
    md["device"] = {"model": model, "serial": serial, "source": "imported", "prod_id": "n/a",
                    "firmware": "n/a", "gyro_range_dps": round(rng, 3) if rng is not None else "unknown"}
    imp.meta = md
    return write_imported(out, imp.arrays(), md, []), imp


def cli_import(args) -> int:
    out, imp = import_recording(list(args.inputs), args.out, args)
    m = imp.meta
    srcs = ", ".join(Path(s["path"]).name for s in m["sources"])
    print(f"imported {imp.n} samples ({m['duration_s']:.1f} s at {m['rate_hz']:.2f} Hz) from {srcs} -> {out}/")
    print(f"unit {m['model']} serial {m['serial']}; gyro {m['units']['gyro']}, accel {m['units']['accel']}, "
          + (f"magnetometer {m['units']['mag']}" if imp.mag_gauss is not None else "no magnetometer (fits go gravity only)")
          + (", temperature" if imp.temp_c is not None else ", no temperature"))
    if imp.saturated is not None and imp.saturated.any():
        print(f"warning: {int(imp.saturated.sum())} samples at a count rail (saturated)")
    for note in m.get("notes", []):
        print(f"note: {note}")
    print(f"fit it with: benchtool replay {out}")
    return 0
