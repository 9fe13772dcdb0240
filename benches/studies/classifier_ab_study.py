"""Two versions of the classifier's code against each other: a training step and ``predict``
of the default classifier config (``MapConfig``'s strides), float32, channels-last, on
random features (batch 4 of 40 × 56 cells; a 60 × 80 query map).

    python benches/studies/classifier_ab_study.py OLD/classifier.py NEW/classifier.py \\
        [--threads 2] [--rounds 12]

Each ``classifier.py`` (e.g. ``git show REV:python/srcloc/models/classifier.py > old.py``)
is loaded as its own module in this one process; the two take turns in ``--rounds`` paired
rounds of 5 steps and 5 predicts, the order swapped every round, so that a host whose speed
drifts moves both. Prints the medians and the median of the paired new/old ratios, after
checking that both give the same logits for the same weights.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def load(path: str, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    import numpy as np
    import torch

    from srcloc.mapping import MapConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old")
    parser.add_argument("new")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=12)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    strides = {"coarse_stride": MapConfig.coarse_stride, "deep_stride": MapConfig.deep_stride}
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 128, 40, 56, generator=g).contiguous(memory_format=torch.channels_last)
    y = torch.randint(0, 64, (4, 2, 40, 56), generator=g)
    query = torch.randn(1, 128, 60, 80, generator=g)
    table = np.arange(64 * 64).reshape(64, 64)
    runs = {}
    for key, path in (("old", args.old), ("new", args.new)):
        module = load(path, f"classifier_{key}")
        torch.manual_seed(0)
        net = module.HierarchicalClassifier(module.ClassifierConfig(**strides))
        net = net.to(memory_format=torch.channels_last).train()
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, foreach=True)
        runs[key] = (module, net, opt)
    runs["new"][1].load_state_dict(runs["old"][1].state_dict())
    with torch.no_grad():
        pairs = zip(runs["old"][1](x, y), runs["new"][1](x, y), strict=True)
        print(f"max logit difference {max(float((a - b).abs().max()) for a, b in pairs):.2g}")
    fast = {key: net.fast_copy(bf16=False) for key, (_, net, _) in runs.items()}

    def step(key: str) -> None:
        module, net, opt = runs[key]
        loss = module.masked_hierarchical_loss(net(x, y), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def timed_ms(fn, n: int = 5) -> float:
        t = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t) / n * 1e3

    for key in runs:
        timed_ms(lambda key=key: step(key), 3)
        timed_ms(lambda key=key: fast[key].predict(query, table), 3)
    times = {key: {"step": [], "predict": []} for key in runs}
    for r in range(args.rounds):
        for key in ("old", "new") if r % 2 == 0 else ("new", "old"):
            times[key]["step"].append(timed_ms(lambda key=key: step(key)))
            times[key]["predict"].append(timed_ms(lambda key=key: fast[key].predict(query, table)))
    for what in ("step", "predict"):
        old, new = (np.array(times[key][what]) for key in ("old", "new"))
        print(
            f"{args.threads} threads, {what}: old {np.median(old):.1f} ms, new "
            f"{np.median(new):.1f} ms, median new/old of the paired rounds "
            f"{np.median(new / old):.3f}"
        )


if __name__ == "__main__":
    main()
