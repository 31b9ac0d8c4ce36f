"""Where a sweep's episodes run: local worker processes (the default) or Ray tasks.

An :class:`Executor` maps a picklable function over a list of items and yields ``(index,
result)`` pairs as results complete; :mod:`swarm.evaluation` puts them back in item order, so
a sweep's numbers and logs do not depend on which executor ran it or which episode finished
first (every episode is seeded by its own scenario).

- ``local`` (:class:`LocalExecutor`): ``--workers`` spawned one-thread processes on this
  machine (1: in this process).
- ``ray`` (:class:`RayExecutor`): one Ray task per item, ``num_cpus=1`` each.  Without
  ``--address`` it starts a private local Ray instance with ``--workers`` CPUs; with one it
  joins that cluster (``host:port``, ``auto``, or ``ray://host:port`` for Ray Client), whose
  CPUs then bound the parallelism.  Every node needs this project importable at the same
  version (the cluster's image, or ``ray job submit --working-dir . -- swarm eval ...
  --executor ray --address auto``).

Commands add the flags with :func:`add_executor_args` and open the executor for their whole
run with :func:`uses_executor`; Ray is imported only when asked for, so it stays an optional
extra (``pip install '.[ray]'``).
"""

from __future__ import annotations

import argparse
import functools
import logging
import multiprocessing
import socket
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Generator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

from .errors import UsageError

__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "RayExecutor", "add_executor_args", "executor_from_args",
           "uses_executor", "one_thread"]

EXECUTORS = ("local", "ray")
"""The values of ``--executor``."""

_REACH_TIMEOUT_S = 5.0
"""How long the address check waits for a TCP connection (Ray itself would retry for minutes)."""


def one_thread() -> None:
    """Worker setup: one torch thread per worker, so ``workers`` processes share the cores
    instead of oversubscribing them (the learned planner runs torch every tick) and every
    worker computes with the same thread count."""
    try:
        import torch
    except ImportError:  # the classical planners do not need it
        return
    torch.set_num_threads(1)


def _local_worker() -> None:
    """A local pool worker: :func:`one_thread`, and on Linux the worker is killed when the
    parent dies (a SIGTERM to ``swarm eval`` would leave spawned workers running otherwise).
    Not for Ray workers: Ray manages their lives, and the signal follows the thread that
    started a process, which in Ray's raylet ends long before the worker should."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except OSError:
            pass
    one_thread()


class Executor(ABC):
    """Runs ``fn`` over items somewhere; a context manager that releases what it started."""

    @abstractmethod
    def imap(self, fn: Callable[[Any], Any], items: list) -> Generator[tuple[int, Any], None, None]:
        """``(index, fn(items[index]))`` for every item, in the order they complete; an error
        in any item is raised here, and closing the iterator early cancels unstarted work."""

    @abstractmethod
    def close(self) -> None:
        """Release what this executor started."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


class LocalExecutor(Executor):
    """``workers`` spawned one-thread processes on this machine (1: this process), started on
    the first map and kept for the next ones (worker start-up, torch's import included, is paid
    once per command, not once per planner) until :meth:`close`."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def imap(self, fn: Callable[[Any], Any], items: list) -> Generator[tuple[int, Any], None, None]:
        if self.workers <= 1:
            yield from enumerate(map(fn, items))
            return
        if self._pool is None:
            # spawn, not fork: a parent that already ran torch (OpenMP threads) deadlocks forked workers
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_local_worker)
        index = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
        pending = set(index)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=index.__getitem__):
                    yield index[fut], fut.result()
        finally:
            for fut in pending:
                fut.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


def _ray_task(fn: Callable[[Any], Any], item: Any) -> Any:
    """One item in a Ray worker, set up like a local worker (same torch thread count)."""
    one_thread()
    return fn(item)


def _check_reachable(address: str) -> None:
    """A one-line :class:`UsageError` when nothing accepts TCP at ``address`` (``host:port`` or
    ``ray://host:port``), before Ray would retry it for minutes; ``auto`` is Ray's to find."""
    if address == "auto":
        return
    parts = urlsplit(address if "://" in address else f"ray-gcs://{address}")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or port is None:
        raise UsageError(f"--address {address}: expected host:port, ray://host:port or auto")
    try:
        socket.create_connection((host, port), timeout=_REACH_TIMEOUT_S).close()
    except OSError as exc:
        raise UsageError(f"--address {address}: cannot reach a Ray cluster there ({exc.strerror or exc})") from None


class RayExecutor(Executor):
    """One Ray task (``num_cpus=1``) per item on a local Ray instance of ``workers`` CPUs, or
    on the cluster at ``address``.  Ray starts on the first map (commands check their inputs
    first) and is shut down on :meth:`close` if this executor started it."""

    def __init__(self, workers: int, address: str | None = None) -> None:
        try:
            import ray  # noqa: F401  (checked here: the error belongs to the flag, not to an episode)
        except ImportError:
            raise UsageError("--executor ray needs the ray package: pip install 'swarm-explore[ray]'") from None
        if address:
            _check_reachable(address)
        self.workers, self.address = workers, address
        self._started = False

    def _init(self) -> None:
        import ray

        if ray.is_initialized():  # a caller's own Ray session: use it, leave it running
            return
        quiet: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
        try:
            if self.address:
                ray.init(address=self.address, **quiet)
            else:  # "local" always starts a private instance, even where RAY_ADDRESS names a cluster
                ray.init(address="local", num_cpus=self.workers, **quiet)
        except (ConnectionError, RuntimeError, ValueError, ImportError) as exc:
            where = f"--address {self.address}" if self.address else "--executor ray"
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise UsageError(f"{where}: Ray did not start: {first}") from None
        self._started = True

    def imap(self, fn: Callable[[Any], Any], items: list) -> Generator[tuple[int, Any], None, None]:
        import ray

        self._init()
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        fn_ref = ray.put(fn)
        index = {task.remote(fn_ref, item): i for i, item in enumerate(items)}
        pending = list(index)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        # the item's own exception, as a local worker would raise it (not Ray's traceback dump)
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, BaseException):
                            raise cause from None
                        raise
                    yield index[ref], result
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started = False


def add_executor_args(p: argparse.ArgumentParser) -> None:
    """``--executor local|ray`` and ``--address A`` (read by :func:`executor_from_args`; the
    parser must also have ``--workers``)."""
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="where episodes run: local worker processes, or Ray tasks (a local Ray instance of "
                        "--workers CPUs, or the cluster at --address)")
    p.add_argument("--address", default=None, metavar="A",
                   help="with --executor ray: the cluster to join (host:port, auto, or ray://host:port)")


def executor_from_args(args: argparse.Namespace) -> Executor:
    """The executor ``args.executor`` / ``args.address`` / ``args.workers`` name (local when absent)."""
    kind = getattr(args, "executor", "local")
    address = getattr(args, "address", None)
    workers = int(getattr(args, "workers", 1))
    if kind == "ray":
        return RayExecutor(workers, address)
    if kind != "local":
        raise UsageError(f"--executor {kind}: expected one of {', '.join(EXECUTORS)}")
    if address:
        raise UsageError(f"--address {address} needs --executor ray")
    return LocalExecutor(workers)


def uses_executor(main: Callable[[argparse.Namespace, Executor], int]) -> Callable[[argparse.Namespace], int]:
    """``main(args, executor)`` as a command ``main(args)``: the executor its flags name, open for
    the whole command (one Ray start, however many planners) and closed however it ends."""

    @functools.wraps(main)
    def command(args: argparse.Namespace) -> int:
        with executor_from_args(args) as executor:
            return main(args, executor)

    return command
