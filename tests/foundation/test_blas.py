"""The BLAS thread setting: OpenBLAS loads with one thread, a user's value stays, too late once numpy is in."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# Run in a fresh interpreter: prints what single_threaded_blas() returned and
# the threads of every OpenBLAS that numpy and SciPy loaded (their own
# get_num_threads), none where no OpenBLAS is loaded.
PROBE = """
import ctypes, re
from stereo.blas import single_threaded_blas
took = single_threaded_blas()
import numpy, scipy.linalg
numpy.ones((200, 200)) @ numpy.ones((200, 200))
paths = sorted(set(re.findall(r"\\S*openblas\\S*\\.so\\S*", open("/proc/self/maps").read())))
threads = []
for path in paths:
    lib = ctypes.CDLL(path)
    for name in ("openblas_get_num_threads", "scipy_openblas_get_num_threads", "scipy_openblas_get_num_threads64_"):
        if hasattr(lib, name):
            threads.append(getattr(lib, name)())
            break
print(took, *threads)
"""


def _probe(**env) -> str:
    clean = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    return subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True,
                          env={**clean, **env}).stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the loaded libraries from /proc")
def test_openblas_loads_with_one_thread():
    took, *threads = _probe().split()
    if not threads:
        pytest.skip("numpy and SciPy use no OpenBLAS here")
    assert took == "True" and set(threads) == {"1"}, (took, threads)


def test_a_value_the_user_set_stays():
    code = "import os\nfrom stereo.blas import single_threaded_blas\nprint(single_threaded_blas(), " \
           "os.environ['OPENBLAS_NUM_THREADS'])"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split() == ["False", "2"]


def test_says_when_it_is_too_late():
    import numpy  # noqa: F401  (this process has loaded it)

    from stereo.blas import single_threaded_blas

    assert single_threaded_blas() is False
