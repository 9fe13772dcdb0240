"""The feature-metric refinement against none, on one model of synthetic room ``--seed``:
median error, recall at 5 cm / 5° and the match stage's median time (the refinement is
counted there) with ``LocalizeConfig.featuremetric`` False and True, in one process.

    python benches/studies/featuremetric_ab_study.py MODEL [--seed 0] [--queries 20]
        [--threads 2]

MODEL: the room mapped from its demo's 20 views (e.g. ``srcloc demo -o DIR``'s
``scene.srcloc``). Query sets: 0.5 m / 30° off the walk (``synthetic.off_path_frames``) and
the demo's views between the mapping views.
"""

from __future__ import annotations

import study_tools  # first: it sets OMP_WAIT_POLICY


def main() -> None:
    from srcloc import SceneModel
    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig

    args = study_tools.room_study_args(__doc__.splitlines()[0])
    model = SceneModel.load(args.model)
    query_sets = study_tools.room_query_sets(args.seed, args.queries, far=False)
    for name, frames in query_sets.items():
        for refine in (False, True):
            cfg = LocalizeConfig(num_threads=args.threads, featuremetric=refine)
            report = evaluate(model, frames, cfg, progress=False)
            ms = report.median_timings_ms()
            print(
                f"{name}, featuremetric={refine}: median {report.median_t_cm:.3f} cm / "
                f"{report.median_r_deg:.3f} deg, recall 5 cm/5 deg {report.recall(5, 5):.2f}, "
                f"match {ms['match']:.1f} ms, total {ms['total']:.1f} ms"
            )


if __name__ == "__main__":
    main()
