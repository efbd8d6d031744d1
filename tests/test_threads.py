"""BLAS threads are limited at run time, after numpy has loaded its BLAS (as in a notebook)."""

import subprocess
import sys

import pytest

from rhalc_viz.threads import limit_blas_threads


def test_limit_after_numpy_is_loaded_reaches_every_blas():
    code = (
        "import numpy, threadpoolctl\n"
        "from rhalc_viz.threads import limit_blas_threads\n"
        "limit_blas_threads(1)\n"
        "blas = threadpoolctl.threadpool_info()\n"
        "assert blas and all(lib['num_threads'] == 1 for lib in blas if lib['user_api'] == 'blas'), blas\n"
    )
    env = {"PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "2"}  # the environment asks for 2
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_limit_needs_a_whole_positive_number(n):
    with pytest.raises(ValueError, match="whole number of threads"):
        limit_blas_threads(n)
