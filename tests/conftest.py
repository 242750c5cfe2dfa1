import pyro
import pytest
import torch

import ghp_pyro  # noqa: F401  (registers the envs)


@pytest.fixture(autouse=True)
def fresh_pyro():
    """Every test starts with an empty global param store and fixed seeds."""
    pyro.clear_param_store()
    pyro.set_rng_seed(0)
    torch.set_num_threads(2)
    yield
    pyro.clear_param_store()
