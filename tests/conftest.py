import os
import sys
from pathlib import Path

# One BLAS thread per test process, set before numpy is first imported (no plugin imports it
# earlier). OpenBLAS starts a thread per core by default; on the fits' small matrices (the thermal
# fit's 120 x 120 block covariances) with two xdist workers on two cores, the threads contend and
# spin: measured, the suite's CPU time with them was much larger (see the commit message). A
# caller's own setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).parent))


# --- xdist balance -------------------------------------------------------------------------------
# The modules with the long sessions first, each kept whole and in its own order (a module's
# fixtures are then made once per worker, as before), the quick ones after them: xdist's load
# scheduling hands each worker runs of consecutive tests, so the run now ends on the short tests on
# both workers, not on the last long sessions on one (test_session_auto, test_tui, test_variants
# came last in the alphabet). A scheduling hint only: a module missing here just runs later.
HEAVY_MODULES = (
    "test_procedure.py", "test_session_auto.py", "test_tui.py", "test_variants.py", "test_faults.py",
    "test_session_long_static.py", "test_many_pose.py", "test_report.py", "test_thermal_scale.py",
    "test_import.py", "test_protocol.py", "test_stream.py",
)


def pytest_collection_modifyitems(session, config, items):
    """The heavy modules first (stable: every module keeps its tests' order); the same order on
    every worker."""
    rank = {m: i for i, m in enumerate(HEAVY_MODULES)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))
