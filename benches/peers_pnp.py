"""srcloc.pnp.ransac vs OpenCV (AP3P, USAC) and PoseLib on the same synthetic problems.

One run, one table: for each thread count, median / p90 wall time per call, the share of
trials within 2 cm and 0.5°, median errors, and each time as a ratio to srcloc's on the same
problems. Problems: `srcloc.pnp.synthetic_problem` (N = 4800, 30 % inliers). At q = 1 every
solver gets the same one-to-one input; at q = 10 srcloc gets the one-to-many input and the
one-to-one peers the candidate that reprojects best under the TRUE pose (an oracle
reduction that favours them). Peers run 256 iterations, as srcloc runs h = 256.

    python benches/peers_pnp.py --trials 50 --threads 1 2
"""

from __future__ import annotations

from common import timed  # first: it sets OMP_WAIT_POLICY before an OpenMP runtime loads

# isort: split
import argparse
import os

import cv2
import numpy as np

from srcloc import pnp
from srcloc.baselines.pnp_peers import import_poselib, opencv_pnp, poselib_pnp
from srcloc.bench import SYNTHETIC_PROBLEM_SIZE_WH

THRESHOLD_PX = 10.0
ITERATIONS = 256


def cv2_solver(flags):
    def solve(points_N3, pixels_N2, K_33, threads):
        cv2.setNumThreads(threads)
        return opencv_pnp(
            pixels_N2, points_N3, K_33, flags, iterations=ITERATIONS, threshold_px=THRESHOLD_PX
        )

    return solve


def poselib_solve(points_N3, pixels_N2, K_33, threads):
    del threads  # PoseLib's RANSAC is single-threaded
    options = {
        "max_reproj_error": THRESHOLD_PX,
        "min_iterations": ITERATIONS,
        "max_iterations": ITERATIONS,
    }
    return poselib_pnp(pixels_N2, points_N3, K_33, SYNTHETIC_PROBLEM_SIZE_WH, options)[0]


PEERS = {
    "cv2 AP3P": cv2_solver(cv2.SOLVEPNP_AP3P),
    "cv2 USAC": cv2_solver(cv2.USAC_DEFAULT),
    "poselib": poselib_solve,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    import_poselib()  # fails before any timing when PoseLib is missing

    problems = {
        q: [pnp.synthetic_problem(seed=s, q=q) for s in range(args.trials)] for q in (1, 10)
    }
    rows = []
    for threads in args.threads:
        for q, batch in problems.items():
            runs: dict[str, list[tuple[float, float, float, float]]] = {}
            # One solver's trials in a row: interleaved, OpenCV's workers still spinning
            # after a cv2 call took the second core from the next srcloc call (measured:
            # srcloc at 2 threads no faster than at 1).
            for seed, p in enumerate(batch):
                cands = p["candidates_NQ3"][:, 0] if q == 1 else p["candidates_NQ3"]
                est, ms = timed(
                    pnp.ransac, p["pixels_N2"], cands, p["K_33"], seed=seed, num_threads=threads
                )
                errors = pnp.pose_errors(p["cam_from_world"], est.cam_from_world)
                runs.setdefault("srcloc", []).append((*ms, *errors))
            for name, solve in PEERS.items():
                for p in batch:
                    one = p["candidates_NQ3"][:, 0] if q == 1 else pnp.oracle_candidates(p)
                    found, ms = timed(solve, one, p["pixels_N2"], p["K_33"], threads)
                    errors = pnp.pose_errors(p["cam_from_world"], found)
                    runs.setdefault(name, []).append((*ms, *errors))
            base = np.median([r[0] for r in runs["srcloc"]])
            for name, r in runs.items():
                ms, cpu, t, deg = np.array(r).T
                rows.append(
                    (
                        threads,
                        q,
                        name,
                        np.median(ms),
                        np.quantile(ms, 0.9),
                        np.median(cpu),
                        np.mean((t < 0.02) & (deg < 0.5)),
                        np.median(t) * 100,
                        np.median(deg),
                        np.median(ms) / base,
                    )
                )
    print(
        f"srcloc.pnp peers: N = 4800, 30 % inliers, {args.trials} trials, "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
    )
    print(
        "| threads | q | solver | median ms | p90 ms | median CPU ms | ok (2 cm, 0.5°) | "
        "median cm | median ° | time / srcloc |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for threads, q, name, med, p90, cpu, ok, t_cm, deg, ratio in rows:
        input_kind = "" if q == 1 or name == "srcloc" else " (oracle 1:1)"
        print(
            f"| {threads} | {q} | {name}{input_kind} | {med:.1f} | {p90:.1f} | {cpu:.1f} | "
            f"{ok:.0%} | {t_cm:.2f} | {deg:.3f} | {ratio:.2f} |"
        )


if __name__ == "__main__":
    main()
