"""What the classifier's shape and training schedule cost and give (issue #31): one scene is
prepared once (fuse, partition, novel views, features), then each variant of the training
fields of ``MapConfig`` trains on that same pool; per variant its forward FLOPs per grid
cell, training time, held-out leaf accuracy, leaf accuracy and pose accuracy on the queries,
and the classifier's time per query.

    python benches/studies/training_study.py [--data DIR] [--threads 2] [--queries 20] \
        --variant before:width=128,steps=1200 --variant narrow:width=64 ...

Without ``--data`` the scene is the demo's synthetic room (``--seed``). A variant is
``NAME:FIELD=VALUE,...`` over the MapConfig defaults; only fields that leave the prepared
pool as it is (classifier shape, training schedule) may change. Run it on an idle host.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)

# Fields a variant may change: they act after prepare_scene, so one pool serves them all.
TRAINING_FIELDS = {
    "width",
    "mlp_width",
    "kernel_size",
    "dilations",
    "coarse_stride",
    "deep_stride",
    "steps",
    "batch_size",
    "crop",
    "lr",
    "label_smoothing",
    "ema_decay",
    "eval_every",
    "patience",
    "target_accuracy",
    # Here only the training's initialisation and batches: the pool is prepared with seed 0.
    "seed",
}


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, body = text.partition(":")
    overrides = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        if key not in TRAINING_FIELDS:
            raise SystemExit(f"--variant {text}: {key!r} is not one of {sorted(TRAINING_FIELDS)}")
        overrides[key] = ast.literal_eval(value.replace(";", ","))
    return name, overrides


def forward_mflop_per_cell(cfg, in_channels: int) -> float:
    """Multiply-adds ×2 of one grid cell through every level net (convs, hidden, logits);
    level 1's at 1/coarse_stride² of the cells, the deeper levels' k×k convolutions at
    1/deep_stride² (plus their 1×1 projection of the features)."""
    c = cfg.classifier_config(in_channels, cfg.branching)
    widths = [c.in_channels] + [c.width] * c.n_convs
    conv_macs = sum(c.kernel_size**2 * a * b for a, b in zip(widths[:-1], widths[1:], strict=True))
    head_macs = [c.width * c.mlp_width + c.mlp_width * m for m in c.branching]
    level_macs = [(conv_macs + head_macs[0]) / c.coarse_stride**2]
    for head in head_macs[1:]:
        if c.deep_stride > 1:
            level_macs.append(conv_macs / c.deep_stride**2 + c.in_channels * c.width + head)
        else:
            level_macs.append(conv_macs + head)
    return 2 * sum(level_macs) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="a frames folder (default: the synthetic room)")
    ap.add_argument("--seed", type=int, default=0, help="the synthetic room's seed")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--variant", action="append", required=True)
    args = ap.parse_args()

    import torch

    from srcloc.bench.tables import spread
    from srcloc.demo import demo_frames
    from srcloc.evaluation import evaluate, query_leaf_accuracy
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, prepare_scene, train_classifier
    from srcloc.mapping.pipeline import scene_model
    from srcloc.threads import torch_threads

    variants = [parse_variant(v) for v in args.variant]
    mapping, queries = demo_frames(args.data, seed=args.seed)
    queries = [q.loaded() if hasattr(q, "loaded") else q for q in spread(queries, args.queries)]
    base = MapConfig(num_threads=args.threads, progress=False)
    with torch_threads(args.threads):
        t0 = time.perf_counter()
        pool = prepare_scene(mapping, base)
        prepare_s = time.perf_counter() - t0
    print(
        f"training study on {args.data or f'synthetic room {args.seed}'}: {len(mapping)} "
        f"mapping frames, {len(pool.feats_VCHW)} training views, {len(queries)} queries, "
        f"{args.threads} threads, prepare {prepare_s:.0f} s ({torch.__version__})"
    )
    print(
        "| variant | MFLOP/cell fwd | steps run | train s | ms/step | held-out acc | "
        "query leaf acc | median cm | recall 5cm/5° | 2cm/2° | classifier ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    loc_cfg = LocalizeConfig(num_threads=args.threads)
    for name, overrides in variants:
        cfg = dataclasses.replace(base, **overrides).validate(len(mapping))
        with torch_threads(args.threads):
            t0 = time.perf_counter()
            net, log = train_classifier(pool, cfg)
            train_s = time.perf_counter() - t0
        model = scene_model(mapping, cfg, pool, net, log, {"train_s": train_s})
        report = evaluate(model, queries, loc_cfg, progress=False)
        leaf_acc = query_leaf_accuracy(model, queries, loc_cfg)
        steps = len(log["step"])
        classifier_ms = report.median_timings_ms().get("classifier", float("nan"))
        mflop = forward_mflop_per_cell(cfg, pool.in_channels)
        print(
            f"| {name} | {mflop:.2f} | {steps} | {train_s:.0f} | "
            f"{1e3 * log['time_s'][-1] / max(steps, 1):.0f} | "
            f"{model.info['holdout_leaf_accuracy']:.3f} | {leaf_acc:.3f} | "
            f"{report.median_t_cm:.3f} | {100 * report.recall(5, 5):.0f} % | "
            f"{100 * report.recall(2, 2):.0f} % | {classifier_ms:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
