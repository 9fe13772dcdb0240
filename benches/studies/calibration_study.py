"""The confidence's calibration on one model of synthetic room ``--seed``: for the demo's
views between the mapping views and for views 0.5 m / 30° and 1 m / 45° off the walk, the
calibration error (``srcloc.evaluation.Report.calibration_error``) and the reliability bins
(mean confidence, share within 5 cm / 5°, poses), with the default ``LocalizeConfig``.

    python benches/studies/calibration_study.py MODEL [--seed 3] [--queries 40] [--threads 2]

MODEL: the room mapped from its demo's 20 views (``srcloc demo -o DIR --seed S``'s
``scene.srcloc``).
"""

from __future__ import annotations

import study_tools  # first: it sets OMP_WAIT_POLICY


def main() -> None:
    from srcloc import SceneModel
    from srcloc.evaluation import Report, evaluate
    from srcloc.localize import LocalizeConfig

    args = study_tools.room_study_args(__doc__.splitlines()[0], seed=3, queries=40)
    model = SceneModel.load(args.model)
    query_sets = study_tools.room_query_sets(args.seed, args.queries)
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
