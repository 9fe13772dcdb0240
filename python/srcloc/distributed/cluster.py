"""Ray underneath :mod:`srcloc.distributed.scenes`: start or join a Ray, run one task per
job and hand the results over as they come; Ctrl-C cancels every task still running.

``address=None`` starts a local Ray sized to this machine (loopback only, no dashboard) and
shuts it down at the end; ``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"`` join a cluster
started with ``ray start``. Ray is the optional extra ``srcloc[distributed]``; it is imported
only here, on first use.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable
from typing import Any

from srcloc.errors import InputError

# A task is retried this often when its worker process dies (OOM kill, lost node); a scene's
# own error (bad data) is not retried: it would fail the same way again.
MAX_RETRIES = 2
# How often the loop over running tasks looks for a Ctrl-C (seconds).
WAIT_POLL_S = 0.5


def _worker_env(threads: int) -> dict[str, str]:
    """Environment of a task's worker process, set before Python (and torch) start in it."""
    return {
        # Spin-waiting OpenMP threads make shared cores 3-25x slower (see srcloc/__init__).
        "OMP_WAIT_POLICY": "PASSIVE",
        "OMP_NUM_THREADS": str(threads),
        "RAYON_NUM_THREADS": str(threads),  # the Rust cores' pool, sized on first use
    }


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")


@contextlib.contextmanager
def _environ(**values: str):
    """Set environment variables for the block; the old values come back after it."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _connect(address: str | None, cpus_per_scene: int):
    """Start (address None) or join a Ray; returns the module and whether we own the Ray."""
    import logging

    if address is None and cpus_per_scene > (os.cpu_count() or 1):
        raise InputError(f"cpus_per_scene: {cpus_per_scene} > this machine's {os.cpu_count()}")
    # Ray binds its servers to the node's IP, the primary interface on Linux; the first flag
    # (read when ray is first imported) makes a one-machine Ray use loopback instead. The Ray
    # processes keep the values they start with; later child processes do not see them.
    local = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
    with _environ(**(local if address is None or _is_loopback(address) else {})):
        try:
            import ray
        except ImportError:
            raise InputError("map-many needs Ray: pip install 'srcloc[distributed]'") from None
        if ray.is_initialized():  # a caller's own Ray session: use it, leave it running
            return ray, False
        try:
            if address is None:
                # "local": a new Ray even where `ray start` left one running on this machine.
                ray.init(
                    "local",
                    num_cpus=os.cpu_count(),
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                )
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            where = "a local Ray" if address is None else f"the Ray cluster at {address!r}"
            raise InputError(f"cannot start or join {where}: {_one_line(exc)}") from None
    return ray, True


def check_cpus(cpus_per_scene: int) -> None:
    """An :class:`srcloc.InputError` naming ``cpus_per_scene`` unless it is an int >= 1."""
    if isinstance(cpus_per_scene, bool) or not isinstance(cpus_per_scene, int):
        raise InputError(f"cpus_per_scene: expected an integer, got {cpus_per_scene!r}")
    if cpus_per_scene < 1:
        raise InputError(f"cpus_per_scene: must be >= 1, got {cpus_per_scene}")


def run_tasks(
    address: str | None,
    jobs: dict[str, tuple[Callable, tuple]],
    cpus_per_scene: int,
    on_result: Callable[[str, Any], None],
    on_error: Callable[[str, str], None],
    progress: bool,
) -> None:
    """One Ray task per job (scene → function, args); results handed over as they come.

    Ctrl-C cancels every task still running (their workers are killed) and re-raises.
    """
    from tqdm.auto import tqdm

    if not jobs:
        return
    ray, owned = _connect(address, cpus_per_scene)
    try:
        options = dict(
            num_cpus=cpus_per_scene,
            max_retries=MAX_RETRIES,
            runtime_env={"env_vars": _worker_env(cpus_per_scene)},
        )
        pending = {
            ray.remote(fn).options(**options).remote(*args): scene
            for scene, (fn, args) in jobs.items()
        }
        with (
            tqdm(total=len(pending), desc="scenes", unit="scene", disable=not progress) as bar,
            _interrupt_flag() as interrupted,
        ):
            try:
                while pending:
                    if interrupted.is_set():
                        raise KeyboardInterrupt
                    ready, _ = ray.wait(list(pending), num_returns=1, timeout=WAIT_POLL_S)
                    if not ready:
                        continue
                    ref = ready[0]
                    scene = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # a bug, not bad data
                        on_error(scene, _one_line(exc.cause or exc))
                    except ray.exceptions.RayError as exc:  # died more than MAX_RETRIES times
                        on_error(scene, _one_line(exc))
                    else:
                        if isinstance(result, str):
                            on_error(scene, result)
                        else:
                            on_result(scene, result)
                    bar.update()
            except KeyboardInterrupt:
                for ref in pending:
                    ray.cancel(ref, force=True)
                raise
    finally:
        if owned:
            ray.shutdown()


@contextlib.contextmanager
def _interrupt_flag():
    """A flag that Ctrl-C sets, in place of raising KeyboardInterrupt wherever the main
    thread happens to be: a KeyboardInterrupt raised inside Ray's waiting could be lost,
    and map-many then ran to the end (the issue #19 note has the runs). Off the main
    thread, where no handler can be set, Ctrl-C keeps its default."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = signal.signal(signal.SIGINT, lambda *_: flag.set())
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def _is_loopback(address: str) -> bool:
    """Whether a cluster address names this machine's loopback (``127.x.y.z:port``,
    ``localhost:port``): joining one takes the same flag as a local Ray, or the driver's
    node IP (the primary interface) does not match the cluster's."""
    host = address.removeprefix("ray://").rsplit(":", 1)[0]
    return host == "localhost" or host.startswith("127.")
