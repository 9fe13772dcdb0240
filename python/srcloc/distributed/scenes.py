"""The per-scene tasks and the drivers that run them, one Ray task per scene
(:func:`map_scenes`, :func:`evaluate_scenes`).

Workers never write into ``out_dir``: a task returns its model to the driver, which writes
it atomically, so a cluster needs no shared file system and a cancelled or killed task
leaves no partial file.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from srcloc.distributed.cluster import check_cpus, run_tasks
from srcloc.distributed.rows import EvalRow, MapRow, finite, map_row, write_summary
from srcloc.errors import InputError, SrclocError
from srcloc.fileio import atomic_write
from srcloc.specs import expand_specs, parse_spec

MODEL_SUFFIX = ".srcloc"
# Test-only (tests/test_distributed.py): the first task attempt to create this file exits as
# a crashed worker would, so the retry path is exercised on a real Ray.
_FAIL_HOOK_ENV = "SRCLOC_TEST_FAIL_FIRST_ATTEMPT"


def scene_name(spec: str) -> str:
    """The file stem of a spec's model: its scene folder's name (a nerfstudio file's folder),
    ``synthetic-SEED``, ..."""
    kind, path = parse_spec(spec)
    folder = Path(path)
    if kind == "nerfstudio" and folder.suffix == ".json":
        folder = folder.parent
    name = f"synthetic-{path or 0}" if kind == "synthetic" else folder.name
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


def _fail_first_attempt() -> None:
    marker = os.environ.get(_FAIL_HOOK_ENV)
    if marker:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
        os._exit(1)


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


def _run_scenes(
    named: dict[str, str],
    jobs: dict[str, tuple[Callable, tuple]],
    rows: dict,
    on_result: Callable[[str, Any], None],
    row_type: type[MapRow] | type[EvalRow],
    summary_dir: Path,
    address: str | None,
    cpus_per_scene: int,
    progress: bool,
) -> list:
    """Run ``jobs`` (:func:`srcloc.distributed.cluster.run_tasks`), filling ``rows`` (scene →
    row): ``on_result`` adds a finished scene's row, a failed scene gets a ``row_type`` row
    with its error. Returns every scene's row in the order of ``named``, also written as the
    summary in ``summary_dir``."""

    def failed(scene: str, error: str) -> None:
        rows[scene] = row_type(scene, named[scene], "failed", error=error)

    run_tasks(address, jobs, cpus_per_scene, on_result, failed, progress)
    ordered = [rows[s] for s in named]
    write_summary(summary_dir, ordered)
    return ordered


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

    check_cpus(cpus_per_scene)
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
                rows[scene] = map_row(scene, spec, "skipped", info, path)
                continue
            except SrclocError:
                pass  # a damaged file is mapped again, then replaced atomically
        jobs[scene] = (_map_task, (spec, task_config, shots, cpus_per_scene))

    def saved(scene: str, result: tuple[bytes, dict]) -> None:
        path = out / f"{scene}{MODEL_SUFFIX}"
        data, info = result
        with atomic_write(path, "wb") as f:
            f.write(data)
        rows[scene] = map_row(scene, named[scene], "mapped", info, path)

    return _run_scenes(named, jobs, rows, saved, MapRow, out, address, cpus_per_scene, progress)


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
    check_cpus(cpus_per_scene)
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
            median_t_cm=finite(s["median_t_cm"]),
            median_r_deg=finite(s["median_r_deg"]),
            recall_5cm_5deg=s["recall_5cm_5deg"],
            failures=s["failures"],
        )

    return _run_scenes(
        named, jobs, rows, reported, EvalRow, reports, address, cpus_per_scene, progress
    )


__all__ = ["MODEL_SUFFIX", "evaluate_scenes", "map_scenes", "scene_name"]
