import pytest
import torch

# one torch thread per test process: the suite runs one worker per core (pytest-xdist, setup.cfg),
# and two threads per worker on a busy core run several times slower than one
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield
