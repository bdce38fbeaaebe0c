"""Settings for the whole test session."""

import os

# Every Ray cluster the tests start is their own, on loopback. Ray reads its auth mode once,
# when it is first imported, and the test modules that import it are all imported while
# pytest collects: a test that sets the variable for itself is too late.
os.environ["RAY_AUTH_MODE"] = "disabled"

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
