"""The still monitor: a sliding window of the gyro that says when the sensor moves and when it is
still again (shared by the static, attitude and tracks steps).
"""

from __future__ import annotations

import numpy as np


class StillMonitor:
    """Motion detection on non-overlapping windows (procedure [rest]).

    A window *moves* when a gyro axis's standard deviation or an accelerometer axis's standard
    deviation exceeds its threshold, or when its mean differs from the resting reference: by more
    than ``gyro_mean_dev_max_dps`` in rate or ``accel_mean_dev_max_g`` in specific force (a turn
    slow enough to look quiet still turns gravity in the body frame). The resting reference is
    ``ref`` when given (e.g. the static capture's mean), else the mean of the current *still run*:
    the consecutive windows that agree with each other. A moving window ends the run; a quiet one
    that disagrees with it starts a new run of its own. So the reference always comes from the
    last still stretch, never from windows of a motion that began slowly (their means drift away
    from the run and start runs of their own, which the next window ends again)."""

    def __init__(self, rest, fs: float, ref=None) -> None:
        self.r = rest
        self.W = max(8, int(round(rest.window_s * fs)))
        self.window_s = self.W / fs
        self.ref = None if ref is None else np.asarray(ref, float)
        self.accel_dev_max_g = float(getattr(rest, "accel_mean_dev_max_g", 0.006))
        self.reset()

    def reset(self) -> None:
        self._g = np.zeros((0, 3))
        self._a = np.zeros((0, 3))
        self._clear_run()
        self.last_reason: str | None = None

    def _clear_run(self) -> None:
        self.sum = np.zeros(3)
        self.asum = np.zeros(3)
        self.count = 0
        self.still_run = 0

    def seed(self, other: "StillMonitor") -> None:
        """Continue ``other``'s still run (its windows become this monitor's resting reference)."""
        self.sum, self.asum = other.sum.copy(), other.asum.copy()
        self.count = self.still_run = other.count

    @property
    def still_run_s(self) -> float:
        return self.still_run * self.window_s

    @property
    def run_mean_dps(self) -> np.ndarray | None:
        return self.sum / self.count if self.count else None

    def feed(self, b, stop: bool = True) -> str | None:
        """Feed samples; the reason of the first moving window, or None if all were still.
        ``stop``: stop at the first moving window (the rest of ``b`` is dropped), else judge every
        window (the still run then reflects the end of ``b``)."""
        if len(b) == 0:
            return None
        g = np.concatenate([self._g, b.gyro_dps]) if len(self._g) else b.gyro_dps
        a = np.concatenate([self._a, b.accel_g]) if len(self._a) else b.accel_g
        W = self.W
        nw = g.shape[0] // W
        self._g, self._a = g[nw * W:].copy(), a[nw * W:].copy()
        if nw == 0:
            return None
        G = g[: nw * W].reshape(nw, W, 3)
        A = a[: nw * W].reshape(nw, W, 3)
        gm, gs, am, asd = G.mean(axis=1), G.std(axis=1), A.mean(axis=1), A.std(axis=1)
        r = self.r
        first = None
        for w in range(nw):
            reason = None
            quiet = True
            if gs[w].max() > r.gyro_std_max_dps:
                reason = f"gyro noise {gs[w].max():.2f} °/s, still ≤ {r.gyro_std_max_dps:g} °/s"
                quiet = False
            elif asd[w].max() > r.accel_std_max_g:
                reason = (f"accelerometer noise {asd[w].max() * 1000:.0f} mg, still ≤ "
                          f"{r.accel_std_max_g * 1000:g} mg")
                quiet = False
            else:
                ref = self.ref if self.ref is not None else (self.sum / self.count if self.count else None)
                if ref is not None:
                    dev = float(np.abs(gm[w] - ref).max())
                    if dev > r.gyro_mean_dev_max_dps:
                        reason = (f"rate {dev:.2f} °/s off the resting mean, still ≤ "
                                  f"{r.gyro_mean_dev_max_dps:g} °/s")
                if reason is None and self.count:
                    adev = float(np.abs(am[w] - self.asum / self.count).max())
                    if adev > self.accel_dev_max_g:
                        reason = (f"gravity moved {adev * 1000:.0f} mg in the sensor's frame, still ≤ "
                                  f"{self.accel_dev_max_g * 1000:g} mg")
            if reason is not None:
                self._clear_run()
                self.last_reason = reason
                if quiet and self.ref is None:  # a quiet window that disagrees: a new run starts here
                    self.sum += gm[w]
                    self.asum += am[w]
                    self.count = self.still_run = 1
                if first is None:
                    first = reason
                if stop:
                    return first
                continue
            self.sum += gm[w]
            self.asum += am[w]
            self.count += 1
            self.still_run += 1
        return first
