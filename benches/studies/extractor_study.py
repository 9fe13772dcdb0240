"""What the extractor's SELU costs at query time in float32 (issue #31): srcloc's ALIKED as
shipped (its gates ``srcloc.models.extractors.Selu``, the Rust kernel of
``crates/nn_kernels``) against the same network with torch's ``nn.SELU`` (the code before),
each run on the same query images, taking turns per query (the order swapped every query),
at each thread count; median ms per variant of the whole extractor
(``Extractor.extract_levels``) and of its fine map alone (``extract_fine``, a tracked video
frame), the ratio to torch's, and the largest difference of the features from it.

    python benches/studies/extractor_study.py FOLDER [--threads 1 2] [--queries 20]

The queries are FOLDER's frames that ``srcloc demo`` does not map, at the working size
480×640. Run it on an idle host. (Folding the batch norms into the convolutions, and SELU
from torch's ``exp``, were measured by an earlier version of this study and not kept:
docs/measurements.md, "Extractor".)
"""

from __future__ import annotations

import argparse
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--queries", type=int, default=20)
    args = p.parse_args()
    import numpy as np

    from srcloc.bench.tables import cpu_name, spread
    from srcloc.models.extractors import get_extractor

    _, queries = study_tools.demo_split(args.folder)
    queries = spread(queries, args.queries)
    images = [q.image for q in queries]
    if images[0].shape[:2] != (480, 640):
        raise SystemExit(f"{args.folder}: the study wants 480×640 frames")

    torch_selu = get_extractor("aliked-n16")
    gate = torch.nn.SELU(inplace=True)
    for module in torch_selu.net.modules():
        if hasattr(module, "gate"):
            module.gate = gate
    variants = {"torch's SELU (before)": torch_selu, "srcloc's SELU": get_extractor("aliked-n16")}
    names = list(variants)
    print(f"{cpu_name()}; {len(images)} queries of {args.folder}, torch {torch.__version__}")
    print(
        "| threads | variant | whole ms | ratio | fine map alone ms | ratio | "
        "largest feature difference |"
    )
    print("|---|---|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        whole = {n: [] for n in names}
        fine = {n: [] for n in names}
        diff = dict.fromkeys(names, 0.0)
        for i, image in enumerate(images):
            feats = {}
            for n in names if i % 2 else names[::-1]:
                t0 = time.perf_counter()
                feats[n] = variants[n].extract_levels(image)
                whole[n].append(1e3 * (time.perf_counter() - t0))
                t0 = time.perf_counter()
                variants[n].extract_fine(image)
                fine[n].append(1e3 * (time.perf_counter() - t0))
            for n in names:
                for got, want in zip(feats[n], feats[names[0]], strict=True):
                    diff[n] = max(diff[n], float((got - want).abs().max()))
        base_whole, base_fine = (float(np.median(d[names[0]])) for d in (whole, fine))
        for n in names:
            w, f = float(np.median(whole[n])), float(np.median(fine[n]))
            print(
                f"| {threads} | {n} | {w:.1f} | {w / base_whole:.2f} | {f:.1f} | "
                f"{f / base_fine:.2f} | {diff[n]:.1e} |"
            )


if __name__ == "__main__":
    main()
