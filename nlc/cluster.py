"""Dask executors for the parallel verifier (``python -m nlc.verify RUN_DIR --jobs N``).

``DaskExecutor`` adapts a ``dask.distributed`` client to the ``map(fn, items) -> list`` that
``falsifiers.verify.branch_and_bound`` deals its frontier out with: ``local(jobs)`` starts a
``LocalCluster`` of single-threaded worker processes on this machine, ``connect(address)``
joins an existing cluster (the same engine as ``benchmarks.synthesis --scheduler``).

The user modules this process imported (``--import``, ``nlc.plugins.imported``) are imported
on every worker before it takes work (a worker plugin, so workers that join later get them
too): the networks and systems a search ships are pickled by reference to their classes, and
a worker without the module cannot unpickle them. On a remote cluster a file given to
``--import`` must exist at the same absolute path on the workers' machines.
"""
from __future__ import annotations

import logging

from nlc_registry import ParameterError, RunFailure

__all__ = ["ClusterLost", "DaskExecutor"]

_INSTALL = "the parallel verifier needs dask: pip install 'dask[distributed]'"


def _distributed():
    try:
        import dask.distributed as dd
    except ImportError:
        raise ParameterError(_INSTALL) from None
    return dd


def _imports_plugin(names):
    """A Dask worker plugin that imports the user modules ``names`` on each worker."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class Imports(WorkerPlugin):
        idempotent = True

        def __init__(self, names):
            self.names = list(names)

        def setup(self, worker=None):
            from nlc.plugins import import_modules
            import_modules(self.names)

    return Imports(names)


class ClusterLost(RunFailure):
    """The cluster stopped answering during a search."""


class DaskExecutor:
    """``map`` over a Dask cluster; a context manager that closes what it started."""

    def __init__(self, client, cluster=None):
        self.client, self.cluster = client, cluster
        from .plugins import imported
        names = imported()
        if names:
            client.register_plugin(_imports_plugin(names), name="nlc-imports")

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def map(self, fn, items):
        """``[fn(item) for item in items]`` on the cluster; a cluster lost on the way (a worker
        killed, the scheduler gone) is a :class:`ClusterLost`, an error raised by ``fn`` itself
        keeps its type."""
        import asyncio

        from distributed import KilledWorker
        try:
            futures = self.client.map(fn, list(items), pure=False)
            return self.client.gather(futures)
        except (KilledWorker, OSError, TimeoutError, asyncio.CancelledError) as e:
            raise ClusterLost(f"the Dask cluster failed during the search ({type(e).__name__}: {e}); "
                              "nothing was certified") from e

    @classmethod
    def local(cls, jobs: int) -> "DaskExecutor":
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ParameterError(f"--jobs expects a positive number of worker processes, got {jobs!r}")
        dd = _distributed()
        # the workers log only what is CRITICAL: a failed search reaches the client as an
        # exception (:meth:`map`, ClusterLost), while a worker whose heartbeat meets the
        # scheduler already shutting down logs an ERROR with a traceback on this process's
        # stderr after a search that succeeded (seen once in tests/test_cli.py on a loaded
        # machine, at logging.ERROR)
        cluster = dd.LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=logging.CRITICAL)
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
