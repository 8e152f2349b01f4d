import numpy as np
import pytest


@pytest.fixture
def rng():
    """The only source of randomness in the tests: fixed seed, fresh per test."""
    return np.random.default_rng(20261213)
