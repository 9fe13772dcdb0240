"""What the networks' memory layout costs at query time in float32 (issue #31): the extractor
and the classifier of a mapped model, each run in NCHW and channels-last on the same query
images, taking turns per query, at each thread count; median ms per network and layout, the
ratio, the largest feature difference and the share of cells whose leaf is the same.

    python benches/studies/layout_study.py MODEL FOLDER [--threads 1 2] [--queries 20]

MODEL: a model mapped from FOLDER's frames (e.g. ``srcloc demo --data FOLDER``'s); the
queries are FOLDER's frames that ``srcloc demo`` does not map. Run it on an idle host.
"""

from __future__ import annotations

import argparse
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model")
    p.add_argument("folder")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--queries", type=int, default=20)
    args = p.parse_args()
    import numpy as np
    import torch

    from srcloc.bench.tables import cpu_name, spread
    from srcloc.localize import to_working_size
    from srcloc.scene_model import SceneModel

    model = SceneModel.load(args.model)
    _, queries = study_tools.demo_split(args.folder)
    queries = spread(queries, args.queries)
    size = tuple(int(v) for v in model.info["image_size"])
    images = [to_working_size(q.image, q.K, size)[0] for q in queries]
    layouts = {"NCHW": torch.contiguous_format, "channels-last": torch.channels_last}
    extractors = {n: model.extractor().to(memory_format=f) for n, f in layouts.items()}
    classifiers = {n: model.classifier().to(memory_format=f) for n, f in layouts.items()}
    print(f"{cpu_name()}; {len(images)} queries of {args.folder}, torch {torch.__version__}")
    print("| threads | network | NCHW ms | channels-last ms | ratio | agreement |")
    print("|---|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        ms = {(net, n): [] for net in ("extractor", "classifier") for n in layouts}
        max_diff, same, cells = 0.0, 0, 0
        with torch.inference_mode():
            for image in images:
                x = torch.from_numpy(image[None]).permute(0, 3, 1, 2).float().div_(255.0)
                feats, leaves = {}, {}
                for n, fmt in layouts.items():
                    xin = x.contiguous(memory_format=fmt)
                    t0 = time.perf_counter()
                    feats[n] = extractors[n].forward_batch(xin)
                    t1 = time.perf_counter()
                    leaves[n] = classifiers[n].predict(feats[n], model.leaf_id_table)[0]
                    t2 = time.perf_counter()
                    ms["extractor", n].append(1e3 * (t1 - t0))
                    ms["classifier", n].append(1e3 * (t2 - t1))
                diff = (feats["NCHW"] - feats["channels-last"]).abs().max()
                max_diff = max(max_diff, float(diff))
                same += int((leaves["NCHW"] == leaves["channels-last"]).sum())
                cells += leaves["NCHW"].numel()
        for net, agreement in (
            ("extractor", f"features within {max_diff:.1e}"),
            ("classifier", f"{100 * same / cells:.2f} % of leaves equal"),
        ):
            a, b = (float(np.median(ms[net, n])) for n in layouts)
            print(f"| {threads} | {net} | {a:.1f} | {b:.1f} | {b / a:.2f} | {agreement} |")


if __name__ == "__main__":
    main()
