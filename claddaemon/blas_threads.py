"""One BLAS / OpenMP thread unless the user set them; imported by the entry points before numpy.

The models are 4x4 (5x5 with integral action): on a loaded machine a threaded OpenBLAS made each
`scipy.linalg.expm` take 15-20 ms instead of 0.03 ms (a paced session's skipped stretch is integrated
by one).  Imported first by `claddaemon` (claddaemon/cli.py) and `claddaemon-sim` (sim_devices/cli.py);
also set in deploy/claddaemon@.service.  Importing it after numpy has no effect.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
