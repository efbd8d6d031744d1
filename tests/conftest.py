import os

# One BLAS thread: at these matrix sizes, on two shared cores, OpenBLAS threads only contend.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng() -> np.random.Generator:
    """One seeded generator per test."""
    return np.random.default_rng(20211)


@pytest.fixture(scope="session")
def ucb():
    """The Berkeley L-shaped track."""
    from rhalc_viz.track import Track

    return Track.from_name("ucb")
