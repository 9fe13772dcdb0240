"""What the extractor's batch norms and activation cost at query time in float32 (issue #31):
srcloc's ALIKED (its batch norms as kornia runs them), the same with each batch norm folded
into the convolution before it, and folded with SELU computed from ``exp`` instead of
torch's ``selu``, each run on the same query images, taking turns per query, at each thread
count; median ms per variant, the ratio to the first and the largest feature difference
from it.

    python benches/studies/extractor_study.py FOLDER [--threads 1 2] [--queries 20]

The queries are FOLDER's frames that ``srcloc demo`` does not map, at the working size
480×640. Run it on an idle host.
"""

from __future__ import annotations

import argparse
import time

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)
import torch


class ExpSelu(torch.nn.Module):
    """SELU as ``scale · (relu(x) + α · (exp(min(x, 0)) − 1))``: torch's CPU ``selu`` goes
    through ``expm1``, which is not vectorised on every build."""

    alpha, scale = 1.6732632423543772, 1.0507009873554805

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        neg = torch.clamp(x, max=0.0).exp_().sub_(1.0).mul_(self.alpha)
        return x.clamp_(min=0.0).add_(neg).mul_(self.scale)


def fold_batch_norms(net: torch.nn.Module) -> None:
    """Fold each backbone block's eval-mode batch norms into the convolution before them
    (``conv → bn → gate`` in every block; for a deformable convolution, into the weights it
    samples with): the same function to float rounding."""
    from kornia.feature.aliked.aliked import DeformableConv2d
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for block in (net.block1, net.block2, net.block3, net.block4):
        for conv_name, bn_name in (("conv1", "bn1"), ("conv2", "bn2")):
            conv, bn = getattr(block, conv_name), getattr(block, bn_name)
            if isinstance(conv, DeformableConv2d):
                conv.regular_conv = fuse_conv_bn_eval(conv.regular_conv, bn)
            else:
                setattr(block, conv_name, fuse_conv_bn_eval(conv, bn))
            setattr(block, bn_name, torch.nn.Identity())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--queries", type=int, default=20)
    args = p.parse_args()
    import numpy as np

    from srcloc.bench.tables import cpu_name, spread
    from srcloc.models.extractors import get_extractor

    _, queries = study_tools.demo_split(args.folder)
    queries = spread(queries, args.queries)
    images = [q.image for q in queries]
    if images[0].shape[:2] != (480, 640):
        raise SystemExit(f"{args.folder}: the study wants 480×640 frames")

    variants = {"batch norms (kornia's)": get_extractor("aliked-n16")}
    folded, fast = get_extractor("aliked-n16"), get_extractor("aliked-n16")
    fold_batch_norms(folded.net)
    fold_batch_norms(fast.net)
    variants["folded"] = folded
    fast.net.gate = ExpSelu()
    for block in (fast.net.block1, fast.net.block2, fast.net.block3, fast.net.block4):
        block.gate = fast.net.gate
    variants["folded, exp SELU"] = fast
    names = list(variants)
    print(f"{cpu_name()}; {len(images)} queries of {args.folder}, torch {torch.__version__}")
    print("| threads | variant | ms | ratio | largest feature difference |")
    print("|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        ms = {n: [] for n in names}
        diff = dict.fromkeys(names, 0.0)
        with torch.inference_mode():
            for image in images:
                x = torch.from_numpy(image[None]).permute(0, 3, 1, 2).float().div_(255.0)
                x = x.contiguous(memory_format=torch.channels_last)
                feats = {}
                for n in names:
                    t0 = time.perf_counter()
                    feats[n] = variants[n].forward_batch(x)
                    ms[n].append(1e3 * (time.perf_counter() - t0))
                for n in names:
                    diff[n] = max(diff[n], float((feats[n] - feats[names[0]]).abs().max()))
        base = float(np.median(ms[names[0]]))
        for n in names:
            m = float(np.median(ms[n]))
            print(f"| {threads} | {n} | {m:.1f} | {m / base:.2f} | {diff[n]:.1e} |")


if __name__ == "__main__":
    main()
