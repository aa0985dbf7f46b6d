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


@pytest.fixture
def threaded_executor():
    """A ``nlc.cluster.DaskExecutor`` on two single-threaded workers in this process: the split
    search's dealing and gathering without starting two interpreters (and two torch imports).
    Worker processes, and the user modules they import, are tested through ``nlc.verify --jobs``
    (tests/test_certify.py, tests/test_cli.py)."""
    distributed = pytest.importorskip("dask.distributed", reason="the parallel verifier needs dask: pip install 'dask[distributed]'")
    from nlc.cluster import DaskExecutor
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None,
                                       silence_logs=40)
    with DaskExecutor(distributed.Client(cluster), cluster) as ex:
        yield ex
