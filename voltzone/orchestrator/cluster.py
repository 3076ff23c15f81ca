"""Studies on a Dask distributed cluster (``voltzone study --scheduler tcp://HOST:PORT``).

The cluster is Dask's own: start a scheduler (``dask scheduler``) and workers (``dask worker
tcp://HOST:8786 --nthreads 1``, with ``OMP_NUM_THREADS=1``) wherever voltzone is installed.  The
study hands each case to the cluster's executor and writes what comes back; Dask re-runs the
cases of a worker that is lost.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from concurrent.futures import Executor
from contextlib import contextmanager

from voltzone.errors import InputError

ADDRESS = re.compile(r"^(tcp|tls|ws|wss)://\S+$")
CONNECT_TIMEOUT_S = 10.0
WORKER_WAIT_S = 60.0


@contextmanager
def dask_executor(address: str) -> Iterator[tuple[Executor, int]]:
    """An executor on the cluster of the scheduler at ``address`` and its worker threads; a scheduler
    that cannot be reached, or has no worker within a minute, is a one-line error."""
    if not ADDRESS.match(address):
        raise InputError("--scheduler", "scheduler", address, "a Dask scheduler address such as tcp://HOST:8786")
    try:
        from distributed import Client
    except ImportError:
        raise InputError("--scheduler", "scheduler", address,
                         "needs the Dask distributed package: pip install 'voltzone[dask]'") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError("--scheduler", "scheduler", address, f"cannot reach the Dask scheduler ({reason})") from None
    try:
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            raise InputError("--scheduler", "scheduler", address,
                             f"the scheduler has no worker after {WORKER_WAIT_S:g} s") from None
        executor = client.get_executor(pure=False)
        try:
            yield executor, sum(client.nthreads().values())
        except BaseException:  # Ctrl-C or an error: the cases under way are cancelled, resume re-runs them
            executor.shutdown(wait=False)
            raise
    finally:
        client.close()


__all__ = ["dask_executor"]
