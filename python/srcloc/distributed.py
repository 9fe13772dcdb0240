"""Map and evaluate many scenes on a Ray cluster: one Ray task per scene (issue #19).

``address=None`` starts a local Ray sized to this machine (loopback only, no dashboard) and
shuts it down at the end; ``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"`` join a cluster
started with ``ray start``. Workers never write into ``out_dir``: a task returns its model
to the driver, which writes it atomically, so a cluster needs no shared file system and a
cancelled or killed task leaves no partial file. Ray is the optional extra
``srcloc[distributed]``; it is imported only here, on first use.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import re
import signal
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from srcloc.errors import InputError, SrclocError
from srcloc.fileio import atomic_write
from srcloc.specs import expand_specs, parse_spec

MODEL_SUFFIX = ".srcloc"
SUMMARY_STEM = "summary"  # summary.json and summary.csv beside the models / reports
# A task is retried this often when its worker process dies (OOM kill, lost node); a scene's
# own error (bad data) is not retried: it would fail the same way again.
MAX_RETRIES = 2
# Test-only (tests/test_distributed.py): the first task attempt to create this file exits as
# a crashed worker would, so the retry path is exercised on a real Ray.
_FAIL_HOOK_ENV = "SRCLOC_TEST_FAIL_FIRST_ATTEMPT"


@dataclasses.dataclass
class MapRow:
    """One scene of :func:`map_scenes`; ``status`` is mapped, skipped (resumed) or failed."""

    scene: str
    spec: str
    status: str
    frames: int | None = None
    mapping_s: float | None = None
    holdout_leaf_accuracy: float | None = None
    size_mb: float | None = None
    error: str | None = None


@dataclasses.dataclass
class EvalRow:
    """One scene of :func:`evaluate_scenes`; recalls are fractions of the queries."""

    scene: str
    spec: str
    status: str
    queries: int | None = None
    median_t_cm: float | None = None
    median_r_deg: float | None = None
    recall_5cm_5deg: float | None = None
    failures: int | None = None
    error: str | None = None


def scene_name(spec: str) -> str:
    """The file stem of a spec's model: its scene folder's name, ``synthetic-SEED``, ..."""
    kind, path = parse_spec(spec)
    name = f"synthetic-{path or 0}" if kind == "synthetic" else Path(path).name
    if not name or not re.fullmatch(r"[\w.+-]+", name) or name.startswith("."):
        raise InputError(f"dataset spec {spec!r}: cannot name a model file after {name!r}")
    return name


def _named(specs: Sequence[str]) -> dict[str, str]:
    """Scene name → spec, after expanding roots; two specs of one name are an error."""
    if isinstance(specs, str):
        raise InputError("specs: expected a list of dataset specs, got one string")
    named: dict[str, str] = {}
    for spec in expand_specs(list(specs)):
        name = scene_name(spec)
        if name in named:
            raise InputError(f"dataset specs {named[name]!r} and {spec!r}: both name {name!r}")
        named[name] = spec
    if not named:
        raise InputError("specs: no dataset spec given")
    return named


# ---------------------------------------------------------------------------------------------
# What runs inside a Ray worker
# ---------------------------------------------------------------------------------------------


def _worker_env(threads: int) -> dict[str, str]:
    """Environment of a task's worker process, set before Python (and torch) start in it."""
    return {
        # Spin-waiting OpenMP threads make shared cores 3-25x slower (see srcloc/__init__).
        "OMP_WAIT_POLICY": "PASSIVE",
        "OMP_NUM_THREADS": str(threads),
        "RAYON_NUM_THREADS": str(threads),  # the Rust cores' pool, sized on first use
    }


def _fail_first_attempt() -> None:
    marker = os.environ.get(_FAIL_HOOK_ENV)
    if marker:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
        os._exit(1)


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")


