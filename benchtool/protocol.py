"""The bench bridge's wire protocol: frames, CRC, and the decoder (see docs/protocol.md).

A frame is ``A5 5A | type u8 | len u8 | payload | crc u16``, big-endian, the CRC being
CRC-16/CCITT-FALSE over type, len and payload. Types: 0x01 SAMPLE (30 bytes: seq u16, t_us u32,
12 burst words), 0x02 INFO (register values, firmware id, unit serial); any other type is skipped
by its length.

One implementation of the framing rules, :func:`scan`, is vectorised with numpy. Both decoder forms
use it: :class:`Decoder` (incremental, for live streams: feed it chunks as they arrive) and
:func:`decode_bytes` / :func:`decode_file` (bulk, for replays), which are a Decoder fed the whole
input. The rules: at each position, a sync word whose complete frame passes its CRC is a frame and
decoding continues after it; anything else (garbage, a false sync, a corrupted frame) advances one
byte. So a corrupted frame never hides the good frame after it.
"""

from __future__ import annotations

import binascii
import os
import struct
from dataclasses import dataclass, field, fields

import numpy as np

from .batch import SampleBatch
from . import sensors
from .sensors.model import BRIDGE_WORDS, DeviceInfo

SYNC = b"\xa5\x5a"
SYNC0, SYNC1 = 0xA5, 0x5A
TYPE_SAMPLE = 0x01
TYPE_INFO = 0x02
SAMPLE_LEN = 30
OVERHEAD = 6  # sync (2) + type (1) + len (1) + crc (2)
SAMPLE_FRAME_BYTES = SAMPLE_LEN + OVERHEAD
MAX_FRAME_BYTES = 255 + OVERHEAD
_DEFAULT_INFO = sensors.default().default_info  # a capture without INFO frames: the default model's


# --- CRC-16/CCITT-FALSE ------------------------------------------------------------------------

def _make_table() -> np.ndarray:
    t = np.zeros(256, dtype=np.int32)
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        t[i] = c & 0xFFFF
    return t


CRC_TABLE = _make_table()
_CRC_TABLE_LIST = CRC_TABLE.tolist()


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)."""
    t = _CRC_TABLE_LIST
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ t[((crc >> 8) ^ b) & 0xFF]
    return crc


def _make_table16() -> np.ndarray:
    # The register after shifting 16 zero bits through it from state v: two bytes per lookup.
    t8 = CRC_TABLE
    v = np.arange(65536, dtype=np.int32)
    for _ in range(2):
        v = ((v << 8) & 0xFFFF) ^ t8[v >> 8]
    return v.astype(np.uint16)


CRC_TABLE16 = _make_table16()


def crc16_rows(rows: np.ndarray) -> np.ndarray:
    """CRC of each row of a (K, M) uint8 array, vectorised over rows (two bytes per step)."""
    k, m = rows.shape
    crc = np.full(k, 0xFFFF, dtype=np.uint16)
    if m >= 2:
        pairs = np.ascontiguousarray(rows[:, : m - (m % 2)]).view(">u2")
        for j in range(pairs.shape[1]):
            crc = CRC_TABLE16[crc ^ pairs[:, j]]
    if m % 2:
        c = crc.astype(np.int32)
        crc = (((c << 8) & 0xFFFF) ^ CRC_TABLE[(c >> 8) ^ rows[:, -1]]).astype(np.uint16)
    return crc


def _bswap16(x: np.ndarray) -> np.ndarray:
    return ((x >> 8) | (x << 8)).astype(np.uint16)


# The same two-bytes-per-step CRC on byte-swapped registers: the wire's big-endian byte pairs
# read as little-endian uint16 words (no byte shuffling of the input) index this table.
# T16_LE[k] = bswap(CRC_TABLE16[bswap(k)]), so swapped(crc) -> T16_LE[swapped(crc) ^ word_le].
CRC_TABLE16_LE = _bswap16(CRC_TABLE16[_bswap16(np.arange(65536, dtype=np.uint16))])
_CRC_ROWS_BLOCK = 1 << 14  # frames per block: a block's columns, register and table stay in L2
_FEW_OTHER = 4096  # up to this many candidates of other lengths: checked one by one


def _crc16_le_words(rows: np.ndarray, n_words: int) -> np.ndarray:
    """Byte-swapped CRC of the first ``n_words`` little-endian words of each row of ``rows``
    (K, >= n_words) uint16: equals ``bswap(crc16_rows(...))`` of the rows' bytes."""
    k = rows.shape[0]
    out = np.empty(k, np.uint16)
    t = CRC_TABLE16_LE
    tmp = np.empty(min(k, _CRC_ROWS_BLOCK), np.uint16)
    for i in range(0, k, _CRC_ROWS_BLOCK):
        j = min(k, i + _CRC_ROWS_BLOCK)
        cols = np.ascontiguousarray(rows[i:j, :n_words].T)  # one contiguous column per step
        c = out[i:j]
        c[:] = 0xFFFF
        b = tmp[: j - i]
        for w in cols:
            np.bitwise_xor(c, w, out=b)
            t.take(b, out=c)
    return out


