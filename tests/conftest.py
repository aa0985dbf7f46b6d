import pytest
import torch

# one torch thread per test process: the suite runs one worker per core (pytest-xdist, setup.cfg),
# and two threads per worker on a busy core run several times slower than one
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


@pytest.fixture
def short_simulation(monkeypatch):
    """The summary simulates 5 s of closed loop instead of ``nlc.report.SIM_TIME`` (50 s, 5,000
    RK4 steps: most of an end-to-end test's time). For tests of what the summary and the
    figures hold, not of how far the trajectories got."""
    import nlc.report
    monkeypatch.setattr(nlc.report, "SIM_TIME", 5.0)
