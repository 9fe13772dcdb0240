"""The ``srcloc`` command line's parser and its one-scene commands. It only parses arguments
(:mod:`srcloc.cli.args`) and calls the pipeline modules; the many-scene commands are
:mod:`srcloc.cli.many`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

import srcloc
from srcloc.cli.args import SUBCOMMANDS
from srcloc.cli.many import cmd_eval_many, cmd_map_many
from srcloc.cli.output import EXIT_ERROR, EXIT_INTERRUPTED, emit
from srcloc.errors import DataError, InputError, SrclocError
from srcloc.fileio import writable_parent


def _threads(args: argparse.Namespace) -> None:
    if args.threads is not None:
        if args.threads < 1:
            raise InputError(f"--threads: must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)


def _cmd_map(args: argparse.Namespace) -> int:
    from srcloc.data import few_shot
    from srcloc.mapping import MapConfig, map_scene
    from srcloc.specs import open_dataset

    _threads(args)
    writable_parent(args.output, "-o")
    dataset = open_dataset(args.dataset)
    shots = few_shot(dataset.train, args.shots)
    overrides = {"steps": args.steps} if args.steps is not None else {}
    config = MapConfig(
        seed=args.seed,
        num_threads=args.threads,
        init_path=args.init,
        progress=not args.json,
        **overrides,
    )
    model = map_scene(shots, config)
    model.save(args.output)
    info = {
        "model": args.output,
        "frames": len(shots),
        "bytes": Path(args.output).stat().st_size,
        "holdout_leaf_accuracy": model.info.get("holdout_leaf_accuracy"),
        "seconds": model.info.get("timings", {}).get("total_s"),
    }
    emit(args, info, "\n".join(f"{k:24}{v}" for k, v in info.items()))
    return 0


def _cmd_update(args: argparse.Namespace) -> int:
    from srcloc.data import few_shot
    from srcloc.mapping import UpdateConfig, update_scene
    from srcloc.scene_model import SceneModel
    from srcloc.specs import open_dataset

    _threads(args)
    writable_parent(args.output, "-o")
    model = SceneModel.load(args.model)
    frames = open_dataset(args.dataset).train
    if args.shots is not None:
        frames = few_shot(frames, args.shots)
    overrides = {"steps": args.steps} if args.steps is not None else {}
    config = UpdateConfig(
        seed=args.seed, num_threads=args.threads, progress=not args.json, **overrides
    )
    updated = update_scene(model, frames, config, force=args.force)
    updated.save(args.output)
    record = updated.info["updates"][-1]
    info = {
        "model": args.output,
        "frames_added": len(frames),
        "frames": updated.info["n_frames"],
        "bytes": Path(args.output).stat().st_size,
        "seen_share": max(record["seen_shares"]),
        "outside_share": record["outside_share"],
        "grown_leaves": record["grown_leaves"],
        "seconds": record["timings"]["total_s"],
    }
    emit(args, info, "\n".join(f"{k:24}{v}" for k, v in info.items()))
    return 0


def _read_image(path: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    except (OSError, UnidentifiedImageError) as exc:
        raise DataError(f"{path}: missing or not an image ({type(exc).__name__})") from None


def _cmd_localize(args: argparse.Namespace) -> int:
    from srcloc.data.readers import load_intrinsics_file
    from srcloc.localize import LocalizeConfig
    from srcloc.scene_model import SceneModel

    _threads(args)
    model_paths, image_paths = (
        (args.paths, args.images) if args.images else (args.paths[:1], args.paths[1:])
    )
    if not image_paths:
        raise InputError("images: give query images after the model, or --images")
    images = [_read_image(p) for p in image_paths]  # all checked before any work
    overrides = {} if args.min_confidence is None else {"min_confidence": args.min_confidence}
    config = LocalizeConfig(seed=args.seed, num_threads=args.threads, **overrides).validate()
    if args.sequence and len(model_paths) > 1:
        raise InputError(
            "--sequence: a video is tracked in one scene model; give one, not --images"
        )
    Ks = [load_intrinsics_file(args.intrinsics, size=image.shape[:2]) for image in images]
    if len(model_paths) == 1:
        model, scene = SceneModel.load(model_paths[0]), Path(model_paths[0]).stem
        if args.sequence:
            locs = model.track(zip(images, Ks, strict=True), config)
        else:
            locs = (model.localize(image, K, config) for image, K in zip(images, Ks, strict=True))
        locs = (_named(loc, scene) for loc in locs)
    else:
        from srcloc.scene_set import SceneSet

        scenes = SceneSet.load(model_paths)
        locs = (scenes.localize(image, K, config) for image, K in zip(images, Ks, strict=True))
    results = []
    for path, loc in zip(image_paths, locs, strict=True):
        results.append(
            {
                "image": path,
                "scene": loc.scene,
                "cam_to_world": None if loc.cam_to_world is None else loc.cam_to_world.tolist(),
                "confidence": loc.confidence,
                "rejected": loc.rejected,
                "tracked": loc.tracked,
                "intrinsics_suspect": loc.intrinsics_suspect,
                "focal_ratio": loc.evidence.get("focal_ratio", 0.0),
                "principal_offset": loc.evidence.get("principal_offset", 0.0),
                "n_inliers": loc.n_inliers,
                "timings_ms": loc.timings_ms,
            }
        )
    emit(args, {"results": results}, "\n".join(_localized_line(r) for r in results))
    return 0


def _named(loc, scene: str):
    """`loc` naming the scene of an accepted pose, as SceneSet does."""
    loc.scene = scene if loc.found else None
    return loc


def _localized_line(r: dict) -> str:
    if r["cam_to_world"] is None and r["intrinsics_suspect"]:
        return (
            f"{r['image']}: no pose (rejected: its matches fit a focal length "
            f"{r['focal_ratio']:.2f}x K's and a principal point {r['principal_offset']:.2f} of "
            "the image diagonal from K's; is --intrinsics the K of this image at this size?)"
        )
    if r["cam_to_world"] is None:
        why = "rejected" if r["rejected"] else "no pose found"
        return f"{r['image']}: no pose ({why}, confidence {r['confidence']:.2f})"
    centre = " ".join(f"{row[3]:.3f}" for row in r["cam_to_world"][:3])
    return (
        f"{r['image']}: scene {r['scene']}, camera at {centre} m, "
        f"confidence {r['confidence']:.2f}, {r['n_inliers']} inliers"
        + (", tracked" if r["tracked"] else "")
    )


def _cmd_eval(args: argparse.Namespace) -> int:
    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig
    from srcloc.scene_model import SceneModel
    from srcloc.specs import open_dataset

    _threads(args)
    model = SceneModel.load(args.model)
    dataset = open_dataset(args.dataset)
    report = evaluate(
        model,
        dataset.test,
        LocalizeConfig(seed=args.seed, num_threads=args.threads),
        progress=not args.json,
    )
    if args.output:
        out = Path(args.output)
        out.mkdir(parents=True, exist_ok=True)
        report.to_json(out / "report.json")
        report.to_csv(out / "report.csv")
        report.plot_cameras(out / "cameras.png", dataset.test, title=args.dataset)
        report.plot_coverage(out / "coverage.png", title=args.dataset)
        report.plot_reliability(out / "reliability.png", title=args.dataset)
    emit(args, report.summary(), report.table())
    return 0


def _cmd_pretrain(args: argparse.Namespace) -> int:
    from srcloc.data import few_shot
    from srcloc.mapping import MapConfig, reptile
    from srcloc.specs import open_dataset

    _threads(args)
    writable_parent(args.output, "-o")
    scenes = [few_shot(open_dataset(spec).train, args.shots) for spec in args.datasets]
    config = MapConfig(seed=args.seed, num_threads=args.threads, progress=not args.json)
    reptile(scenes, config, outer_steps=args.outer_steps, out_path=args.output, seed=args.seed)
    emit(args, {"init": args.output, "scenes": len(scenes)}, f"wrote {args.output}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from srcloc.demo import run_demo
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig

    _threads(args)
    outdoor = args.scene == "outdoor"
    result = run_demo(
        args.data,
        args.output,
        map_config=MapConfig(seed=args.seed, num_threads=args.threads, progress=not args.json),
        localize_config=LocalizeConfig(seed=args.seed, num_threads=args.threads),
        seed=args.seed,
        progress=not args.json,
        scene=args.scene,
    )
    summary = {
        **result.report.summary(),
        "mapping_s": result.mapping_s,
        "model_bytes": result.model_bytes,
        "output": str(result.out_dir),
    }
    table = result.report.table()
    if outdoor:
        # The outdoor target's recall (issue #32), beside the rooms' thresholds.
        from srcloc.bench.tables import OUTDOOR_RECALLS

        t_cm, r_deg = OUTDOOR_RECALLS[-1]
        recall = summary[f"recall_{t_cm:g}cm_{r_deg:g}deg"] = result.report.recall(t_cm, r_deg)
        table += f"\nrecall {t_cm:g} cm/{r_deg:g} deg  {100 * recall:.1f} %"
    text = (
        f"{table}\nmapping             {result.mapping_s:.1f} s"
        f"\nmodel file          {result.model_bytes / 1e6:.1f} MB"
        f"\nwrote               {result.out_dir}/report.json, report.csv, cameras.png"
    )
    emit(args, summary, text)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from srcloc.bench import (
        VIEWPOINT_SEEDS,
        run_bench,
        run_mapping_bench,
        run_sequence_bench,
        run_temporal_bench,
        run_viewpoints_bench,
    )
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig

    if min(args.threads) < 1:
        raise InputError(f"--threads: must be >= 1, got {min(args.threads)}")
    if args.queries is not None and args.queries < 1:
        raise InputError(f"--queries: must be >= 1, got {args.queries}")
    if args.degrade != ["none"] and args.what != "viewpoints":
        raise InputError("--degrade: only `bench viewpoints` degrades its frames")
    if args.what != "viewpoints" and (args.scene != "room" or args.seeds is not None):
        raise InputError("--scene, --seeds: only `bench viewpoints` takes them")
    if args.what == "viewpoints":
        if args.data:
            raise InputError("--data: `bench viewpoints` renders synthetic scenes; use --seeds")
        lines = run_viewpoints_bench(
            args.seeds or VIEWPOINT_SEEDS[args.scene],
            args.queries or 20,
            degrade=args.degrade,
            peer=not args.no_peer,
            localize_config=LocalizeConfig(num_threads=max(args.threads)),
            progress=not args.json,
            scene=args.scene,
        )
        emit(args, {"table": lines}, "\n".join(lines))
        return 0
    if args.what == "sequence":
        if args.queries is not None and args.queries < 4:
            raise InputError(f"--queries: the video needs at least 4 frames, got {args.queries}")
        lines = run_sequence_bench(
            args.data or (),
            frames=args.queries or 40,
            threads=args.threads,
            progress=not args.json,
        )
        emit(args, {"table": lines}, "\n".join(lines))
        return 0
    if args.what == "temporal":
        if not args.data:
            raise InputError('--data: `bench temporal` needs one or more real "frames" folders')
        lines = run_temporal_bench(args.data, threads=max(args.threads), progress=not args.json)
        emit(args, {"table": lines}, "\n".join(lines))
        return 0
    if args.what == "mapping":
        if args.frames < 2:
            raise InputError(f"--frames: must be >= 2, got {args.frames}")
        lines = run_mapping_bench(
            [None, *(args.data or [])],
            args.frames,
            args.queries or 20,
            args.threads,
            progress=not args.json,
        )
        emit(args, {"table": lines}, "\n".join(lines))
        return 0
    if args.data and len(args.data) > 1:
        raise InputError(f"--data: `bench` takes one folder, got {len(args.data)}")
    lines = run_bench(
        args.data[0] if args.data else None,
        args.threads,
        args.queries or 20,
        MapConfig(progress=not args.json),
        progress=not args.json,
    )
    emit(args, {"table": lines}, "\n".join(lines))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from srcloc.export import export_model
    from srcloc.scene_model import SceneModel

    manifest = export_model(SceneModel.load(args.model), args.output)
    size = sum(entry["bytes"] for entry in manifest["files"].values())
    emit(
        args,
        {"output": args.output, "manifest": manifest},
        f"{args.output}: {len(manifest['files'])} files, {size / 1e6:.1f} MB "
        f"(export format {manifest['format_version']}, ONNX opset {manifest['onnx_opset']})",
    )
    return 0


def _cmd_extractor_study(args: argparse.Namespace) -> int:
    from srcloc.models.extractor_study import extractor_study

    _threads(args)
    for name, values in (("--gaps", args.gaps), ("--pairs", [args.pairs])):
        if min(values) < 1:
            raise InputError(f"{name}: must be >= 1, got {min(values)}")
    if not args.radius_m > 0:
        raise InputError(f"--radius-m: must be > 0, got {args.radius_m}")
    rows = extractor_study(
        args.folders, args.extractors, args.gaps, args.pairs, args.radius_m, args.threads
    )
    lines = [f"{'extractor':22} {'gap':>4} {'pairs':>5} {'precision':>9} {'cells':>6} {'ms':>6}"]
    lines += [
        f"{r['extractor']:22} {r['gap']:4d} {r['pairs']:5d} {r['precision']:9.3f}"
        f" {r['cells']:6d} {r['ms_per_image']:6.0f}"
        for r in rows
    ]
    emit(args, {"rows": rows}, "\n".join(lines))
    return 0


def _commands() -> dict[str, Callable[[argparse.Namespace], int]]:
    return {
        "map": _cmd_map,
        "update": _cmd_update,
        "localize": _cmd_localize,
        "eval": _cmd_eval,
        "pretrain": _cmd_pretrain,
        "demo": _cmd_demo,
        "bench": _cmd_bench,
        "extractor-study": _cmd_extractor_study,
        "export": _cmd_export,
        "map-many": cmd_map_many,
        "eval-many": cmd_eval_many,
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="srcloc",
        description="Few-shot visual localization by scene region classification.",
    )
    parser.add_argument("--version", action="version", version=f"srcloc {srcloc.__version__}")
    parser.add_argument("--json", action="store_true", help="print results as JSON")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (help_text, add_args) in SUBCOMMANDS.items():
        add_args(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _commands()[args.command](args)
    except SrclocError as e:
        print(f"srcloc {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"srcloc {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