# --- encoding ----------------------------------------------------------------------------------

def encode_frame(ftype: int, payload: bytes) -> bytes:
    if not 0 <= ftype <= 255 or len(payload) > 255:
        raise ValueError("frame type must be a byte and payload at most 255 bytes")
    body = bytes((ftype, len(payload))) + payload
    return SYNC + body + crc16(body).to_bytes(2, "big")


def encode_sample(seq: int, t_us: int, words) -> bytes:
    payload = struct.pack(">HI12H", seq & 0xFFFF, t_us & 0xFFFFFFFF, *(int(w) for w in words))
    return encode_frame(TYPE_SAMPLE, payload)


def encode_samples(seq: np.ndarray, t_us: np.ndarray, words: np.ndarray) -> bytes:
    """Many SAMPLE frames at once (vectorised), concatenated."""
    n = len(seq)
    rec = np.zeros((n, SAMPLE_FRAME_BYTES), dtype=np.uint8)
    rec[:, 0], rec[:, 1], rec[:, 2], rec[:, 3] = SYNC0, SYNC1, TYPE_SAMPLE, SAMPLE_LEN
    rec[:, 4:6] = (np.asarray(seq, dtype=np.uint32) & 0xFFFF).astype(">u2").view(np.uint8).reshape(n, 2)
    rec[:, 6:10] = (np.asarray(t_us, dtype=np.int64) & 0xFFFFFFFF).astype(">u4").view(np.uint8).reshape(n, 4)
    rec[:, 10:34] = np.asarray(words, dtype=np.uint16).astype(">u2").view(np.uint8).reshape(n, 24)
    crc = crc16_rows(rec[:, 2:34])
    rec[:, 34] = crc >> 8
    rec[:, 35] = crc & 0xFF
    return rec.tobytes()


def _pstr(s: str) -> bytes:
    b = s.encode("utf-8")
    if len(b) > 255:
        raise ValueError("string too long for an INFO frame")
    return bytes((len(b),)) + b


def encode_info(info: DeviceInfo) -> bytes:
    payload = struct.pack(">4H", info.prod_id, info.smpl_prd, info.sens_avg, info.msc_ctrl)
    return encode_frame(TYPE_INFO, payload + _pstr(info.firmware) + _pstr(info.serial))


def parse_info(payload: bytes) -> DeviceInfo:
    """DeviceInfo from an INFO payload; ValueError if it does not hold together."""
    if len(payload) < 10:
        raise ValueError("INFO payload too short")
    prod_id, smpl_prd, sens_avg, msc_ctrl = struct.unpack(">4H", payload[:8])
    n = payload[8]
    if 9 + n + 1 > len(payload):
        raise ValueError("INFO firmware string overruns the payload")
    fw = payload[9:9 + n]
    m = payload[9 + n]
    if 10 + n + m != len(payload):
        raise ValueError("INFO serial string does not end the payload")
    sn = payload[10 + n:10 + n + m]
    return DeviceInfo(prod_id, smpl_prd, sens_avg, msc_ctrl,
                           fw.decode("utf-8", "replace"), sn.decode("utf-8", "replace"))


