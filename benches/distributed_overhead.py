"""What a local Ray costs: `srcloc map-many` of 2 scenes side by side, 1 CPU each, against
the slower of the same 2 scenes mapped in-process on 1 thread (issue #19: target <= 1.15x).

Both sides do the same work per scene: open the dataset, pick the few shots, map, write the
model file. The map-many side is the whole command as a user runs it (Python start, Ray
start and stop, worker start, the model bytes through the object store), so the ratio is
end to end. A third run maps the 2 scenes side by side in 2 plain Python processes (no Ray):
what running side by side costs on this machine, which no scheduler removes. A benchmark,
not a test: it prints one table and asserts nothing.

    python benches/distributed_overhead.py --shots 10 --steps 300
"""

from __future__ import annotations

import os

# The in-process side runs as one map-many task does: 1 torch thread, 1 rayon thread.
os.environ["RAYON_NUM_THREADS"] = "1"
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from srcloc.data import few_shot  # noqa: E402
from srcloc.mapping import MapConfig, map_scene  # noqa: E402
from srcloc.specs import open_dataset  # noqa: E402


def in_process_s(spec: str, config: MapConfig, shots: int, out: Path) -> tuple[float, float]:
    """(wall time of the whole scene, map_scene's own total_s) in this process."""
    t0 = time.perf_counter()
    dataset = open_dataset(spec)
    model = map_scene(few_shot(dataset.train, shots), config)
    model.save(out)
    return time.perf_counter() - t0, model.info["timings"]["total_s"]


def side_by_side_s(specs: list[str], shots: int, steps: int, out: Path) -> tuple[float, list]:
    """Wall time of mapping ``specs`` in one plain process each, all at once, and each
    process's (wall, map_scene total_s)."""
    cmd = [sys.executable, __file__, "--steps", str(steps), "--shots", str(shots), "--one"]
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen([*cmd, spec, str(out / f"plain{i}.srcloc")], stdout=subprocess.PIPE)
        for i, spec in enumerate(specs)
    ]
    each = [json.loads(proc.communicate()[0]) for proc in procs]
    if any(proc.returncode for proc in procs):
        sys.exit("a side-by-side mapping process failed")
    return time.perf_counter() - t0, each


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("specs", nargs="*", default=["synthetic:1", "synthetic:2"])
    p.add_argument("--shots", type=int, default=20, help="mapping frames per scene (20)")
    p.add_argument("--steps", type=int, default=MapConfig.steps, help="training steps")
    p.add_argument("--one", nargs=2, metavar=("SPEC", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    torch.set_num_threads(1)
    config = MapConfig(steps=args.steps, num_threads=1, progress=False)
    if args.one:  # one process of the side-by-side run
        print(json.dumps(in_process_s(args.one[0], config, args.shots, Path(args.one[1]))))
        return
    if len(args.specs) != 2:
        p.error("expected 2 dataset specs")
    with tempfile.TemporaryDirectory() as tmp:
        alone = [
            in_process_s(spec, config, args.shots, Path(tmp) / f"{i}.srcloc")
            for i, spec in enumerate(args.specs)
        ]
        plain_s, plain = side_by_side_s(args.specs, args.shots, args.steps, Path(tmp))
        out = Path(tmp) / "many"
        cmd = [sys.executable, "-m", "srcloc.cli", "map-many", *args.specs, "-o", str(out)]
        cmd += ["--cpus-per-scene", "1", "--shots", str(args.shots), "--steps", str(args.steps)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        many_s = time.perf_counter() - t0
        rows = json.loads((out / "summary.json").read_text())["scenes"]
    slower = max(wall for wall, _ in alone)
    print(
        f"distributed overhead: {len(args.specs)} scenes, {args.shots} shots, {args.steps} "
        f"steps, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
    )
    print("| run | wall time | per scene |")
    print("|---|---|---|")
    print(f"| in-process, 1 thread, one after the other | slower {slower:.1f} s | "
          + ", ".join(f"{w:.1f} s (map_scene {m:.1f} s)" for w, m in alone) + " |")  # fmt: skip
    print(f"| map-many --cpus-per-scene 1, side by side | {many_s:.1f} s | map_scene "
          + ", ".join(f"{r['mapping_s']:.1f} s" for r in rows) + " |")  # fmt: skip
    print(f"| 2 plain processes, 1 thread each, side by side | {plain_s:.1f} s | "
          + ", ".join(f"{w:.1f} s (map_scene {m:.1f} s)" for w, m in plain) + " |")  # fmt: skip
    print(f"ratio map-many / slower in-process: {many_s / slower:.2f}x (target <= 1.15x)")
    print(f"of which side by side without Ray: {plain_s / slower:.2f}x; Ray on top of that: "
          f"{many_s / plain_s:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
