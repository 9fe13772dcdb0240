"""Reptile study: does a meta-learned initialisation reach a leaf accuracy in fewer steps?

Pre-trains with :func:`srcloc.mapping.reptile` on synthetic scenes of several seeds, then maps
an unseen synthetic scene from the Reptile initialisation and from random initialisation
(same pool, same batches, same seed) and prints the held-out leaf accuracy every
``--eval-every`` steps and the first step at which each reaches the thresholds.

    python benches/studies/reptile_study.py --threads 2
"""

from __future__ import annotations

import argparse
import json
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def _first_step(log: dict, threshold: float) -> int | None:
    for step, acc in zip(log["eval_step"], log["eval_acc"], strict=True):
        if acc >= threshold:
            return step
    return None


def _window_means(log: dict, every: int) -> list[float]:
    # Teacher-forced accuracy on the training batches, averaged over each evaluation window:
    # how fast the classifier fits the mapping views, which is what Reptile optimises.
    acc = log["acc"]
    return [sum(acc[i : i + every]) / len(acc[i : i + every]) for i in range(0, len(acc), every)]


def _first_window(means: list[float], every: int, threshold: float) -> int | None:
    for i, acc in enumerate(means):
        if acc >= threshold:
            return (i + 1) * every
    return None


def main() -> None:
    import numpy as np

    from srcloc.data.synthetic import DEFAULT_K, make_frames
    from srcloc.mapping import MapConfig, prepare_scene, reptile, train_classifier
    from srcloc.models.extractors import get_extractor
    from srcloc.threads import torch_threads

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pretrain-seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    p.add_argument("--test-seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--size", type=int, nargs=2, default=[480, 640])
    p.add_argument("--branching", type=int, nargs="+", default=list(MapConfig.branching))
    p.add_argument("--width", type=int, default=MapConfig.width)
    p.add_argument("--aug-views", type=int, default=MapConfig.aug_views)
    p.add_argument("--outer-steps", type=int, default=300)
    p.add_argument("--inner-lr", type=float, default=0.05)
    p.add_argument("--epsilon", type=float, default=5e-4)
    p.add_argument("--steps", type=int, default=MapConfig.steps)
    p.add_argument("--eval-every", type=int, default=25)
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.02, 0.05, 0.1])
    p.add_argument("--train-thresholds", type=float, nargs="+", default=[0.2, 0.4, 0.6])
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()

    # The mapping defaults but for the shape options, no early stop and two held-out frames.
    cfg = MapConfig(
        branching=tuple(a.branching),
        width=a.width,
        mlp_width=a.width,
        steps=a.steps,
        eval_every=a.eval_every,
        patience=10**6,
        aug_views=a.aug_views,
        holdout_frames=2,
        progress=False,
        num_threads=a.threads,
    )
    with torch_threads(a.threads):
        extractor = get_extractor(cfg.extractor)
        K = np.diag([a.size[0] / 480, a.size[0] / 480, 1.0]) @ DEFAULT_K
        t0 = time.perf_counter()
        pools = [
            prepare_scene(make_frames(a.frames, seed=s, size=tuple(a.size), K=K), cfg, extractor)
            for s in a.pretrain_seeds
        ]
        test_pool = prepare_scene(
            make_frames(a.frames, seed=a.test_seed, size=tuple(a.size), K=K), cfg, extractor
        )
        t_prep = time.perf_counter() - t0
        t0 = time.perf_counter()
        init = reptile(
            pools,
            cfg,
            outer_steps=a.outer_steps,
            inner_lr=a.inner_lr,
            epsilon=a.epsilon,
            seed=1,
        )
        t_meta = time.perf_counter() - t0
        _, log_rand = train_classifier(test_pool, cfg)
        _, log_meta = train_classifier(test_pool, cfg, init)
    train_rand = _window_means(log_rand, a.eval_every)
    train_meta = _window_means(log_meta, a.eval_every)
    result = {
        "prepare_s": round(t_prep, 1),
        "reptile_s": round(t_meta, 1),
        "threads": a.threads,
        "config": vars(a),
        "curve_random": [round(x, 3) for x in log_rand["eval_acc"]],
        "curve_reptile": [round(x, 3) for x in log_meta["eval_acc"]],
        "eval_steps": log_rand["eval_step"],
        "first_step_random": {t: _first_step(log_rand, t) for t in a.thresholds},
        "first_step_reptile": {t: _first_step(log_meta, t) for t in a.thresholds},
        "train_curve_random": [round(x, 3) for x in train_rand],
        "train_curve_reptile": [round(x, 3) for x in train_meta],
        "train_first_step_random": {
            t: _first_window(train_rand, a.eval_every, t) for t in a.train_thresholds
        },
        "train_first_step_reptile": {
            t: _first_window(train_meta, a.eval_every, t) for t in a.train_thresholds
        },
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
