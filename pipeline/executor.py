"""Where a verb's tasks run: this machine's process pool or a Ray cluster, behind one seam.

`collect`, `dataset` and `evaluate` hand one task per episode or source file to an Executor and
get each result in the driver as its task finishes (`map_unordered`'s on_done). Tasks write
their large outputs themselves (episodes, cache entries) on storage every machine sees and
return small objects, so the driver keeps the steps that must stay in one place: progress,
the manifest and the atomic folder swap. `LocalExecutor` is a forkserver process pool (the
default); `RayExecutor` runs one Ray task per item on the cluster at RAY_ADDRESS, or on a local
Ray instance, and lets Ray retry a task whose worker died (`max_retries`). Ray is imported only
when a RayExecutor is made.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import closing, contextmanager, suppress
from pathlib import Path
from typing import Any, Protocol, TypeVar

from pipeline.errors import ExecutorError

EXECUTORS: tuple[str, ...] = ("local", "ray")
RAY_EXTRA_HINT = "pip install '.[ray]'"
MAX_RETRIES = 3
"""Times Ray reruns a task whose worker process died (an exception a task raises is final)."""
RAY_OBJECT_STORE_BYTES = 256 * 2**20
"""Object store of a local Ray instance: results are small objects, so a small store will do."""
RAY_HEAD_START_S = 180.0
"""How long a local Ray head may take to start (about 15 s on a loaded 2-core machine)."""

T = TypeVar("T")
R = TypeVar("R")

Setup = tuple[Callable[..., None], tuple[Any, ...]]
"""(function, args) that prepares a worker process once, before its first task (e.g. a runtime)."""


class Executor(Protocol):
    """Runs fn(item) for every item in worker processes; the driver gets each result as it ends."""

    name: str

    def map_unordered(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        on_done: Callable[[int, R], None],
        *,
        setup: Setup | None = None,
        label: Callable[[T], str] = str,
        preload: Sequence[str] = (),
    ) -> None:
        """Run fn on every item; call on_done(index of the item, fn(item)) in the driver as
        each task finishes.

        The first failed task (or an exception of on_done, or Ctrl-C) stops the others; the
        task's own exception is raised here. fn and setup
        must be module-level functions (they travel by name); label names an item in Ray's
        task list and in errors; preload names modules the local forkserver imports once.
        """
        ...

    def close(self) -> None:
        """Release the workers (a Ray instance this executor started is shut down)."""
        ...


def _prepare_worker(setup: Setup | None) -> None:
    """Local worker start: leave Ctrl-C to the driver, which stops the pool, then run setup."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if setup is not None:
        setup[0](*setup[1])


class LocalExecutor:
    """This machine's processes: a forkserver pool of `workers`, or inline when workers <= 1."""

    name = "local"

    def __init__(self, workers: int) -> None:
        self.workers = max(1, workers)

    def map_unordered(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        on_done: Callable[[int, R], None],
        *,
        setup: Setup | None = None,
        label: Callable[[T], str] = str,
        preload: Sequence[str] = (),
    ) -> None:
        """See Executor.map_unordered; one item or one worker runs in this process, in order."""
        if self.workers <= 1 or len(items) <= 1:
            if setup is not None:
                setup[0](*setup[1])
            for i, item in enumerate(items):
                on_done(i, fn(item))
            return
        # forkserver: workers fork from a clean server process, never from a parent that may
        # hold threads (torch, BLAS) whose locks a plain fork would copy.
        ctx = multiprocessing.get_context("forkserver")
        if preload:
            ctx.set_forkserver_preload(list(preload))
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(items)),
            mp_context=ctx,
            initializer=_prepare_worker,
            initargs=(setup,),
        )
        pending: dict[Future[R], int] = {pool.submit(fn, item): i for i, item in enumerate(items)}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    index = pending.pop(future)
                    on_done(index, future.result())  # a task's exception is raised here
        finally:
            if pending:  # stopped early (an error, Ctrl-C): stop running tasks now
                # ProcessPoolExecutor has no terminate() before Python 3.14; its worker
                # processes are the private _processes map.
                for process in list(pool._processes.values()):
                    process.terminate()
            pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        """Nothing to release: each map has its own pool."""


# --- Ray --------------------------------------------------------------------------------------

_SETUP_DONE: list[Setup | None] = [None]
"""The setup this Ray worker process last ran (workers are reused across tasks and verbs)."""


