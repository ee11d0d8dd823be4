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
