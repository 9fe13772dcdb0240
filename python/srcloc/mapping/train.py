"""Training the hierarchical classifier on a prepared :class:`~srcloc.mapping.ScenePool`.

:func:`training_step` is the one optimisation step; :func:`train_classifier` runs it under
Adam with an exponential moving average of the weights and early stopping on the held-out
frames, and :func:`srcloc.mapping.reptile` runs it as its inner loop.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import torch

from srcloc.errors import ModelFileError
from srcloc.mapping.config import MapConfig
from srcloc.mapping.prepare import ScenePool
from srcloc.models.classifier import (
    HierarchicalClassifier,
    leaf_accuracy,
    masked_hierarchical_loss,
)


def sample_batch(
    pool: ScenePool, rng: np.random.Generator, batch: int, crop: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """``batch`` random ``crop`` (rows, cols) windows of random training views (uniform, or
    by ``pool.view_weights``): float32 features (B, C, h, w), channels-last, and int64 paths
    (B, L, h, w)."""
    n_views, _, h, w = pool.feats_VCHW.shape
    ch, cw = min(crop[0], h), min(crop[1], w)
    xs, ys = [], []
    for _ in range(batch):
        if pool.view_weights is None:
            v = int(rng.integers(n_views))
        else:
            v = int(rng.choice(n_views, p=pool.view_weights))
        r, c = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
        xs.append(pool.feats_VCHW[v, :, r : r + ch, c : c + cw])
        ys.append(pool.paths_VLHW[v, :, r : r + ch, c : c + cw])
    feats = torch.stack(xs).to(dtype=torch.float32, memory_format=torch.channels_last)
    return feats, torch.stack(ys)


def training_step(
    net: HierarchicalClassifier,
    optimizer: torch.optim.Optimizer,
    pool: ScenePool,
    rng: np.random.Generator,
    cfg: MapConfig,
) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
    """One optimisation step of ``net`` on a batch drawn from ``pool`` with ``rng``.

    Returns the loss, the per-level logits and the batch's paths (B, L, h, w).
    """
    x, y = sample_batch(pool, rng, cfg.batch_size, cfg.crop)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.use_bf16):
        logits = net(x, y)
    loss = masked_hierarchical_loss(logits, y, cfg.label_smoothing)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss, logits, y


def evaluate_pool(
    net: HierarchicalClassifier,
    feats: torch.Tensor,
    paths: torch.Tensor,
    table: np.ndarray,
    bf16: bool,
) -> float:
    """Leaf accuracy over the labelled cells of ``feats`` (predicted parents)."""
    was_training = net.training
    net.eval()
    right = total = 0
    for i in range(len(feats)):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            _, _, pred = net.predict(feats[i : i + 1].float(), table)
        mask = (paths[i : i + 1] >= 0).all(1)
        right += int(((pred == paths[i : i + 1]).all(1) & mask).sum())
        total += int(mask.sum())
    net.train(was_training)
    return right / total if total else float("nan")


def train_classifier(
    pool: ScenePool, cfg: MapConfig, init_state: dict[str, torch.Tensor] | None = None
) -> tuple[HierarchicalClassifier, dict[str, list]]:
    """Train a classifier on a prepared pool; returns the best (held-out) net and its log.

    The log holds per step ``step``, ``loss``, ``acc`` (teacher-forced, on the batch) and
    ``time_s``; per evaluation ``eval_step`` and ``eval_acc``; and ``best_eval_acc``.
    """
    from tqdm.auto import tqdm

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    ccfg = cfg.classifier_config(pool.in_channels, pool.leaf_id_table.shape)
    # Channels-last: oneDNN's bf16 convolutions and the FiLM products run faster in it
    # (docs/measurements.md, "Mapping").
    net = HierarchicalClassifier(ccfg).to(memory_format=torch.channels_last)
    if init_state is not None:
        try:
            net.load_state_dict(init_state, strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise ModelFileError(
                f"init: the initialisation does not fit this classifier config ({first})"
            ) from exc
    net.train()
    # foreach: one kernel per operation over all tensors instead of a loop over them.
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, foreach=True)
    # A few steps at a high learning rate make the weights swing from batch to batch
    # (docs/measurements.md, "Mapping"); an exponential moving average of the weights is
    # what gets evaluated and returned.
    ema = copy.deepcopy(net) if cfg.ema_decay > 0 else net
    log: dict[str, list] = {
        "step": [],
        "loss": [],
        "acc": [],
        "time_s": [],
        "eval_step": [],
        "eval_acc": [],
    }
    best_acc, best_state, bad_evals = -1.0, None, 0
    has_holdout = len(pool.holdout_feats) > 0
    t_start = time.perf_counter()
    bar = tqdm(total=cfg.steps, disable=not cfg.progress, desc="training", unit="step")
    try:
        for step in range(1, cfg.steps + 1):
            loss, logits, y = training_step(net, opt, pool, rng, cfg)
            if ema is not net:
                decay = min(cfg.ema_decay, (1 + step) / (10 + step))
                with torch.no_grad():
                    for p_ema, p in zip(ema.parameters(), net.parameters(), strict=True):
                        p_ema.lerp_(p.detach(), 1.0 - decay)
            loss_value = float(loss.detach())
            with torch.no_grad():
                pred = torch.stack([lg.argmax(1) for lg in logits], 1)
                acc = leaf_accuracy(pred, y)  # teacher-forced: a training-batch estimate
            elapsed = time.perf_counter() - t_start
            log["step"].append(step)
            log["loss"].append(loss_value)
            log["acc"].append(acc)
            log["time_s"].append(elapsed)
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.3f}", acc=f"{acc:.2f}", refresh=False)
            last = step == cfg.steps
            out_of_time = cfg.time_budget_s is not None and elapsed > cfg.time_budget_s
            if has_holdout and (step % cfg.eval_every == 0 or last or out_of_time):
                eval_acc = evaluate_pool(
                    ema, pool.holdout_feats, pool.holdout_paths, pool.leaf_id_table, cfg.use_bf16
                )
                log["eval_step"].append(step)
                log["eval_acc"].append(eval_acc)
                bar.set_postfix(loss=f"{loss_value:.3f}", acc=f"{acc:.2f}", held=f"{eval_acc:.2f}")
                if eval_acc > best_acc:
                    best_acc, bad_evals = eval_acc, 0
                    best_state = copy.deepcopy(ema.state_dict())
                else:
                    bad_evals += 1
                if bad_evals >= cfg.patience:
                    break
                if cfg.target_accuracy is not None and eval_acc >= cfg.target_accuracy:
                    break
            if out_of_time:
                break
    finally:
        bar.close()
    if best_state is not None:
        ema.load_state_dict(best_state)
    ema.eval()
    log["best_eval_acc"] = [best_acc] if best_state is not None else []
    return ema, log


__all__ = ["evaluate_pool", "sample_batch", "train_classifier", "training_step"]
