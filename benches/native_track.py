"""The native tracked step (`Localizer::track_with`): an export with `fine.onnx` (format 4, the
fine map alone) against the same export without it (as format 3: the whole extractor), and
lone localization, in one run.

    python benches/native_track.py --model FILE.srcloc [--threads 1 2]

The model is SUN3D fragment 1's, mapped from every 5th frame (`srcloc demo --data` or
`benches/fit_confidence.py` write one). Frames 10..29 are tracked, each from the true pose of
the frame before, by the native example `localize_images --prior`, the two exports
alternating frame by frame; each frame is run three times in its process and the last
timed (the first runs warm ONNX Runtime up). Prints the median milliseconds (total and
extractor) and how many poses each found, at each thread count.
"""

from __future__ import annotations

from common import SUN3D, localize_images  # first: it sets OMP_WAIT_POLICY before torch loads

# isort: split
import argparse
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

REPEATS = 3


def main() -> None:
    from srcloc.data import read_frames
    from srcloc.export import export_model, write_query_files
    from srcloc.scene_model import SceneModel

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a model of SUN3D fragment 1")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="srcloc-native-track-"))
    exports = {"fine.onnx": tmp / "format-4.srcnative", "whole extractor": tmp / "format-3"}
    export_model(SceneModel.load(args.model), exports["fine.onnx"])
    older = exports["whole extractor"]
    shutil.copytree(exports["fine.onnx"], older)
    (older / "fine.onnx").unlink()
    manifest = json.loads((older / "manifest.json").read_text())
    del manifest["files"]["fine.onnx"]
    manifest["format_version"] = 3
    (older / "manifest.json").write_text(json.dumps(manifest))
    frames = read_frames(SUN3D / "fragment-1-rgbd-frames")[9:30]
    write_query_files(frames, tmp / "queries")
    binary, env = localize_images()

    def run(export: Path, name: str, threads: int, prior=None) -> dict:
        """The native example's last result of `REPEATS` runs of query `name`."""
        command = [str(binary), str(export), "--threads", str(threads)]
        command += ["--intrinsics", str(tmp / "queries" / f"{name}.K.txt")]
        if prior is not None:
            np.savetxt(tmp / "prior.txt", prior.reshape(1, 16))
            command += ["--prior", str(tmp / "prior.txt")]
        command += [str(tmp / "queries" / f"{name}.ppm")] * REPEATS
        out = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
        return json.loads(out.stdout.splitlines()[-1])

    print("| threads | query | ms (median) | extractor ms | found |")
    print("|---|---|---|---|---|")
    for threads in args.threads:
        rows: dict[str, list[dict]] = {"alone": [], **{k: [] for k in exports}}
        for i, (before, frame) in enumerate(zip(frames[:-1], frames[1:], strict=True)):
            rows["alone"].append(run(exports["fine.onnx"], frame.name, threads))
            order = list(exports) if i % 2 == 0 else list(exports)[::-1]
            for kind in order:
                rows[kind].append(run(exports[kind], frame.name, threads, before.cam_to_world))
        for kind, results in rows.items():
            what = "alone" if kind == "alone" else f"tracked, {kind}"
            total = np.median([r["timings_ms"]["total"] for r in results])
            extractor = np.median([r["timings_ms"]["extractor"] for r in results])
            found = f"{sum(bool(r['found']) for r in results)}/{len(results)}"
            print(f"| {threads} | {what} | {total:.1f} | {extractor:.1f} | {found} |")


if __name__ == "__main__":
    main()
