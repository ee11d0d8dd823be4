"""The bare dump of every simulator variant through `benchtool replay`, judged against the truth.

Variants (:data:`benchtool.sources.simulated.VARIANTS`) are shapes overlaid on the bench's own
procedures: slow 1-10 min warm-ups in 0.14 °C steps, a heater stalling short, 1 s rests, 25 s
tracks with pauses, every SMPL_PRD rate, 100 mgauss hard iron, gyro-to-accelerometer
misalignment anywhere inside 1°, gaps and bursts of drops, and all at once, each on the default
procedure's tracks (``procedures/adis16405-simulated-identification.toml``, 8); ``many-tracks``
more (10-14); ``paper`` the paper procedure's 3 and ``few-tracks`` 5-7 (an operator who stops
early). Each dump is written to a file and replayed with the code of `benchtool replay --prior
alignment` (the cross-coupling prior of the gyro relative to the accelerometer frame; profile
saved), and a held-out minute of motion of the same unit (never in the dump,
bench/bench_variants.py) is integrated with the fitted parameters and with the true ones.

Asserted, over every dump here: each gets a profile; >= 95 % of the parameters lie within 3σ of
the truth (in the accelerometer frame); the error the fitted parameters add over the held-out
minute (the RMS rotation between the attitudes the fitted and the true parameters integrate,
bench_variants.added_by_fit_deg) is within 2.5x of what the fit's own covariance predicts
(``added``: its σ are honest), and pooled over every dump within 0.6-1.5x of it, the bias alone (true scale and cross) within 2.5x of the true
parameters'. On the default procedure's tracks or more: the held-out error aggregated over the
dumps (RMS fitted / RMS true, bench_variants.aggregate) within 1.3x, and each dump within 3x.

Why aggregated, and why not for paper and few-tracks (the bench's figures, ``--seeds 5`` of
every variant, seeds 5-14 of five): the bias alone costs a median 1.1-1.2 per dump, the
calibration run's bias wander (0.007 °/s, 100 s) against the held-out minute's, two independent
draws no fit can separate; so a per-dump 1.3x is out of reach of any fit (measured up to 2.46,
warmup seed 4, where the held-out minute's own error is the smallest, 0.135°: the bias alone
gives 2.11 there). Per variant over seeds 0-4 the default-base variants measure 1.10-1.37
(expected from the covariances 1.13-1.38); over seeds 0-14 hard-iron 1.21, misaligned 1.21,
dropouts 1.18, worst-case 1.12. short-rests (1 s rests) sits nearest the limit: 1.28 over seeds
0-44 (1.36 over seeds 0-14), its covariance predicting 1.20, while what the fit measured adds is
1.04x what the covariance predicts (bench/bench_variants.py says what is known). The paper's 3 tracks cannot set scale and cross well enough: 3.05
aggregate (covariance: 3.76); few-tracks 1.53 (1.53): both judged against their covariance only.
Here the 14 dumps on the default procedure's tracks pool to 1.22.

Cost: the dumps are shared by the per-variant tests and the pooled one (a file cache in the run's
temporary directory, every xdist worker's, locked per dump): each is simulated and replayed once.
One seed per variant (the seeds run through the variants, so the pool holds different units;
five for the rates: one per rate, two for paper), where the bench runs five of each.
"""

from __future__ import annotations

import fcntl
import importlib.util
import os
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

from benchtool import segment
from benchtool.protocol import decode_bytes
from benchtool.sources import simulated as sim

_path = Path(__file__).resolve().parents[1] / "bench" / "bench_variants.py"
_spec = importlib.util.spec_from_file_location("bench_variants", _path)
bv = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("bench_variants", bv)  # dataclasses look their module up
_spec.loader.exec_module(bv)

# one seed per variant, each its own unit (the rates: one per rate; paper two, it is cheap)
SEEDS = {"paper": (0, 1), "warmup": (1,), "stalled-heater": (2,), "short-rests": (3,), "long-tracks": (4,),
         "few-tracks": (5,), "many-tracks": (6,), "rates": (0, 1, 2, 3, 4), "hard-iron": (7,), "misaligned": (8,),
         "dropouts": (9,), "worst-case": (10,)}
DEFAULT_BASE = [v for v in sim.VARIANTS if v not in bv.COVARIANCE_JUDGED]


