"""What the classifier's layout and precision cost (issue #17): training steps per second
(batch 4 of 40×56 cells, bf16 autocast, as MapConfig trains) in NCHW and channels-last, with
Adam's per-tensor loop and foreach; and the query-time prediction of a mapped model in
float32 and as its bf16 channels-last copy, with how many leaves stay the same.

    python benches/studies/classifier_speed_study.py MODEL FOLDER [--threads 2] [--rounds 3]

MODEL: a model mapped from FOLDER's frames (e.g. ``srcloc demo --data FOLDER``'s). Each
variant runs ``--rounds`` times, interleaved, so that a host whose speed drifts shows it.
"""

from __future__ import annotations

import argparse
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def steps_per_s(channels_last: bool, foreach: bool, steps: int = 30) -> float:
    import torch
    import torch.nn.functional as F

    from srcloc.models.classifier import (
        ClassifierConfig,
        HierarchicalClassifier,
        masked_hierarchical_loss,
    )

    torch.manual_seed(0)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    x = F.normalize(torch.randn(4, 128, 40, 56), dim=1).contiguous(memory_format=layout)
    y = torch.randint(0, 64, (4, 2, 40, 56))
    net = HierarchicalClassifier(ClassifierConfig()).train().to(memory_format=layout)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, foreach=foreach)

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            logits = net(x, y)
        loss = masked_hierarchical_loss(logits, y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(3):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model")
    p.add_argument("folder")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    import numpy as np
    import torch

    from srcloc.data import read_frames
    from srcloc.scene_model import SceneModel

    torch.set_num_threads(args.threads)
    train = {"NCHW, Adam loop": (False, False), "channels-last, Adam loop": (True, False)}
    train["channels-last, Adam foreach (default)"] = (True, True)
    rates: dict[str, list[float]] = {k: [] for k in train}
    for _ in range(args.rounds):
        for name, (channels_last, foreach) in train.items():
            rates[name].append(steps_per_s(channels_last, foreach))
    print(f"| training ({args.threads} threads) | steps/s per round |")
    print("|---|---|")
    for name, r in rates.items():
        print(f"| {name} | {', '.join(f'{v:.2f}' for v in r)} |")

    model = SceneModel.load(args.model)
    used = set(model.info["frame_names"])
    frames = [f for f in read_frames(args.folder) if f.name not in used][::7][:6]
    extractor = model.extractor()
    feats = [extractor.extract(f.loaded().image)[None] for f in frames]
    nets = {"float32": model.classifier(), "bf16 channels-last": model.classifier().fast_copy()}
    reference = [nets["float32"].predict(f, model.leaf_id_table)[0] for f in feats]
    print(f"| query-time classifier ({args.threads} threads) | ms per query | leaves as float32 |")
    print("|---|---|---|")
    for name, net in nets.items():
        times, same = [], []
        for _ in range(args.rounds):
            for f, ref in zip(feats, reference, strict=True):
                t0 = time.perf_counter()
                leaf = net.predict(f, model.leaf_id_table)[0]
                times.append(time.perf_counter() - t0)
                same.append(float((leaf == ref).float().mean()))
        print(f"| {name} | {1e3 * np.median(times):.1f} | {100 * np.mean(same):.1f} % |")


if __name__ == "__main__":
    main()