def _run_ray_task(fn: Callable[[Any], Any], setup: Setup | None, item: Any) -> Any:
    """Body of every Ray task: run setup once per worker process (and again if it changed)."""
    if setup is not None and _SETUP_DONE[0] != setup:
        setup[0](*setup[1])
        _SETUP_DONE[0] = setup
    return fn(item)


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore Ctrl-C while connecting to Ray: the driver alone handles it, once it can (it
    cancels the tasks, then shuts the instance down)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class LocalRayHead:
    """A local Ray instance (`ray start --head --block`) in a session of its own.

    Ctrl-C in a terminal reaches the whole foreground process group. With `ray.init` the
    instance's services (GCS, raylet) share the driver's group, and a SIGINT that reached them
    sometimes crashed the driver's core worker (exit 1 with a raylet stack trace) before the
    driver could cancel its tasks. In its own session the instance only stops when `stop` says
    so. Its temporary folder `fw-ray-<driver pid>-*` (logs included) goes with it.
    """

    def __init__(self, cpus: int) -> None:
        self.temp_dir = tempfile.mkdtemp(prefix=f"fw-ray-{os.getpid()}-")
        with socket.socket() as probe:  # a free port for the GCS
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        log_path = Path(self.temp_dir) / "head.log"
        command = [
            sys.executable,
            "-m",
            "ray.scripts.scripts",
            "start",
            "--head",
            "--block",
            f"--port={port}",
            "--node-ip-address=127.0.0.1",
            f"--num-cpus={max(1, cpus)}",
            f"--object-store-memory={RAY_OBJECT_STORE_BYTES}",
            "--include-dashboard=false",
            "--disable-usage-stats",
            f"--temp-dir={self.temp_dir}",
        ]
        with log_path.open("w") as log:
            self._process = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=_stop_with_parent(os.getpid()),
            )
        deadline = time.monotonic() + RAY_HEAD_START_S
        while True:
            text = log_path.read_text(errors="replace")
            if "Ray runtime started" in text:
                return
            if self._process.poll() is not None or time.monotonic() > deadline:
                lines = [line for line in text.splitlines() if line.strip()]
                self.stop()
                raise ExecutorError(
                    "cannot start a local Ray instance (ray start --head): "
                    + (lines[-1].strip() if lines else "no output")
                )
            time.sleep(0.1)

    def stop(self) -> None:
        """Stop the instance (SIGTERM to `ray start`, which stops its services; whatever is
        left of its session after 30 s is killed) and remove its temporary folder."""
        if self._process.poll() is None:
            self._process.terminate()
            with suppress(subprocess.TimeoutExpired):
                self._process.wait(timeout=30.0)
        with suppress(ProcessLookupError, PermissionError):  # its session's stragglers, if any
            os.killpg(self._process.pid, signal.SIGKILL)
        self._process.wait()
        shutil.rmtree(self.temp_dir, ignore_errors=True)


def _stop_with_parent(parent: int) -> Callable[[], None] | None:
    """A preexec_fn (Linux) that has the kernel send SIGTERM to the child when the driver
    process `parent` dies, and exits at once when it already has.

    Why: a driver that dies without running `LocalRayHead.stop` (SIGKILL, an abort in Ray's
    core worker) left its local Ray instance running, in a session of its own, for good: six
    such heads were found after the Ctrl-C test's Ray crash. `ray start --block` stops its
    services on SIGTERM. The signal follows the thread that started the head, so an executor
    made in a short-lived thread would lose its head with that thread; the CLI makes it in the
    main thread.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    # Looked up here, in the driver: the child between fork and exec only makes the call (an
    # import there could wait for good on a lock another driver thread held at the fork).
    prctl = ctypes.CDLL(None).prctl
    pr_set_pdeathsig = 1

    def stop_with_parent() -> None:
        prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:  # the driver died before prctl took effect
            os._exit(1)

    return stop_with_parent


def _check_reachable(address: str) -> None:
    """ExecutorError (one line) when RAY_ADDRESS is host:port and nothing listens there; Ray
    itself would retry for minutes and log each try."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "/" in host:
        return  # "auto", "ray://...": left to Ray
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ExecutorError(
            f"cannot reach the Ray cluster at RAY_ADDRESS={address}: {reason} "
            "(ray start --head there, or unset RAY_ADDRESS for a local instance)"
        ) from None


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ExecutorError(
            f"--executor ray needs Ray, which is not installed: {RAY_EXTRA_HINT}"
        ) from None
    return ray


