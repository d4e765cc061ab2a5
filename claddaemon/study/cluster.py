"""Chunks of a study as tasks on a Dask distributed cluster (docs/scaling.md).

`DaskScheduler(address=...)` connects to a running scheduler (e.g. one started with
`dask scheduler` and `dask worker` on each machine); `DaskScheduler(workers=N)` starts a
local cluster of N single-threaded worker processes on this machine, bound to 127.0.0.1
with the dashboard off.  Each task is one `chunks.run_chunk` call; its result (metrics of
the chunk's lanes, averaged traces of its kept patients) comes back to this process, which
assembles the study exactly as the single-process runner does.  The noise of a session
depends only on (seed, patient, T_y) and a lane's numbers not on its chunk, so the result
is identical to the single-process run.

dask.distributed is an optional dependency: `pip install 'claddaemon[cluster]'`.
"""

from __future__ import annotations

from typing import Callable, Iterator


class ClusterError(RuntimeError):
    """The cluster cannot be used (not installed, unreachable address); the message says why."""


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ClusterError("--scheduler/--workers need dask.distributed: pip install 'claddaemon[cluster]'") from None
    return distributed


class DaskScheduler:
    """Runs study chunks on a dask.distributed cluster; use as a context manager."""

    def __init__(self, address: str | None = None, workers: int | None = None, processes: bool = True,
                 timeout_s: float = 10.0):
        d = _distributed()
        if (address is None) == (workers is None):
            raise ValueError("give either a scheduler address or a number of local workers")
        self.cluster, self.processes = None, processes
        try:
            if address is None:
                if workers < 1:
                    raise ValueError(f"workers = {workers}: must be at least 1")
                import dask

                # no statistical profiler in the workers (a stack sample every 10 ms, for the dashboard, which is off)
                with dask.config.set({"distributed.worker.profile.enabled": False}):
                    self.cluster = d.LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                                                  host="127.0.0.1", protocol="tcp", dashboard_address=None,
                                                  scheduler_port=0, silence_logs=40)
                self.client = d.Client(self.cluster, timeout=timeout_s)
            else:
                self.client = d.Client(address, timeout=timeout_s)
        except OSError as e:
            self.close()
            raise ClusterError(f"cannot reach the dask scheduler at {address!r}: {e}") from None

    @property
    def address(self) -> str:
        return self.client.scheduler.address

    def n_workers(self) -> int:
        return len(self.client.scheduler_info()["workers"])

    @property
    def local_processes(self) -> bool:
        """True for a cluster of worker processes started here: they share this machine's file system, and each
        has a matplotlib of its own (study.plots.start_figures)."""
        return self.cluster is not None and self.processes

    def run(self, fn: Callable, tasks: list[tuple], collect: Callable) -> None:
        """fn(*task) for every task on the cluster; collect(result, n_done) here as each one finishes."""
        for n, (_, result) in enumerate(self.map_unordered(fn, tasks), 1):
            collect(result, n)

    def map_unordered(self, fn: Callable, tasks: list[tuple]) -> Iterator[tuple[int, object]]:
        """Submit fn(*task) for every task now, in this order; (task index, result) as each one finishes."""
        d = _distributed()
        futures = [self.client.submit(fn, *t, pure=False) for t in tasks]
        index = {f.key: i for i, f in enumerate(futures)}
        return self._results(d.as_completed(futures), index)

    @staticmethod
    def _results(done, index: dict) -> Iterator[tuple[int, object]]:
        for fut in done:
            yield index[fut.key], fut.result()
            fut.release()

    def warm(self, fn: Callable) -> None:
        """fn() as a task on every worker now, not waited for (e.g. chunks.warm_up while the study is being
        prepared; the futures are kept until close, so the tasks are not cancelled)."""
        self._warm = [self.client.submit(fn, pure=False, workers=[w], allow_other_workers=False)
                      for w in self.client.scheduler_info()["workers"]]

    def close(self) -> None:
        """Close the client and a local cluster (again: nothing)."""
        self._warm = []
        client, self.client = getattr(self, "client", None), None
        if client is not None:
            client.close()
        cluster, self.cluster = self.cluster, None
        if cluster is not None:
            cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