_INFO_CACHE: dict = {}


def _parse_info_cached(payload: bytes):
    """:func:`parse_info` (None where malformed), remembering the last few distinct payloads: the
    bridge repeats the same INFO frame every second, 86 400 times in a day-long capture."""
    try:
        return _INFO_CACHE[payload]
    except KeyError:
        pass
    try:
        info = parse_info(payload)
    except ValueError:
        info = None
    if len(_INFO_CACHE) >= 64:
        _INFO_CACHE.clear()
    _INFO_CACHE[payload] = info
    return info


# --- the framing rules (vectorised) ------------------------------------------------------------

@dataclass
class Scan:
    """What :func:`scan` found in a buffer, positions relative to the buffer."""

    consumed: int  # bytes fully decided; the rest must be kept and rescanned with more data
    sample_pos: np.ndarray  # (K,) byte offsets of SAMPLE frames
    seq: np.ndarray  # (K,) uint16
    t_us_raw: np.ndarray  # (K,) int64 (u32 on the wire)
    words: np.ndarray  # (K, 12) uint16
    infos: list  # [(byte offset, DeviceInfo)]
    crc_error_pos: np.ndarray  # offsets of sync words whose complete frame failed its CRC
    truncated_pos: np.ndarray  # (final only) sync words whose frame the input ends inside
    malformed_pos: np.ndarray  # CRC-good frames of a known type with an impossible payload
    other_frames: int  # CRC-good frames of unknown type, skipped by their length
    frame_bytes: int  # bytes inside accepted frames


def _greedy(vs: np.ndarray, ve: np.ndarray) -> np.ndarray:
    """Indices of the frames the byte-by-byte rule accepts among CRC-valid candidates (sorted)."""
    if len(vs) == 0 or not np.any(vs[1:] < ve[:-1]):
        return np.arange(len(vs))
    keep, end = [], -1
    for i, (s, e) in enumerate(zip(vs.tolist(), ve.tolist())):
        if s >= end:
            keep.append(i)
            end = e
    return np.asarray(keep, dtype=np.int64)


