"""Native query path (crates/srcloc_native) against the Python path: parity and time per stage.

    python benches/native_localize.py [--model FILE.srcloc] [--threads 1 2]

Maps SUN3D fragment 1 from every 5th frame as tests/conftest.py's `sun3d_mapped` does
(unless --model gives such a model), exports it (`srcloc export`), writes the other 40
frames as PPM queries, and localizes them three ways at each thread count, in this one run:
the native example `localize_images` (a process without Python; ONNX Runtime at that many
intra-op threads, the RANSAC on as many), the Python path with the float32 classifier the
export holds (`LocalizeConfig(bf16=False)`) and, as `srcloc bench` chooses
(`srcloc.bench.precisions`), the bf16 one where the CPU runs bf16. Prints markdown:
the model file's and the export's sizes, the poses' distance between the paths and to the
ground truth, and the median time per stage (ms) over the queries, each path warmed up on
the first query first. Needs the `native` extra and cargo.
"""

from __future__ import annotations

from common import localize_images  # first: it sets OMP_WAIT_POLICY before torch loads

# isort: split
import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("extractor", "classifier", "ransac", "match", "total")
WARMUP = 2


def main() -> None:
    from srcloc.bench import precisions
    from srcloc.data import read_frames
    from srcloc.evaluation import pose_errors_cm_deg
    from srcloc.export import export_model, write_query_files
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene
    from srcloc.scene_model import SceneModel

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a model of SUN3D fragment 1's every 5th frame")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    frames = read_frames(ROOT / "tests/data/sun3d-office/fragment-1-rgbd-frames")
    tmp = Path(tempfile.mkdtemp(prefix="srcloc-native-bench-"))
    if args.model:
        model_path = Path(args.model)
    else:
        config = MapConfig(steps=600, aug_views=2, num_threads=2, progress=False)
        model_path = tmp / "fragment-1.srcloc"
        map_scene(frames[::5], config).save(model_path)
    model = SceneModel.load(model_path)
    export = tmp / "scene.srcnative"
    manifest = export_model(model, export)
    queries = [f for i, f in enumerate(frames) if i % 5]
    ppms = write_query_files(queries, tmp / "queries")
    if any(not np.array_equal(f.K, queries[0].K) for f in queries):
        sys.exit("the queries do not share one K")
    binary, env = localize_images()

    export_mb = sum(e["bytes"] for e in manifest["files"].values()) / 1e6
    print(f"model file {model_path.stat().st_size / 1e6:.1f} MB; export {export_mb:.1f} MB")
    print()
    # One native process per thread count, answering a query per line of stdin: the three
    # paths take turns query by query, so that a host whose load drifts slows all alike.
    k_file = tmp / "queries" / f"{queries[0].name}.K.txt"
    natives = {
        t: subprocess.Popen(
            [
                str(binary),
                str(export),
                "--intrinsics",
                str(k_file),
                "--threads",
                str(t),
                "--warmup",
                str(WARMUP),
                "--stdin",
                str(ppms[0]),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for t in args.threads
    }
    for process in natives.values():
        process.stdout.readline()  # the warmed-up first query
    # The Python paths: float32 always, bf16 where this CPU runs it (srcloc bench's choice).
    python_paths = [(f"Python, {label} classifier", bf16) for label, bf16 in precisions()]
    names = ("native (Rust, ONNX Runtime)", *(name for name, _ in python_paths))
    results = {(t, name): [] for t in args.threads for name in names}
    configs = {
        (t, bf16): LocalizeConfig(num_threads=t, bf16=bf16)
        for t in args.threads
        for _, bf16 in python_paths
    }
    for cfg in configs.values():
        for _ in range(WARMUP):
            model.localize(queries[0].image, queries[0].K, cfg)
    for frame, ppm in zip(queries, ppms, strict=True):
        for t in args.threads:
            natives[t].stdin.write(f"{ppm}\n")
            natives[t].stdin.flush()
            r = json.loads(natives[t].stdout.readline())
            pose = r["estimated_cam_to_world"]
            results[t, names[0]].append({"pose": None if pose is None else np.array(pose), **r})
            for name, bf16 in python_paths:
                loc = model.localize(frame.image, frame.K, configs[t, bf16])
                results[t, name].append(
                    {"pose": loc.estimated_cam_to_world, "timings_ms": loc.timings_ms}
                )
    for process in natives.values():
        process.stdin.close()
        process.wait()

    def apart(poses, truths):
        # (inf, inf) where a path found no pose.
        return np.array(
            [
                (np.inf, np.inf) if a is None or b is None else pose_errors_cm_deg(a, b)
                for a, b in zip(poses, truths, strict=True)
            ]
        )

    truth = [f.cam_to_world for f in queries]
    rows, parity = [], []
    for t in args.threads:
        for name in names:
            errors = apart([r["pose"] for r in results[t, name]], truth)
            stage_ms = [np.median([r["timings_ms"][s] for r in results[t, name]]) for s in STAGES]
            rows.append((t, name, np.median(errors, axis=0), stage_ms))
        native_poses = [r["pose"] for r in results[t, names[0]]]
        for name in names[1:]:
            parity.append((t, name, apart(native_poses, [r["pose"] for r in results[t, name]])))

    print("| threads | native vs | max cm | max deg | median cm | median deg |")
    print("|---:|---|---:|---:|---:|---:|")
    for threads, name, apart in parity:
        print(
            f"| {threads} | {name} | {apart[:, 0].max():.4f} | {apart[:, 1].max():.4f} "
            f"| {np.median(apart[:, 0]):.4f} | {np.median(apart[:, 1]):.4f} |"
        )
    print()
    print(f"| threads | path | median cm / deg to GT | {' | '.join(STAGES)} (median ms) |")
    print("|---:|---|---|" + "---:|" * len(STAGES))
    for threads, name, (cm, deg), stage_ms in rows:
        cells = " | ".join(f"{v:.1f}" for v in stage_ms)
        print(f"| {threads} | {name} | {cm:.2f} / {deg:.2f} | {cells} |")


if __name__ == "__main__":
    main()
