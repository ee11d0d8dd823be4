"""Benchmark: the thermal fit (benchtool.fit.thermal.fit_batch) against a baseline revision of
the same module, in the same run, on the same captures.

The baseline is ``benchtool/fit/thermal.py`` as committed at ``--baseline`` (default: the commit
before the still blocks' statistics were computed once per channel, the fitted quantity reusing
the gyro's or the accelerometer's, and the wander's block covariances and their
eigendecompositions were shared by one fit's noise models, lag, orders and band,
:class:`benchtool.fit.thermal.BlockCov`), loaded from git as a module beside the current one. Captures (simulated, decoded once): the ``warmup`` variant's bare
dump (as test_variants replays it), a 15 -> 34 °C warm-up and a 15 -> 45 -> 30 °C heater sweep;
each fitted for the gyro and the accelerometer by both, alternately, ``--runs`` times. It prints
the CPU time (process_time) per fit, median, of each and the ratio baseline / current, and whether
the fitted models are identical (order, lag, coefficients, covariance, wander sigma and tau: the
largest difference relative to the baseline's largest value). It asserts nothing about timings.

The CPU time depends on the BLAS's threads (OpenBLAS spins a thread per core by default, which
on 120 x 120 matrices costs more than it saves): both sides run with the same setting, printed.

    .venv/bin/python bench/bench_thermal_fit.py [--runs 7] [--baseline f6c231e]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchtool.fit import thermal as current  # noqa: E402
from benchtool.protocol import decode_bytes  # noqa: E402
from benchtool.sources.simulated import simulate_variant  # noqa: E402
from benchtool.sources.thermal_sessions import simulate_sweep  # noqa: E402

DEFAULT_BASELINE = "f6c231e"  # thermal.py before BlockCov and the shared block statistics


def load_baseline(rev: str):
    """``benchtool/fit/thermal.py`` at git revision ``rev``, as the module benchtool.fit._thermal_baseline."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:benchtool/fit/thermal.py"], check=True,
                         capture_output=True, text=True).stdout
    name = "benchtool.fit._thermal_baseline"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__file__ = f"{rev}:benchtool/fit/thermal.py"
    sys.modules[name] = mod  # dataclasses look their module up
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


def captures() -> dict:
    """name -> (batch, steps or None), decoded once."""
    out = {}
    v = simulate_variant("warmup", 1)
    out["warmup variant, seed 1 (bare dump)"] = (decode_bytes(v.data).batch, None)
    out["warm-up 15->34 °C"] = (simulate_sweep(2, 15.0, [34.0]).decode().batch, None)
    out["heater 15->45->30 °C"] = (simulate_sweep(3, 15.0, [45.0, 30.0]).decode().batch, None)
    return out


def difference(a, b) -> float:
    """The largest difference of the two models' figures, relative to the baseline's largest value
    of each (0.0: identical); inf when the order or the lag differ."""
    if a.order != b.order or a.lag_s != b.lag_s or a.wander_tau_s.tolist() != b.wander_tau_s.tolist():
        return float("inf")
    d = 0.0
    for x, y in ((a.coeffs, b.coeffs), (a.cov, b.cov), (a.wander_sigma, b.wander_sigma)):
        d = max(d, float(np.abs(x - y).max() / max(np.abs(x).max(), 1e-300)))
    return d


def cpu_time(fn) -> tuple[float, object]:
    t = time.process_time()
    res = fn()
    return time.process_time() - t, res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision of the baseline thermal.py")
    args = ap.parse_args(argv)

    base = load_baseline(args.baseline)
    threads = os.environ.get("OPENBLAS_NUM_THREADS", f"unset ({os.cpu_count()} cores)")
    print(f"baseline: benchtool/fit/thermal.py at {args.baseline}; current: the working tree; "
          f"OPENBLAS_NUM_THREADS {threads}; CPU time per fit, median of {args.runs}")
    tot_b = tot_c = 0.0
    worst = 0.0
    for name, (batch, steps) in captures().items():
        for q in ("gyro", "accel"):
            fit = {m: (lambda m=m: m.fit_batch(batch, steps=steps, quantity=q)) for m in (base, current)}
            fit[base](), fit[current]()  # warm-up (imports, caches)
            tb, tc = [], []
            for _ in range(args.runs):
                t, rb = cpu_time(fit[base])
                tb.append(t)
                t, rc = cpu_time(fit[current])
                tc.append(t)
            mb, mc = float(np.median(tb)), float(np.median(tc))
            tot_b, tot_c = tot_b + mb, tot_c + mc
            d = difference(rb, rc)
            worst = max(worst, d)
            print(f"  {name:36s} {q:5s}: baseline {mb * 1e3:7.1f} ms, current {mc * 1e3:7.1f} ms, "
                  f"ratio {mb / mc:5.2f}x; order {rc.order}, lag {rc.lag_s:.0f} s; "
                  f"{'identical' if d == 0.0 else f'largest relative difference {d:.1e}'}")
    print(f"all fits: baseline {tot_b * 1e3:.1f} ms, current {tot_c * 1e3:.1f} ms, ratio {tot_b / tot_c:.2f}x; "
          f"{'every model identical' if worst == 0.0 else f'largest relative difference {worst:.1e}'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