@pytest.fixture(scope="session")
def row_cache(tmp_path_factory) -> Path:
    """A directory every xdist worker of this run shares (the run's basetemp)."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    d = root / "variant-rows"
    d.mkdir(exist_ok=True)
    return d


def _row(cache: Path, variant: str, seed: int) -> bv.Row:
    """The dump of ``variant`` / ``seed`` replayed and judged (bv.run_one), once per run: a worker
    that finds another computing it waits for its result."""
    out = cache / f"{variant}-{seed}.pickle"
    with open(cache / f"{variant}-{seed}.lock", "w") as lk:
        fcntl.flock(lk, fcntl.LOCK_EX)
        if out.exists():
            return pickle.loads(out.read_bytes())
        work = cache / f"{variant}-{seed}"
        work.mkdir(exist_ok=True)
        row = bv.run_one(variant, seed, work, continued=False)
        out.write_bytes(pickle.dumps(row))
        return row


def _rows(cache: Path, variants) -> list:
    return [_row(cache, v, s) for v in variants for s in SEEDS[v]]


@pytest.mark.parametrize("variant", list(sim.VARIANTS))
def test_variant_bare_dumps_replay_to_honest_profiles(variant, row_cache):
    rows = _rows(row_cache, [variant])
    table = bv.table(rows)
    assert all(r.profile for r in rows), table
    parts = bv.parts_table(rows)
    for r in rows:
        assert bv.added_by_fit_deg(r) <= bv.ADDED_FACTOR * r.parts["added"], parts
        assert r.parts["bias"] <= 2.5 * r.held_true_deg, parts
        if variant not in bv.COVARIANCE_JUDGED:
            assert r.ratio <= bv.PER_DUMP_LIMIT, table
    if variant == "rates":
        assert sorted(round(r.rate_hz / 100) for r in rows) == [1, 2, 4, 5, 8]
    if variant == "paper":
        assert {r.tracks_used for r in rows} == {sim.procedure_tracks(sim.PAPER_PROCEDURE)}
    elif variant == "few-tracks":
        assert all(5 <= r.tracks_used < sim.procedure_tracks() for r in rows), table
    else:  # the default procedure's tracks (a track with a burst of drops is left out; pauses split one)
        assert all(r.tracks_used >= sim.procedure_tracks() - 1 for r in rows), table


def test_every_variant_within_3_sigma_and_the_default_procedures_within_1_3x_aggregated(row_cache):
    """Pooled over every dump of the per-variant test above (its cached rows): >= 95 % of the
    parameters within 3σ; on the default procedure's tracks (or more) the held-out error
    aggregated over the dumps within 1.3x of the true parameters'."""
    rows = _rows(row_cache, list(sim.VARIANTS))
    table = bv.table(rows)
    assert all(r.profile for r in rows), table
    Z = np.array([r.z for r in rows])
    assert (np.abs(Z) < 3).mean() >= 0.95, table
    adds = float(np.sqrt(np.mean([bv.added_by_fit_deg(r) ** 2 for r in rows])))
    pred = float(np.sqrt(np.mean([r.parts["added"] ** 2 for r in rows])))
    assert 0.6 <= adds / pred <= 1.5, f"the fits add {adds / pred:.2f}x what their covariances predict\n{table}"
    base = [r for r in rows if r.variant in DEFAULT_BASE]
    fit = float(np.sqrt(np.mean([r.held_fit_deg ** 2 for r in base])))
    true = float(np.sqrt(np.mean([r.held_true_deg ** 2 for r in base])))
    assert len(base) >= 12 and fit / true <= bv.AGGREGATE_LIMIT, f"aggregate fit/true {fit / true:.2f}\n{table}"


def test_variant_base_tracks_come_from_the_procedure_files():
    from benchtool.procedure import load_procedure

    root = Path(__file__).resolve().parents[1] / "procedures"
    default = load_procedure(root / sim.DEFAULT_PROCEDURE).sections["tracks"].count
    paper = load_procedure(root / sim.PAPER_PROCEDURE).sections["tracks"].count
    assert (default, paper) == (8, 3)
    for v in sim.VARIANTS:
        n = [sim.variant_kwargs(v, s)["tracks"] for s in range(6)]
        if v == "paper":
            assert n == [paper] * 6
        elif v == "few-tracks":
            assert all(5 <= k < default for k in n), n
        elif v == "many-tracks":
            assert all(default < k <= 14 for k in n), n
        else:
            assert n == [default] * 6, (v, n)


def test_stalled_heater_warns_how_far_off_target():
    ses = sim.simulate_variant("stalled-heater", 3)
    b = decode_bytes(ses.data).batch
    seg = segment.auto(b, min_tracks=3)
    short = 34.0 - seg.temperature_c
    assert 0.4 < short < 1.1
    w = next(w for w in seg.warnings if "never reach" in w)
    assert f"{short:.2f} °C short of the target" in w


def test_temperature_steps_and_a_blip_do_not_end_the_usable_region():
    # a settled unit reading in 0.14 °C steps without noise to dither them, with a slow creep and
    # a 3 s excursion of 2 °C (a touch): one settled region from the start to the end
    t = np.arange(0.0, 600.0, 0.1)
    T = 33.8 + 0.3 * (1 - np.exp(-t / 200.0))
    T[(t > 300) & (t < 303)] += 2.0
    Tq = np.round((T - 25.0) / 0.14) * 0.14 + 25.0
    st = segment.temperature_state(t, Tq, 34.0, 0.5)
    assert not st.stalled and len(st.regions) == 1, st.regions
    a, b = st.regions[0]
    assert t[a] < 15.0 and t[b - 1] > 590.0


def test_drops_and_a_gap_keep_the_steps_aligned():
    ses = sim.simulate_variant("dropouts", 0)
    b = decode_bytes(ses.data).batch
    assert len(b) == ses.n_samples
    lost = sum(s.get("dropped", 0) for s in ses.truth.steps)
    assert lost > 1000
    d = np.diff(b.seq.astype(np.int64)) % 65536
    assert int((d - 1).sum()) == lost
