"""The confidence's calibration on one model of synthetic room ``--seed``: for the demo's
views between the mapping views and for views 0.5 m / 30° and 1 m / 45° off the walk, the
calibration error (``srcloc.evaluation.Report.calibration_error``) and the reliability bins
(mean confidence, share within 5 cm / 5°, poses), with the default ``LocalizeConfig``.

    python benches/studies/calibration_study.py MODEL [--seed 3] [--queries 40] [--threads 2]

MODEL: the room mapped from its demo's 20 views (``srcloc demo -o DIR --seed S``'s
``scene.srcloc``).
"""

from __future__ import annotations

import argparse

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def main() -> None:
    from srcloc import SceneModel
    from srcloc.data import synthetic
    from srcloc.demo import demo_frames
    from srcloc.evaluation import Report, evaluate
    from srcloc.localize import LocalizeConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--queries", type=int, default=40)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    model = SceneModel.load(args.model)
    _, between = demo_frames(None, args.seed)
    n, seed = args.queries, args.seed
    query_sets = {
        "between mapping views": between[:n],
        "0.5 m / 30 deg": synthetic.off_path_frames(n, seed, shift_m=0.5, yaw_deg=30.0),
        "1 m / 45 deg": synthetic.off_path_frames(n, seed, shift_m=1.0, yaw_deg=45.0),
    }
    rows = []
    for name, frames in query_sets.items():
        report = evaluate(model, frames, LocalizeConfig(num_threads=args.threads), progress=False)
        rows += report.rows
        print(f"{name}: calibration error {report.calibration_error():.3f}", bins(report))
    everything = Report(rows)
    print(f"all: calibration error {everything.calibration_error():.3f}", bins(everything))


def bins(report) -> list[tuple]:
    """(mean confidence, share right, poses) of each reliability bin."""
    return [
        (round(b["mean_confidence"], 2), round(b["share_right"], 2), b["poses"])
        for b in report.reliability()
    ]


if __name__ == "__main__":
    main()