class RayExecutor:
    """One Ray task per item, on the cluster at RAY_ADDRESS or on a local Ray instance.

    A local instance (`LocalRayHead`, in a session of its own) gets `cpus` CPUs, no dashboard
    and workers' output in Ray's log files, not on the console. If Ray is already initialised
    in this process, that instance is used (and left running by close).
    """

    name = "ray"

    def __init__(self, cpus: int, *, max_retries: int = MAX_RETRIES) -> None:
        self._ray = ray = _import_ray()
        self.max_retries = max_retries
        self._started = False
        self._closed = False
        self._head: LocalRayHead | None = None
        if not ray.is_initialized():
            address = os.environ.get("RAY_ADDRESS") or None
            if address is not None:
                _check_reachable(address)
            else:  # a new instance, never a `ray start` cluster ray.init would find by itself
                self._head = LocalRayHead(cpus)
            try:
                with _sigint_ignored():
                    ray.init(
                        address=address or self._head.address,  # type: ignore[union-attr]
                        log_to_driver=False,
                        configure_logging=False,
                    )
            except BaseException as exc:
                if self._head is not None:
                    self._head.stop()
                if not isinstance(exc, ConnectionError):
                    raise
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise ExecutorError(f"cannot connect to Ray at {address}: {first}") from None
            self._started = True
        self._task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(
            _run_ray_task
        )

    def map_unordered(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        on_done: Callable[[int, R], None],
        *,
        setup: Setup | None = None,
        label: Callable[[T], str] = str,
        preload: Sequence[str] = (),
    ) -> None:
        """See Executor.map_unordered; every item is one Ray task, finished ones come first."""
        ray = self._ray
        if self._closed:
            raise ExecutorError("the Ray executor is closed (its tasks were stopped)")
        pending: dict[Any, int] = {
            self._task.options(name=label(item)).remote(fn, setup, item): i
            for i, item in enumerate(items)
        }
        try:
            while pending:
                finished, _ = ray.wait(list(pending), num_returns=1)
                for ref in finished:
                    index = pending.pop(ref)
                    on_done(index, self._get(ref, label(items[index])))
        finally:
            if pending:  # stopped early (an error, Ctrl-C): stop the other tasks
                self._stop_tasks(list(pending))

    def _stop_tasks(self, refs: list[Any]) -> None:
        """Stop running tasks before the caller cleans up what they write.

        On a local instance of our own, the instance goes: its workers die with it. There,
        `ray.cancel` of a task whose reply is in flight sometimes crashed the driver (Ray 2.58,
        `task_manager.cc: Check failed: it != submissible_tasks_.end() Tried to complete task
        that was not pending`, a cancel/reply race; ray-project/ray#54846), about 1 Ctrl-C in 3
        on 2 cores. On a shared cluster the instance stays, so the tasks are cancelled.
        """
        if self._head is not None:
            self.close()
            return
        for ref in refs:
            self._ray.cancel(ref, force=True)
        self._ray.wait(refs, num_returns=len(refs), timeout=10.0)

    def _get(self, ref: Any, name: str) -> Any:
        """A task's result; its own exception re-raised, Ray's failures as one ExecutorError."""
        exceptions = self._ray.exceptions
        try:
            return self._ray.get(ref)
        except exceptions.RayTaskError as exc:
            if isinstance(exc.cause, Exception):
                raise exc.cause from None
            raise ExecutorError(f"ray task {name}: {type(exc.cause).__name__}") from None
        except exceptions.RayError as exc:  # a worker or node died and retries ran out, ...
            text = str(exc).strip()
            first = text.splitlines()[0] if text else ""
            raise ExecutorError(
                f"ray task {name} failed after max_retries={self.max_retries}: "
                f"{type(exc).__name__}: {first}"
            ) from None

    def close(self) -> None:
        """Shut down the Ray instance if this executor started it."""
        self._closed = True
        if self._started:
            self._ray.shutdown()
            self._started = False
        if self._head is not None:
            self._head.stop()
            self._head = None


def executor_scope(name: str, workers: int) -> closing[Executor]:
    """`with executor_scope(name, workers) as ex:` an Executor that is closed on leaving."""
    return closing(make_executor(name, workers))


def make_executor(name: str, workers: int) -> Executor:
    """The executor called `name` (EXECUTORS); workers: local processes or local Ray CPUs."""
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(workers)
    raise ExecutorError(f"executor {name!r} is unknown (have: {', '.join(EXECUTORS)})")


__all__ = [
    "EXECUTORS",
    "MAX_RETRIES",
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "Setup",
    "executor_scope",
    "make_executor",
]
