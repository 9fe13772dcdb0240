"""Which settings map and localize the outdoor synthetic courtyard best? Issue #32: chosen on
one courtyard (seed 0), reported on another (`srcloc bench viewpoints --scene outdoor`, seed 1).

Each ``--map`` variant (``name:field=value,field=value`` over `MapConfig()`'s defaults, or
``name`` alone for them) maps the courtyard's 20 demo views once; each ``--localize``
variant (the same form over `LocalizeConfig()`) then localizes the queries between the
mapping views and a few off-path cells of `srcloc bench viewpoints --scene outdoor`. Prints
one table row per (map, localize, cell).

    python benches/studies/outdoor_study.py --seed 0 --map defaults \
        "paper:voxel_m=0.1,branching=(100,100),novel_shift_m=2.0" \
        --localize defaults "h512:hypotheses=512"
"""

from __future__ import annotations

import argparse
import ast
import re
import time

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from srcloc.bench.tables import OUTDOOR_RECALLS, accuracy_cells
from srcloc.data import synthetic
from srcloc.demo import demo_frames
from srcloc.evaluation import evaluate, query_leaf_accuracy
from srcloc.localize import LocalizeConfig
from srcloc.mapping import MapConfig, map_scene

# The off-path cells judged (shift m, yaw °): a few of `srcloc bench viewpoints --scene
# outdoor`'s, from near to far.
CELLS = ((1.0, 15.0), (2.0, 30.0), (4.0, 45.0))


def _variant(spec: str, make):
    """(name, config) of ``name:field=value,...`` (``name`` alone: the defaults); a value is
    a Python literal, and commas inside brackets belong to it."""
    name, _, fields = spec.partition(":")
    overrides = {}
    for item in re.split(r",(?![^()]*\))", fields) if fields else []:
        key, _, value = item.partition("=")
        overrides[key] = ast.literal_eval(value)
    return name, make(**overrides)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="the courtyard (default 0)")
    p.add_argument("--map", nargs="+", default=["defaults"], help="MapConfig variants")
    p.add_argument("--localize", nargs="+", default=["defaults"], help="LocalizeConfig variants")
    p.add_argument("--queries", type=int, default=20, help="queries per cell (default 20)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    def map_config(**kw):
        return MapConfig(seed=args.seed, num_threads=args.threads, progress=False, **kw)

    def localize_config(**kw):
        return LocalizeConfig(num_threads=args.threads, **kw)

    mapping, between = demo_frames(None, args.seed, scene="outdoor")
    between = between[:: max(1, len(between) // args.queries)][: args.queries]
    cells = [("between", between)] + [
        (
            f"{shift:g} m {yaw:g} deg",
            synthetic.off_path_frames(
                args.queries, args.seed, shift_m=shift, yaw_deg=yaw, kind="outdoor"
            ),
        )
        for shift, yaw in CELLS
    ]
    print(
        "| map | localize | cell | median | recall 5cm5deg | recall 25cm2deg | no pose | "
        "ms/query | leaf accuracy |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for map_spec in args.map:
        map_name, mcfg = _variant(map_spec, map_config)
        t0 = time.perf_counter()
        model = map_scene(mapping, mcfg)
        print(
            f"| {map_name} | mapping | | {time.perf_counter() - t0:.0f} s | "
            f"held-out {model.info['holdout_leaf_accuracy']:.2f} | {model.n_leaves} leaves | | | |",
            flush=True,
        )
        for loc_spec in args.localize:
            loc_name, lcfg = _variant(loc_spec, localize_config)
            for cell, frames in cells:
                report = evaluate(model, frames, lcfg, progress=False)
                cells_text = accuracy_cells(report, OUTDOOR_RECALLS)
                print(
                    f"| {map_name} | {loc_name} | {cell} | {cells_text} | "
                    f"{report.median_timings_ms()['total']:.0f} | "
                    f"{query_leaf_accuracy(model, frames, lcfg):.2f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
