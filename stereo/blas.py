"""The process's BLAS threads: one.

numpy and SciPy call OpenBLAS for every matrix product and decomposition,
and OpenBLAS runs each call of some size on a thread per core, whose threads
then keep spinning for a while after it. The matcher's BLAS calls are many
and small (the 3 x 3 transforms of 10^5 points, the 9-column systems of the
refit, the slanted windows' plane fits), so on a machine whose cores are
busy (the matcher's own two search threads and OpenCV's, a batch's other
workers, other users) each call waits for a thread to be scheduled and the
spinning takes cores from the work, the refit's several times over. One
thread loses next to nothing where the cores are idle, since no call is
large. ``scripts/bench_scale.py`` times a run as the command line starts it.

This module owns that one setting; the command line applies it when it
starts, before numpy is imported, and the processes it starts (a batch's
workers) inherit it. A value the user set in ``OPENBLAS_NUM_THREADS`` stays.
"""

from __future__ import annotations

import os
import sys

VARIABLE = "OPENBLAS_NUM_THREADS"


def single_threaded_blas() -> bool:
    """Have OpenBLAS run on one thread in this process and its children,
    unless ``OPENBLAS_NUM_THREADS`` is set; returns whether it will take
    effect (False once numpy is imported: OpenBLAS reads the variable when
    it is loaded)."""
    if "numpy" in sys.modules:
        return False
    os.environ.setdefault(VARIABLE, "1")
    return os.environ[VARIABLE] == "1"