def _sample_rows(a: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(K, 17) little-endian uint16 words of the complete 30-byte-payload frames at ``pos``,
    from their type byte on: type|len, seq, t_us (2), the 12 burst words, crc (one gather of
    each frame's 34 bytes, then a view)."""
    win = np.lib.stride_tricks.sliding_window_view(a, SAMPLE_FRAME_BYTES - 2)
    return win[pos + 2].view("<u2")


def _candidates(a: np.ndarray) -> tuple:
    """Sync-word positions in ``a``, the frame length each announces, where each frame would
    end, and whether it is complete inside ``a``."""
    n = a.shape[0]
    if n >= 2:
        cand = np.flatnonzero(a[:-1] == SYNC0)
        cand = cand[a[cand + 1] == SYNC1]
    else:
        cand = np.zeros(0, np.int64)
    has_len = cand + 4 <= n
    length = np.zeros(cand.shape[0], dtype=np.int64)
    length[has_len] = a[cand[has_len] + 3]
    end = cand + length + OVERHEAD
    complete = has_len & (end <= n)
    return cand, length, end, complete


def _check_crcs(a: np.ndarray, cand: np.ndarray, length: np.ndarray, complete: np.ndarray) -> tuple:
    """CRC verdict of every complete candidate; the 30-byte-payload candidates' indices and rows
    (:func:`_sample_rows`), kept for reading their fields."""
    valid = np.zeros(cand.shape[0], dtype=bool)
    ci = np.flatnonzero(complete)
    fast_idx = np.zeros(0, np.int64)
    fast_rows = np.zeros((0, 17), np.uint16)
    if ci.size:
        lens = length[ci]
        is30 = lens == SAMPLE_LEN
        fast_idx = ci[is30]
        if fast_idx.size:
            fast_rows = _sample_rows(a, cand[fast_idx])
            valid[fast_idx] = _crc16_le_words(fast_rows, 16) == fast_rows[:, 16]
        rest, rlens = ci[~is30], lens[~is30]
        if 0 < rest.size <= _FEW_OTHER:
            # INFO frames and false syncs inside payloads, a few hundred per chunk: binascii's
            # CRC-CCITT from init 0xFFFF is CRC-16/CCITT-FALSE, in C, per frame
            mv = memoryview(a)
            for i, q, L in zip(rest.tolist(), cand[rest].tolist(), rlens.tolist()):
                valid[i] = binascii.crc_hqx(mv[q + 2:q + 4 + L], 0xFFFF) == (mv[q + 4 + L] << 8) | mv[q + 5 + L]
            rlens = rlens[:0]
        for L in np.unique(rlens):
            idx = rest[rlens == L]
            win = np.lib.stride_tricks.sliding_window_view(a, int(L) + 4)
            rows = win[cand[idx] + 2]  # type, len, payload, crc
            crc = crc16_rows(rows[:, : int(L) + 2])
            got = (rows[:, -2].astype(np.uint16) << 8) | rows[:, -1]
            valid[idx] = crc == got
    return valid, fast_idx, fast_rows


def _accept(vs: np.ndarray, ve: np.ndarray, incomplete: np.ndarray, n: int, final: bool) -> tuple:
    """Greedy acceptance, segment by segment, stopping at an incomplete frame not covered by a
    frame: (indices into ``vs`` of the accepted frames, bytes consumed)."""
    accepted = []
    pos = 0
    while True:
        if final:
            lim = n
        else:
            k = np.searchsorted(incomplete, pos)
            lim = int(incomplete[k]) if k < incomplete.shape[0] else n
        lo, hi = np.searchsorted(vs, pos), np.searchsorted(vs, lim)
        sel = lo + _greedy(vs[lo:hi], ve[lo:hi])
        accepted.append(sel)
        last_end = int(ve[sel[-1]]) if sel.size else pos
        if lim >= n:
            consumed = n
            break
        if last_end > lim:
            pos = last_end
            continue
        consumed = lim
        break
    acc = np.concatenate(accepted) if accepted else np.zeros(0, np.int64)
    return acc, consumed


def _uncovered(p: np.ndarray, s: np.ndarray, e: np.ndarray, consumed: int) -> np.ndarray:
    """The positions ``p`` (before ``consumed``) inside no accepted frame ``s..e``."""
    p = p[p < consumed]
    if not s.size or not p.size:
        return p
    k = np.searchsorted(s, p, side="right") - 1
    inside = (k >= 0) & (p < e[np.maximum(k, 0)])
    return p[~inside]


def _sample_fields(n_cand: int, acc_cand: np.ndarray, n_sample: int, fast_idx: np.ndarray,
                   fast_rows: np.ndarray) -> tuple:
    """(seq, t_us raw, burst words) of the ``n_sample`` accepted SAMPLE frames (candidate indices
    ``acc_cand``) from the 30-byte candidates' rows."""
    if not n_sample:
        return np.zeros(0, np.uint16), np.zeros(0, np.int64), np.zeros((0, BRIDGE_WORDS), np.uint16)
    # their rows among the 30-byte candidates' (all of them, usually: no gather then)
    if n_sample == fast_idx.shape[0]:
        rows = fast_rows
    else:
        mark = np.zeros(n_cand, bool)
        mark[acc_cand] = True
        rows = np.compress(mark[fast_idx], fast_rows, axis=0)
    seq = rows[:, 1].byteswap()
    t_raw = rows[:, 2:4].copy().view("<u4")[:, 0].byteswap().astype(np.int64)
    words = np.ascontiguousarray(rows.view(np.uint8)[:, 8:32]).view(">u2").astype(np.uint16)
    return seq, t_raw, words


def _other_frames(a: np.ndarray, pos: list, types: list, lens: list) -> tuple:
    """The accepted frames that are not well-formed SAMPLE frames: (INFO frames as (offset,
    DeviceInfo), offsets of malformed INFO / SAMPLE frames)."""
    infos, malformed = [], []
    for p, t, L in zip(pos, types, lens):
        if t == TYPE_INFO:
            info = _parse_info_cached(a[p + 4:p + 4 + L].tobytes())
            if info is None:
                malformed.append(p)
            else:
                infos.append((p, info))
        elif t == TYPE_SAMPLE:
            malformed.append(p)
    return infos, malformed


def scan(buf, final: bool) -> Scan:
    """Apply the framing rules to ``buf``.

    With ``final=False`` the scan stops at the first sync word whose frame is not complete yet
    (``consumed`` says where) so that feeding a stream in any chunking gives the same frames as
    scanning it whole. With ``final=True`` the input ends here: an incomplete frame is truncated.

    Frames with a 30-byte payload (every SAMPLE frame: nearly all of a capture) are checked as
    rows of little-endian uint16 words gathered once, the CRC two bytes per step over blocks of
    frames, and their fields are read from the same rows; other lengths as byte rows.
    """
    a = np.frombuffer(buf, dtype=np.uint8) if not isinstance(buf, np.ndarray) else buf
    n = a.shape[0]
    cand, length, end, complete = _candidates(a)
    valid, fast_idx, fast_rows = _check_crcs(a, cand, length, complete)

    vs, ve = cand[valid], end[valid]
    incomplete = cand[~complete]
    if not final and n >= 1 and a[-1] == SYNC0:
        incomplete = np.append(incomplete, n - 1)  # a sync word may be starting
    acc, consumed = _accept(vs, ve, incomplete, n, final)
    s, e = vs[acc], ve[acc]
    acc_cand = np.flatnonzero(valid)[acc]  # candidate index of each accepted frame

    crc_err = _uncovered(cand[complete & ~valid], s, e, consumed)
    truncated = _uncovered(cand[~complete], s, e, consumed) if final else np.zeros(0, np.int64)

    ftype = a[s + 2] if s.size else np.zeros(0, np.uint8)
    flen = a[s + 3] if s.size else np.zeros(0, np.uint8)
    is_sample = (ftype == TYPE_SAMPLE) & (flen == SAMPLE_LEN)
    sp = s[is_sample]
    seq, t_raw, words = _sample_fields(cand.shape[0], acc_cand[is_sample], sp.shape[0], fast_idx, fast_rows)
    infos, malformed = _other_frames(a, s[~is_sample].tolist(), ftype[~is_sample].tolist(),
                                     flen[~is_sample].tolist())
    other = int(np.count_nonzero((ftype != TYPE_SAMPLE) & (ftype != TYPE_INFO)))
    return Scan(consumed, sp, seq, t_raw, words, infos, crc_err, truncated,
                np.asarray(malformed, dtype=np.int64), other, int((e - s).sum()))


# --- the stateful decoder ----------------------------------------------------------------------

@dataclass
class Gap:
    """Samples missing by sequence number: ``count`` seqs from ``first_missing_seq`` were lost
    before sample ``index`` (the sample index of the first frame after the gap)."""

    index: int
    first_missing_seq: int
    count: int

    def to_dict(self) -> dict:
        return {"index": self.index, "first_missing_seq": self.first_missing_seq, "count": self.count}


@dataclass
class FrameCounts:
    """The counts a link reports (:class:`benchtool.sources.base.LinkStats`) and the decoder keeps."""

    frames: int = 0
    """sample frames decoded"""
    info_frames: int = 0
    crc_errors: int = 0
    """sync words whose complete frame failed its CRC"""
    dropped: int = 0
    """samples missing by sequence number"""
    stale: int = 0
    """samples with a word's new-data flag clear"""
    alarm: int = 0
    saturated: int = 0
    """samples where a gyro axis reaches the range"""

    def frame_counts(self) -> dict:
        """These counts as keyword arguments (of a :class:`FrameCounts` subclass)."""
        return {f.name: getattr(self, f.name) for f in fields(FrameCounts)}


@dataclass
class DecodeStats(FrameCounts):
    crc_error_offsets: list = field(default_factory=list)
    truncated: int = 0
    malformed: int = 0
    other_frames: int = 0
    gaps: list = field(default_factory=list)
    skipped_bytes: int = 0
    bytes_in: int = 0
    duplicates: int = 0

    def missing_seqs(self) -> list[int]:
        return [(g.first_missing_seq + k) & 0xFFFF for g in self.gaps for k in range(g.count)]


@dataclass
class Decoded:
    """What one feed produced."""

    batch: SampleBatch
    infos: list  # [(sample index, DeviceInfo)]: sample index = samples decoded before the INFO
    gaps: list  # [Gap] new in this feed
    crc_errors: int


class Decoder:
    """Incremental decoder: feed bytes in any chunking, get sample batches with unwrapped time.

    Sequence numbers (u16) and the bridge clock (u32 µs) wrap; the decoder unwraps both across
    feeds. Time comes from ``t_us``, never from the nominal rate.
    """

    def __init__(self, info: DeviceInfo | None = None, max_offsets: int = 10000,
                 keep_infos: str = "all") -> None:
        self._buf = bytearray()
        self._offset = 0  # stream offset of _buf[0]
        self._last_seq: int | None = None
        self._last_t_raw: int | None = None
        self._last_t_us = 0
        self.info: DeviceInfo | None = info
        self.infos: list = []
        self.stats = DecodeStats()
        self._max_offsets = max_offsets
        # "all": every INFO frame in .infos; "changes": the first and each that differs from the
        # one before (bounded memory for day-long captures: the bridge repeats INFO every second)
        self._keep_changes = keep_infos == "changes"

    @property
    def scale_info(self) -> DeviceInfo:
        return self.info or _DEFAULT_INFO

    def feed(self, data: bytes, final: bool = False) -> Decoded:
        self.stats.bytes_in += len(data)
        if self._buf:
            self._buf += data
            buf = bytes(self._buf)
        else:
            buf = bytes(data)
        sc = scan(buf, final)
        base = self._offset
        self._buf = bytearray(buf[sc.consumed:])
        self._offset = base + sc.consumed
        self._count_frames(sc, base)
        first_index = self.stats.frames
        infos = self._take_infos(sc, first_index)
        info = self.scale_info
        k = sc.seq.shape[0]
        if k == 0:
            return Decoded(SampleBatch.empty(info.gyro_dps_per_lsb, float(info.gyro_range_dps), sensor=info.sensor),
                           infos, [], int(sc.crc_error_pos.size))
        gaps = self._seq_gaps(sc.seq, first_index)
        t_us = self._unwrap_time(sc.t_us_raw)
        batch = SampleBatch(sc.seq, t_us, sc.words, info.gyro_dps_per_lsb, float(info.gyro_range_dps),
                            np.arange(first_index, first_index + k, dtype=np.int64), sensor=info.sensor)
        st = self.stats
        st.frames += k
        st.stale += int(batch.stale.sum())
        st.alarm += int(batch.alarm.sum())
        st.saturated += int(batch.saturated.sum())
        return Decoded(batch, infos, gaps, int(sc.crc_error_pos.size))

    def _count_frames(self, sc: Scan, base: int) -> None:
        """The scan's CRC errors (with their stream offsets, up to ``max_offsets``), truncated,
        malformed and other frames and the bytes skipped, into the stats."""
        st = self.stats
        st.crc_errors += int(sc.crc_error_pos.size)
        room = self._max_offsets - len(st.crc_error_offsets)
        if room > 0:
            st.crc_error_offsets.extend((sc.crc_error_pos[:room] + base).tolist())
        st.truncated += int(sc.truncated_pos.size)
        st.malformed += int(sc.malformed_pos.size)
        st.other_frames += sc.other_frames
        st.skipped_bytes += sc.consumed - sc.frame_bytes

    def _take_infos(self, sc: Scan, first_index: int) -> list:
        """The scan's INFO frames as (sample index, DeviceInfo), where they fall among the samples;
        the last one scales the samples from here on (a range change mid-stream)."""
        infos = []
        if sc.infos:
            ks = np.searchsorted(sc.sample_pos, [p for p, _ in sc.infos]).tolist()
            infos = [(first_index + k, info) for k, (_, info) in zip(ks, sc.infos)]
            self.info = infos[-1][1]
        self.stats.info_frames += len(infos)
        if self._keep_changes:
            for rec in infos:
                if not self.infos or (self.infos[-1][1] is not rec[1] and self.infos[-1][1] != rec[1]):
                    self.infos.append(rec)
        else:
            self.infos.extend(infos)
        return infos

    def _seq_gaps(self, seq_u16: np.ndarray, first_index: int) -> list:
        """The sequence gaps before each of these samples (across feeds), counted as dropped; repeats
        counted as duplicates."""
        st = self.stats
        seq = seq_u16.astype(np.int64)
        prev = np.concatenate(([self._last_seq if self._last_seq is not None else seq[0] - 1], seq[:-1]))
        d = (seq - prev) % 65536
        dup = d == 0
        gi = np.flatnonzero((d != 1) & ~dup)
        gaps = [Gap(first_index + i, int((prev[i] + 1) % 65536), int(d[i] - 1)) for i in gi.tolist()]
        st.gaps.extend(gaps)
        st.dropped += int((d[gi] - 1).sum())
        st.duplicates += int(dup.sum())
        self._last_seq = int(seq[-1])
        return gaps

    def _unwrap_time(self, t_raw: np.ndarray) -> np.ndarray:
        """The bridge clock (u32 µs, wrapping) unwrapped across feeds."""
        if self._last_t_raw is None:
            dt = np.diff(t_raw, prepend=t_raw[0])
            start = int(t_raw[0])
        else:
            dt = np.diff(t_raw, prepend=self._last_t_raw)
            start = self._last_t_us
        dt %= 1 << 32
        t_us = start + np.cumsum(dt)
        self._last_t_raw = int(t_raw[-1])
        self._last_t_us = int(t_us[-1])
        return t_us

    def finish(self) -> Decoded:
        """The input has ended: decide the bytes still held (a truncated frame, trailing garbage)."""
        return self.feed(b"", final=True)


@dataclass
class DecodedCapture:
    batch: SampleBatch
    stats: DecodeStats
    infos: list  # [(sample index, DeviceInfo)]

    @property
    def info(self) -> DeviceInfo | None:
        return self.infos[0][1] if self.infos else None


def _finish_bulk(dec: Decoder, batches: list) -> DecodedCapture:
    batches.append(dec.finish().batch)
    batch = SampleBatch.concat(batches)
    batches.clear()  # the chunks' arrays (and their cached flags) go now, not at return
    if dec.infos:
        batch = batch.with_scale(dec.infos[0][1])
        dec.stats.saturated = int(batch.saturated.sum())
    return DecodedCapture(batch, dec.stats, dec.infos)


def decode_bytes(data: bytes) -> DecodedCapture:
    """Bulk decode of a whole byte stream (vectorised)."""
    dec = Decoder()
    batches = [dec.feed(data).batch]
    return _finish_bulk(dec, batches)


def decode_file(path: str | os.PathLike, chunk_bytes: int = 8 << 20) -> DecodedCapture:
    """Bulk decode of a file, in chunks so memory stays bounded for hour-long captures."""
    dec = Decoder()
    batches = []
    with open(path, "rb") as f:
        while True:
            chunk = f.read(chunk_bytes)
            if not chunk:
                break
            batches.append(dec.feed(chunk).batch)
    return _finish_bulk(dec, batches)
