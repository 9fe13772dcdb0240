"""The Rust query core alone (``_core.localize_grid``, everything after the networks) on
saved network outputs, for an A/B of two builds of ``srcloc._core`` without the networks'
noise (issue #31). The first run saves the extractor's and classifier's outputs for the
queries to ``--outputs``; every run (each build in turn, alternating) then times
``localize_grid`` on them and prints the median total and match-stage ms at each thread
count; ``--poses`` keeps the poses to compare builds.

    python benches/studies/query_core_study.py MODEL FOLDER --outputs OUT.pkl \\
        [--label NAME] [--queries 20] [--rounds 3] [--poses POSES.pkl]

The queries are FOLDER's frames that ``srcloc demo --data FOLDER`` does not map. Run it on
an idle host.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time

import numpy as np
import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model")
    p.add_argument("folder")
    p.add_argument("--outputs", required=True, help="the saved network outputs (made if absent)")
    p.add_argument("--label", default="this build")
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--poses", default=None, help="write the poses found here")
    args = p.parse_args()

    from srcloc import _core
    from srcloc.bench.tables import spread
    from srcloc.localize import LocalizeConfig, _fine_array
    from srcloc.scene_model import SceneModel
    from srcloc.threads import torch_threads

    localizer = SceneModel.load(args.model).localizer()
    if not os.path.exists(args.outputs):
        _, queries = study_tools.demo_split(args.folder)
        outputs = []
        with torch_threads(2):
            for q in spread(queries, args.queries):
                feats, fine = localizer.extractor.extract_levels(q.image)
                leaf, prob = localizer.leaves(feats, LocalizeConfig(num_threads=2))
                outputs.append((feats.float().numpy(), leaf, prob, q.K, _fine_array(fine)))
        with open(args.outputs, "wb") as f:
            pickle.dump(outputs, f)
    with open(args.outputs, "rb") as f:
        outputs = pickle.load(f)
    stride = localizer.extractor.fine_stride_px
    poses = []
    for threads in args.threads:
        cfg = LocalizeConfig(num_threads=threads)
        total, match = [], []
        for r in range(args.rounds + 1):  # the first round warms up
            for feats, leaf, prob, K, fine in outputs:
                t0 = time.perf_counter()
                found = _core.localize_grid(
                    localizer.scene, feats, leaf, prob, K, cfg, fine, stride
                )
                if r:
                    total.append(1e3 * (time.perf_counter() - t0))
                    match.append(found["timings_ms"]["match"])
                if r == 1 and threads == args.threads[0]:
                    poses.append(found.get("cam_to_world"))
        print(
            f"{args.label}: {threads} threads, localize_grid {np.median(total):.2f} ms, "
            f"match {np.median(match):.2f} ms ({len(outputs)} queries x {args.rounds})",
            flush=True,
        )
    if args.poses:
        with open(args.poses, "wb") as f:
            pickle.dump(poses, f)


if __name__ == "__main__":
    main()