def _model_bytes(model) -> bytes:
    """The model file's bytes, as SceneModel.save writes them (through a temp file)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"model{MODEL_SUFFIX}"
        model.save(path)
        return path.read_bytes()


def _map_task(spec: str, config: dict, shots: int | None, threads: int):
    """Map one scene; returns (model file bytes, model info), or a bad scene's one-line error.

    Bytes, not the SceneModel: arrays that come out of Ray's object store are read-only.
    """
    _fail_first_attempt()
    import torch

    from srcloc.data import few_shot
    from srcloc.mapping import MapConfig, map_scene
    from srcloc.specs import open_dataset

    torch.set_num_threads(threads)
    try:
        dataset = open_dataset(spec)
        frames = few_shot(dataset.train, shots or dataset.few_shot_count or 20)
        model = map_scene(frames, MapConfig.from_dict(config))
    except SrclocError as exc:
        return str(exc).splitlines()[0]
    return _model_bytes(model), model.info


def _eval_task(model_bytes: bytes, spec: str, threads: int, seed: int):
    """Localize one scene's test split; returns the Report, or a one-line error."""
    import tempfile

    import torch

    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig
    from srcloc.scene_model import SceneModel
    from srcloc.specs import open_dataset

    torch.set_num_threads(threads)
    try:
        with tempfile.TemporaryDirectory() as tmp:  # load() checks the file's checksums
            path = Path(tmp) / f"model{MODEL_SUFFIX}"
            path.write_bytes(model_bytes)
            model = SceneModel.load(path)
        dataset = open_dataset(spec)
        config = LocalizeConfig(seed=seed, num_threads=threads)
        return evaluate(model, dataset.test, config, progress=False)
    except SrclocError as exc:
        return str(exc).splitlines()[0]


# ---------------------------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------------------------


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


def _check_cpus(cpus_per_scene: int) -> None:
    if isinstance(cpus_per_scene, bool) or not isinstance(cpus_per_scene, int):
        raise InputError(f"cpus_per_scene: expected an integer, got {cpus_per_scene!r}")
    if cpus_per_scene < 1:
        raise InputError(f"cpus_per_scene: must be >= 1, got {cpus_per_scene}")


