"""The session's samples in memory, as the engine holds them (:class:`SampleStore`, a base of
:class:`~benchtool.procedure.engine.Engine`): appended as they arrive, read back as views by
absolute index, and the head of a long static step released (its statistics are accumulated while
it records; the fit reads its last ``hold_s``, as replay does).
"""

from __future__ import annotations

import bisect

import numpy as np

from .. import BenchtoolError
from .. import sensors
from ..batch import SampleBatch

_NO_INDEX = np.zeros(0, np.int64)  # stored chunks hold no index: batch() makes it


class SampleStore:
    """The session's samples as the wire's own words (uint16 (N, 12)), the bridge's t_us (int64) and
    seq (uint16): 34 B a sample; the absolute index is made on access, never stored. A long
    static step releases its head (:meth:`release`): its statistics are accumulated while it
    records and the fit reads its last REPLAY_STATIC_MAX_S, as replay does. (The engine's
    ``info`` and ``gyro_range_dps`` give the nominal rate and the empty batch's scale.)"""

    @property
    def sensor_model(self):
        """The session's sensor model: the one its INFO frame's PROD_ID names (the default model
        before the first INFO frame)."""
        info = getattr(self, "info", None)
        return info.sensor if info is not None else sensors.get(None)

    def _init_store(self) -> None:
        self.n = 0
        self._chunks: list = []  # [(start index, SampleBatch)]
        self._starts: list = []
        self._tail_from = 0  # chunks from here on are small (merged every so often)
        self.released: list = []  # [(start, stop)] absolute ranges dropped from memory

    static_hold_s: float | None = None  # None: benchtool.replay.REPLAY_STATIC_MAX_S

    def hold_s(self) -> float:
        if self.static_hold_s is not None:
            return float(self.static_hold_s)
        from ..replay import REPLAY_STATIC_MAX_S

        return float(REPLAY_STATIC_MAX_S)

    def hold_n(self) -> int:
        """Samples of a long static step the engine keeps (its last ``hold_s``, at the nominal rate,
        as replay counts them)."""
        rate = float(self.info.nominal_rate_hz) if self.info is not None else 819.2
        return int(self.hold_s() * rate)

    @staticmethod
    def _stored(b: SampleBatch) -> SampleBatch:
        return SampleBatch(b.seq, b.t_us, b.words, b.gyro_dps_per_lsb, b.gyro_range_dps, _NO_INDEX, phys=b.phys)

    def _append(self, batch: SampleBatch) -> tuple[int, int]:
        i0 = self.n
        self._chunks.append((i0, self._stored(batch)))
        self._starts.append(i0)
        self.n += len(batch)
        if len(self._chunks) - self._tail_from >= 256:  # merge the small chunks: cheap lookups
            tail = self._chunks[self._tail_from:]
            merged = self._join([(c, 0, len(c)) for _, c in tail])
            del self._chunks[self._tail_from:]
            del self._starts[self._tail_from:]
            self._chunks.append((tail[0][0], merged))
            self._starts.append(tail[0][0])
            self._tail_from = len(self._chunks)
        return i0, self.n

    @staticmethod
    def _join(parts) -> SampleBatch:
        """One stored batch of the ``(chunk, a, e)`` pieces (copies: nothing else stays alive)."""
        c0 = parts[0][0]
        phys = None
        if c0.phys is not None:
            phys = {k: np.concatenate([c.phys[k][a:e] for c, a, e in parts]) for k in c0.phys}
        return SampleBatch(np.concatenate([c.seq[a:e] for c, a, e in parts]),
                           np.concatenate([c.t_us[a:e] for c, a, e in parts]),
                           np.concatenate([c.words[a:e] for c, a, e in parts]),
                           c0.gyro_dps_per_lsb, c0.gyro_range_dps, _NO_INDEX, phys=phys)

    def release(self, start: int, stop: int) -> None:
        """Drop samples [start, stop) from memory (the head of a long static step, whose statistics
        its step has accumulated). Reading them again is a bug: :meth:`batch` says so."""
        start, stop = max(0, int(start)), min(int(stop), self.n)
        if stop <= start:
            return
        out = []
        for s, c in self._chunks:
            e = s + len(c)
            if e <= start or s >= stop:
                out.append((s, c))
                continue
            if s < start:
                out.append((s, self._join([(c, 0, start - s)])))
            if e > stop:
                out.append((stop, self._join([(c, stop - s, len(c))])))
        self._chunks = out
        self._starts = [s for s, _ in out]
        self._tail_from = len(out)
        rs = sorted(self.released + [(start, stop)])
        merged = [list(rs[0])]
        for a, b in rs[1:]:
            if a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        self.released = [tuple(x) for x in merged]

    def _check_held(self, start: int, stop: int) -> None:
        for a, b in self.released:
            if start < b and stop > a:
                raise BenchtoolError(f"internal error: samples {max(a, start)}..{min(b, stop)} of the session were "
                                     "released from memory (a long static step keeps only its last "
                                     f"{self.hold_s():g} s)")

    def held_bytes(self) -> int:
        """Bytes of the sample arrays the engine holds (the store and its cached conversions)."""
        tot = 0
        for _, c in self._chunks:
            tot += c.seq.nbytes + c.t_us.nbytes + c.words.nbytes
            for v in (c.phys or {}).values():
                tot += v.nbytes
            for v in c._cache.values():
                tot += sum(x.nbytes for x in v) if isinstance(v, tuple) else getattr(v, "nbytes", 0)
        return int(tot)

    def batch(self, start: int = 0, stop: int | None = None) -> SampleBatch:
        """Samples [start, stop) of the session (absolute indices; ``index`` holds them)."""
        stop = self.n if stop is None else min(int(stop), self.n)
        start = max(0, int(start))
        if stop <= start or not self._chunks:
            sen = self.sensor_model
            b = SampleBatch.empty(sen.gyro_lsb_dps(self.gyro_range_dps), self.gyro_range_dps,
                                  sensor=sen)
            return b
        if self.released:
            self._check_held(start, stop)
        k0 = max(0, bisect.bisect_right(self._starts, start) - 1)
        parts = []
        for k in range(k0, len(self._chunks)):
            s, c = self._chunks[k]
            if s >= stop:
                break
            a, e = max(start, s) - s, min(stop, s + len(c)) - s
            if e > a:
                parts.append((c, a, e))
        if len(parts) == 1:  # views: nothing copied, and nothing cached into the store
            c, a, e = parts[0]
            phys = c._phys_slice(slice(a, e)) if c.phys is not None else None
            out = SampleBatch(c.seq[a:e], c.t_us[a:e], c.words[a:e], c.gyro_dps_per_lsb, c.gyro_range_dps,
                              np.arange(start, stop, dtype=np.int64), phys=phys)
        else:
            j = self._join(parts)
            out = SampleBatch(j.seq, j.t_us, j.words, j.gyro_dps_per_lsb, j.gyro_range_dps,
                              np.arange(start, stop, dtype=np.int64), phys=j.phys)
        return out

    def batch_held(self, start: int = 0, stop: int | None = None) -> tuple[SampleBatch, list]:
        """Samples [start, stop) without the released ranges: ``(batch, drops)``, ``drops`` the
        absolute ranges left out (positions in the batch: :func:`benchtool.replay._remap`)."""
        stop = self.n if stop is None else min(int(stop), self.n)
        drops = [(max(a, start), min(b, stop)) for a, b in self.released if a < stop and b > start]
        pieces, p = [], start
        for a, b in drops:
            pieces.append(self.batch(p, a))
            p = b
        pieces.append(self.batch(p, stop))
        pieces = [x for x in pieces if len(x)]
        if not pieces:
            return self.batch(start, start), drops
        return (pieces[0] if len(pieces) == 1 else SampleBatch.concat(pieces)), drops

    def t_us_at(self, idx: int) -> int | None:
        if not self._chunks or idx < 0:
            return None
        idx = min(int(idx), self.n - 1)
        if self.released:
            self._check_held(idx, idx + 1)
        k = max(0, bisect.bisect_right(self._starts, idx) - 1)
        s, c = self._chunks[k]
        return int(c.t_us[idx - s])

    def index_at_time(self, t_us: float, start: int, stop: int | None = None) -> int:
        """First sample index >= ``start`` whose t_us >= ``t_us`` (``stop``/n if none)."""
        b = self.batch(start, stop)
        return start + int(np.searchsorted(b.t_us, t_us))

