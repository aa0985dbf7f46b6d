"""Dask executors for the parallel verifier (``python -m nlc.verify RUN_DIR --jobs N``).

``DaskExecutor`` adapts a ``dask.distributed`` client to the ``map(fn, items) -> list`` that
``falsifiers.verify.branch_and_bound`` deals its frontier out with: ``local(jobs)`` starts a
``LocalCluster`` of single-threaded worker processes on this machine, ``connect(address)``
joins an existing cluster (the same engine as ``benchmarks.synthesis --scheduler``).
"""
from __future__ import annotations

from nlc_registry import ParameterError

__all__ = ["DaskExecutor"]

_INSTALL = "the parallel verifier needs dask: pip install 'dask[distributed]'"


def _distributed():
    try:
        import dask.distributed as dd
    except ImportError:
        raise ParameterError(_INSTALL) from None
    return dd


class DaskExecutor:
    """``map`` over a Dask cluster; a context manager that closes what it started."""

    def __init__(self, client, cluster=None):
        self.client, self.cluster = client, cluster

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def map(self, fn, items):
        futures = self.client.map(fn, list(items), pure=False)
        return self.client.gather(futures)

    @classmethod
    def local(cls, jobs: int) -> "DaskExecutor":
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ParameterError(f"--jobs expects a positive number of worker processes, got {jobs!r}")
        dd = _distributed()
        cluster = dd.LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=40)
        return cls(dd.Client(cluster), cluster)

    @classmethod
    def connect(cls, address: str, timeout: float = 5.0) -> "DaskExecutor":
        dd = _distributed()
        try:
            client = dd.Client(address, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise ParameterError(f"could not reach the Dask scheduler at {address!r} ({e}); start one with "
                             "'dask scheduler' and 'dask worker ADDRESS', or use --jobs N for local processes") from None
        return cls(client)

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