def _run(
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


# How often the loop over running tasks looks for a Ctrl-C (seconds).
WAIT_POLL_S = 0.5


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


def _finite(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _write_summary(out_dir: Path, rows: list) -> None:
    """summary.json and summary.csv in `out_dir`, each written atomically."""
    records = [{k: _finite(v) for k, v in dataclasses.asdict(r).items()} for r in rows]
    with atomic_write(out_dir / f"{SUMMARY_STEM}.json", "w") as out:
        json.dump({"scenes": records}, out, indent=2)
    with atomic_write(out_dir / f"{SUMMARY_STEM}.csv", "w", newline="") as out:
        writer = csv.DictWriter(out, fieldnames=[f.name for f in dataclasses.fields(rows[0])])
        writer.writeheader()
        writer.writerows(records)


def _map_row(scene: str, spec: str, status: str, info: dict, path: Path) -> MapRow:
    return MapRow(
        scene,
        spec,
        status,
        frames=info.get("n_frames"),
        mapping_s=info.get("timings", {}).get("total_s"),
        holdout_leaf_accuracy=_finite(info.get("holdout_leaf_accuracy")),
        size_mb=path.stat().st_size / 1e6,
    )


def map_scenes(
    specs: Sequence[str],
    config=None,
    out_dir: str | os.PathLike = "models",
    address: str | None = None,
    cpus_per_scene: int = 2,
    *,
    shots: int | None = None,
    force: bool = False,
    progress: bool = True,
) -> list[MapRow]:
    """Map every scene of `specs` into ``out_dir/<scene>.srcloc``, one Ray task per scene.

    `shots` mapping frames per scene (default: the dataset's few-shot count, else 20); each
    task runs ``map_scene`` with ``config`` (default ``MapConfig()``) on ``cpus_per_scene``
    threads. A scene whose model file exists and loads is skipped unless `force`. Returns the
    summary rows, also written to ``out_dir/summary.{json,csv}``; a bad scene is a row with
    its one-line error while the others go on.
    """
    from srcloc.mapping import MapConfig
    from srcloc.scene_model import SceneModel

    _check_cpus(cpus_per_scene)
    if shots is not None and (isinstance(shots, bool) or not isinstance(shots, int) or shots < 1):
        raise InputError(f"shots: must be a positive integer, got {shots!r}")
    named = _named(specs)
    base = (config or MapConfig()).validate()
    # Seeded as the caller asked; threads and progress bars belong to the worker.
    task_config = dataclasses.replace(base, num_threads=cpus_per_scene, progress=False).to_dict()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, MapRow] = {}
    jobs = {}
    for scene, spec in named.items():
        path = out / f"{scene}{MODEL_SUFFIX}"
        if path.exists() and not force:
            try:
                info = SceneModel.load(path).info
                rows[scene] = _map_row(scene, spec, "skipped", info, path)
                continue
            except SrclocError:
                pass  # a damaged file is mapped again, then replaced atomically
        jobs[scene] = (_map_task, (spec, task_config, shots, cpus_per_scene))

    def saved(scene: str, result: tuple[bytes, dict]) -> None:
        path = out / f"{scene}{MODEL_SUFFIX}"
        data, info = result
        with atomic_write(path, "wb") as f:
            f.write(data)
        rows[scene] = _map_row(scene, named[scene], "mapped", info, path)

    def failed(scene: str, error: str) -> None:
        rows[scene] = MapRow(scene, named[scene], "failed", error=error)

    _run(address, jobs, cpus_per_scene, saved, failed, progress)
    ordered = [rows[s] for s in named]
    _write_summary(out, ordered)
    return ordered


def evaluate_scenes(
    out_dir: str | os.PathLike,
    specs: Sequence[str],
    report_dir: str | os.PathLike | None = None,
    address: str | None = None,
    cpus_per_scene: int = 2,
    *,
    seed: int = 0,
    progress: bool = True,
) -> list[EvalRow]:
    """Localize each scene's test split with its model ``out_dir/<scene>.srcloc``.

    Writes ``report_dir/<scene>/report.{json,csv}`` and ``report_dir/summary.{json,csv}``
    (``report_dir`` defaults to `out_dir`); returns the summary rows.
    """
    _check_cpus(cpus_per_scene)
    named = _named(specs)
    reports = Path(report_dir if report_dir is not None else out_dir)
    reports.mkdir(parents=True, exist_ok=True)
    rows: dict[str, EvalRow] = {}
    jobs = {}
    for scene, spec in named.items():
        path = Path(out_dir) / f"{scene}{MODEL_SUFFIX}"
        if not path.is_file():
            rows[scene] = EvalRow(scene, spec, "failed", error=f"{path}: no such model file")
            continue
        jobs[scene] = (_eval_task, (path.read_bytes(), spec, cpus_per_scene, seed))

    def reported(scene: str, report) -> None:
        folder = reports / scene
        folder.mkdir(exist_ok=True)
        report.to_json(folder / "report.json")
        report.to_csv(folder / "report.csv")
        s = report.summary()
        rows[scene] = EvalRow(
            scene,
            named[scene],
            "evaluated",
            queries=s["queries"],
            median_t_cm=_finite(s["median_t_cm"]),
            median_r_deg=_finite(s["median_r_deg"]),
            recall_5cm_5deg=s["recall_5cm_5deg"],
            failures=s["failures"],
        )

    def failed(scene: str, error: str) -> None:
        rows[scene] = EvalRow(scene, named[scene], "failed", error=error)

    _run(address, jobs, cpus_per_scene, reported, failed, progress)
    ordered = [rows[s] for s in named]
    _write_summary(reports, ordered)
    return ordered


def table(rows: Sequence[MapRow | EvalRow]) -> str:
    """The summary rows as a fixed-width text table (the error column last, unpadded)."""
    names = [f.name for f in dataclasses.fields(rows[0]) if f.name != "spec"]

    def cell(v) -> str:
        if v is None:
            return "-"
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    cells = [names] + [[cell(getattr(r, n)) for n in names] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(names) - 1)]
    buf = io.StringIO()
    for c in cells:
        buf.write("  ".join(v.ljust(w) for v, w in zip(c, widths, strict=False)))
        buf.write(f"  {c[-1]}\n")
    return buf.getvalue().rstrip("\n")
