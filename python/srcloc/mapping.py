"""Mapping: a few posed RGB-D frames → a :class:`srcloc.SceneModel` (DESIGN.md §1 steps 1–5).

``map_scene`` runs fuse → partition → labels → features → training. The CPU-time plan
(DESIGN.md §5 says the paper's schedule is hours on 2 cores):

- Features are computed once per view: every mapping frame plus ``aug_views`` augmented copies
  (scale, in-plane rotation about the principal point, brightness) are extracted up front and
  cached; training then samples random crops of the cached maps, so a step costs only the
  classifier. The augmentation is a valid camera (focal scaled, rotated about its axis), so the
  augmented depth map (warped by nearest neighbour) is labelled exactly by the labeller.
- A narrow 3×3 classifier under bf16 autocast, Adam, early stop on held-out frames' leaf
  accuracy (frames fused into the map, never trained on), optionally a Reptile initialisation.

``reptile`` meta-learns such an initialisation over several scenes.
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from srcloc.errors import InputError, ModelFileError
from srcloc.matching import DescriptorBank
from srcloc.models.classifier import (
    ClassifierConfig,
    HierarchicalClassifier,
    leaf_accuracy,
    masked_hierarchical_loss,
)
from srcloc.models.extractors import DEFAULT_EXTRACTOR, GRID_STRIDE, Extractor, get_extractor

INIT_MAGIC = "srcloc-classifier-init"
INIT_FORMAT_VERSION = 1


@dataclass
class MapConfig:
    """Options of :func:`map_scene` (saved inside the model file)."""

    # features
    extractor: str = DEFAULT_EXTRACTOR
    extractor_weights: str | None = None
    # map geometry
    voxel_m: float = 0.02
    branching: tuple[int, ...] = (64, 64)
    leaf_centers: int = 10
    # classifier shape (see ClassifierConfig)
    width: int = 128
    mlp_width: int = 128
    kernel_size: int = 3
    dilations: tuple[int, ...] = (4, 2)
    # training
    # The held-out accuracy still climbs at 600 steps; measured on the demo's 20 synthetic
    # views (60 unseen queries, leaf accuracy) 600 / 1200 / 2000 steps gave 0.47 / 0.59 / 0.65,
    # and 1200 against 600 took the localization median from 0.34 to 0.28 cm (RANSAC alone
    # 1.82 to 1.56 cm) and on SUN3D fragment 1 from 1.39 to 1.28 cm, for 100 s more mapping.
    steps: int = 1200
    batch_size: int = 4
    crop: tuple[int, int] = (40, 56)
    lr: float = 1e-3
    label_smoothing: float = 0.1
    ema_decay: float = 0.98
    bf16: bool = True
    aug_views: int = 2
    scale_range: tuple[float, float] = (0.7, 1.5)
    rotation_deg: float = 30.0
    brightness: float = 20.0
    holdout_frames: int = 1
    eval_every: int = 100
    patience: int = 4
    target_accuracy: float | None = None
    # None keeps results bit-exact for a seed; the demo sets a budget so a slow host still
    # finishes in minutes.
    time_budget_s: float | None = None
    init_path: str | None = None
    seed: int = 0
    num_threads: int | None = None
    progress: bool = True

    def validate(self, n_frames: int | None = None) -> MapConfig:
        def need(cond: bool, name: str, what: str) -> None:
            if not cond:
                raise InputError(f"MapConfig.{name}: {what}, got {getattr(self, name)!r}")

        need(self.voxel_m > 0, "voxel_m", "must be > 0")
        need(len(self.branching) >= 1 and min(self.branching) >= 2, "branching", "levels >= 2")
        need(self.leaf_centers >= 1, "leaf_centers", "must be >= 1")
        need(self.steps >= 0, "steps", "must be >= 0")
        need(self.batch_size >= 1, "batch_size", "must be >= 1")
        need(len(self.crop) == 2 and min(self.crop) >= 4, "crop", "(rows, cols) >= 4 cells")
        need(self.lr > 0, "lr", "must be > 0")
        need(0 <= self.label_smoothing < 1, "label_smoothing", "must be in [0, 1)")
        need(0 <= self.ema_decay < 1, "ema_decay", "must be in [0, 1)")
        need(self.aug_views >= 0, "aug_views", "must be >= 0")
        need(0 < self.scale_range[0] <= self.scale_range[1], "scale_range", "0 < low <= high")
        need(self.rotation_deg >= 0 and self.brightness >= 0, "rotation_deg", "must be >= 0")
        need(self.holdout_frames >= 0, "holdout_frames", "must be >= 0")
        need(self.eval_every >= 1 and self.patience >= 1, "eval_every", "must be >= 1")
        need(self.num_threads is None or self.num_threads >= 1, "num_threads", "must be >= 1")
        if n_frames is not None and n_frames - self.holdout_frames < 1:
            raise InputError(
                f"frames: {n_frames} frame(s) leave none to train on with "
                f"holdout_frames={self.holdout_frames}"
            )
        ClassifierConfig(branching=tuple(self.branching), **self._classifier_kwargs()).validate()
        return self

    def _classifier_kwargs(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "mlp_width": self.mlp_width,
            "kernel_size": self.kernel_size,
            "dilations": tuple(self.dilations),
        }

    def classifier_config(self, in_channels: int, branching: Sequence[int]) -> ClassifierConfig:
        return ClassifierConfig(
            in_channels=in_channels,
            branching=tuple(int(b) for b in branching),
            **self._classifier_kwargs(),
        ).validate()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MapConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InputError(f"MapConfig: unknown option(s) {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


# ---------------------------------------------------------------------------------------------
# Views: augmentation, labels, features
# ---------------------------------------------------------------------------------------------


def augment_frame(frame, rng: np.random.Generator, cfg: MapConfig, name: str):
    """A random similarity-warped, brightness-shifted copy of ``frame`` as a valid camera.

    Scaling by ``s`` and rotating by ``θ`` about the principal point is the image of the same
    scene seen by a camera with focal ``s·f`` rotated by ``θ`` about its optical axis, so the
    warped depth (nearest neighbour: no mixed depths at edges) with that camera's ``K`` and
    pose labels the new view exactly. (Exact for ``fx == fy``; near-exact otherwise.)
    """
    import cv2

    from srcloc.data import Frame

    s = float(rng.uniform(*cfg.scale_range))
    theta = math.radians(float(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)))
    delta = float(rng.uniform(-cfg.brightness, cfg.brightness))
    K = frame.K
    c = np.array([K[0, 2], K[1, 2]])
    R2 = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    A = np.concatenate([s * R2, (c - s * R2 @ c)[:, None]], axis=1)
    h, w = frame.size
    image = cv2.warpAffine(frame.image, A, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    image = np.clip(image.astype(np.float32) + delta, 0, 255).astype(np.uint8)
    depth = cv2.warpAffine(
        frame.depth,
        A,
        (w, h),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    K_new = K.copy()
    K_new[0, 0] *= s
    K_new[1, 1] *= s
    K_new[0, 1] *= s
    R3 = np.eye(4)
    R3[:2, :2] = R2
    # New camera coordinates X' = R3 X, so cam_to_world' = cam_to_world · R3ᵀ.
    return Frame(image, depth, K_new, frame.cam_to_world @ R3.T, name)


@dataclass
class ScenePool:
    """A scene prepared for training: cached features and labels of all views."""

    tree: Any
    leaf_id_table: np.ndarray
    feats_VCHW: torch.Tensor  # training views (originals + augmented), bf16 or float32
    paths_VLHW: torch.Tensor  # int64, child index per level, -1 = unlabelled
    holdout_feats: torch.Tensor
    holdout_paths: torch.Tensor
    extractor_name: str
    extractor_digest: str
    in_channels: int
    timings: dict[str, float] = field(default_factory=dict)
    n_points: int = 0
    bank: DescriptorBank | None = None  # the unaugmented views' cells, for matching


def _check_frames(frames: Sequence) -> tuple[int, int]:
    if len(frames) == 0:
        raise InputError("frames: empty; mapping needs posed RGB-D frames")
    sizes = {tuple(f.size) for f in frames}
    if len(sizes) != 1:
        raise InputError(f"frames: all frames must have one size, got {sorted(sizes)}")
    (h, w) = sizes.pop()
    if h % GRID_STRIDE or w % GRID_STRIDE:
        raise InputError(f"frames: height and width must be multiples of 8, got {h}x{w}")
    missing = [f.name for f in frames if not f.has_depth]
    if missing:
        raise InputError(f"frames: mapping needs depth; frame(s) without it: {missing[:5]}")
    return h, w


def _holdout_indices(n: int, k: int) -> list[int]:
    # Evenly inside the sequence, never the ends: held-out views then lie between mapping views.
    if k == 0:
        return []
    return sorted({int(round((i + 1) * (n - 1) / (k + 1))) for i in range(k)})


def prepare_scene(
    frames: Sequence, cfg: MapConfig, extractor: Extractor | None = None, progress=None
) -> ScenePool:
    """Fuse, partition, label and extract features of all (augmented) views of one scene."""
    from srcloc.data.fusion import fuse
    from srcloc.data.labels import grid_world_points, label_frames
    from srcloc.partition import PartitionTree

    cfg.validate(len(frames))
    _check_frames(frames)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    frames = [f.loaded() if hasattr(f, "loaded") else f for f in frames]
    points_P3, _ = fuse(frames, voxel_m=cfg.voxel_m)
    timings["fuse_s"] = time.perf_counter() - t0
    if len(points_P3) < int(np.prod(cfg.branching)):
        # The tree refuses too few points too; this message says which knob to turn.
        raise InputError(
            f"frames: the fused cloud has {len(points_P3)} points, fewer than the "
            f"{int(np.prod(cfg.branching))} leaves of branching={tuple(cfg.branching)}; "
            f"use a smaller branching or voxel_m"
        )
    t0 = time.perf_counter()
    tree = PartitionTree.build(
        points_P3,
        branching=tuple(cfg.branching),
        leaf_centers=cfg.leaf_centers,
        seed=cfg.seed,
        num_threads=cfg.num_threads,
    )
    timings["partition_s"] = time.perf_counter() - t0

    if extractor is None:
        extractor = get_extractor(cfg.extractor, cfg.extractor_weights)
    held = set(_holdout_indices(len(frames), cfg.holdout_frames))
    rng = np.random.default_rng(cfg.seed)
    train_views, held_views, originals = [], [], []
    for i, f in enumerate(frames):
        if i in held:
            held_views.append(f)
            continue
        originals.append(len(train_views))
        train_views.append(f)
        for a in range(cfg.aug_views):
            train_views.append(augment_frame(f, rng, cfg, f"{f.name}#aug{a}"))

    t0 = time.perf_counter()
    store_dtype = torch.bfloat16 if cfg.bf16 else torch.float32

    def extract_all(views: list) -> tuple[torch.Tensor, torch.Tensor]:
        if not views:
            return torch.zeros(0), torch.zeros(0, dtype=torch.int64)
        feats = []
        for v in views:
            feats.append(extractor.extract(v.image).to(store_dtype))
            if progress is not None:
                progress.update(1)
        paths = torch.from_numpy(np.asarray(label_frames(views, tree), dtype=np.int64))
        return torch.stack(feats), paths

    feats, paths = extract_all(train_views)
    hfeats, hpaths = extract_all(held_views)
    timings["features_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bank = DescriptorBank.build(
        [feats[i] for i in originals] + list(hfeats),
        [grid_world_points(train_views[i]) for i in originals]
        + [grid_world_points(f) for f in held_views],
        tree,
        len(tree.leaf_candidates),
    )
    timings["bank_s"] = time.perf_counter() - t0
    return ScenePool(
        tree=tree,
        leaf_id_table=np.asarray(tree.leaf_id_table, dtype=np.int64),
        feats_VCHW=feats,
        paths_VLHW=paths,
        holdout_feats=hfeats,
        holdout_paths=hpaths,
        extractor_name=extractor.name,
        extractor_digest=extractor.weights_digest,
        in_channels=extractor.out_channels,
        timings=timings,
        n_points=len(points_P3),
        bank=bank,
    )


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


def _sample_batch(
    pool: ScenePool, rng: np.random.Generator, batch: int, crop: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    n_views, _, h, w = pool.feats_VCHW.shape
    ch, cw = min(crop[0], h), min(crop[1], w)
    xs, ys = [], []
    for _ in range(batch):
        v = int(rng.integers(n_views))
        r, c = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
        xs.append(pool.feats_VCHW[v, :, r : r + ch, c : c + cw])
        ys.append(pool.paths_VLHW[v, :, r : r + ch, c : c + cw])
    return torch.stack(xs).float(), torch.stack(ys)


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


def _set_threads(num_threads: int | None) -> None:
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))


def train_classifier(
    pool: ScenePool, cfg: MapConfig, init_state: dict[str, torch.Tensor] | None = None
) -> tuple[HierarchicalClassifier, dict[str, list]]:
    """Train a classifier on a prepared pool; returns the best (held-out) net and its log."""
    from tqdm.auto import tqdm

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    ccfg = cfg.classifier_config(pool.in_channels, pool.leaf_id_table.shape)
    net = HierarchicalClassifier(ccfg)
    if init_state is not None:
        try:
            net.load_state_dict(init_state, strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise ModelFileError(
                f"init: the initialisation does not fit this classifier config ({first})"
            ) from exc
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    # Few steps at a high learning rate make the weights swing from batch to batch (measured:
    # held-out accuracy 0.31 → 0.004 → 0.22 within 100 steps); an exponential moving average
    # of the weights is what gets evaluated and returned.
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
            x, y = _sample_batch(pool, rng, cfg.batch_size, cfg.crop)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                logits = net(x, y)
            loss = masked_hierarchical_loss(logits, y, cfg.label_smoothing)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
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
                    ema, pool.holdout_feats, pool.holdout_paths, pool.leaf_id_table, cfg.bf16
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


def _load_init(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such initialisation file")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for damaged archives
        raise ModelFileError(f"{path}: corrupt or truncated initialisation file ({exc})") from exc
    if not isinstance(d, dict) or d.get("magic") != INIT_MAGIC:
        raise ModelFileError(f"{path}: not a srcloc classifier initialisation file")
    if int(d.get("format_version", 0)) > INIT_FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: initialisation format {d.get('format_version')} is newer than this "
            f"srcloc reads ({INIT_FORMAT_VERSION})"
        )
    return dict(d["state"])


def save_init(state: dict[str, torch.Tensor], path: str | os.PathLike, info: dict | None = None):
    """Write a classifier initialisation (e.g. from :func:`reptile`) atomically."""
    import io

    from srcloc.fileio import atomic_write

    buf = io.BytesIO()
    torch.save(
        {
            "magic": INIT_MAGIC,
            "format_version": INIT_FORMAT_VERSION,
            "state": {k: v.detach().cpu() for k, v in state.items()},
            "info": dict(info or {}),
        },
        buf,
    )
    with atomic_write(path, "wb") as f:
        f.write(buf.getbuffer())


def map_scene(
    frames: Sequence, config: MapConfig | None = None, extractor: Extractor | None = None
):
    """Map a scene from posed RGB-D ``frames``; returns a :class:`srcloc.SceneModel`."""
    from tqdm.auto import tqdm

    from srcloc.scene_model import SceneModel

    cfg = (config or MapConfig()).validate(len(frames))
    _set_threads(cfg.num_threads)
    init_state = _load_init(cfg.init_path) if cfg.init_path else None
    t0 = time.perf_counter()
    n_held = len(_holdout_indices(len(frames), cfg.holdout_frames))
    n_views = (len(frames) - n_held) * (1 + cfg.aug_views) + n_held
    with tqdm(total=n_views, disable=not cfg.progress, desc="features", unit="view") as bar:
        pool = prepare_scene(frames, cfg, extractor, progress=bar)
    t1 = time.perf_counter()
    net, log = train_classifier(pool, cfg, init_state)
    t2 = time.perf_counter()
    timings = dict(pool.timings)
    timings["prepare_s"] = t1 - t0
    timings["train_s"] = t2 - t1
    timings["total_s"] = t2 - t0
    return SceneModel(
        extractor_name=pool.extractor_name,
        extractor_digest=pool.extractor_digest,
        classifier_config=net.cfg,
        classifier_state={k: v.detach().clone() for k, v in net.state_dict().items()},
        tree_bytes=_tree_bytes(pool.tree),
        leaf_id_table=pool.leaf_id_table,
        leaf_candidates=np.asarray(pool.tree.leaf_candidates, dtype=np.float64),
        leaf_centers=np.asarray(pool.tree.leaf_centers, dtype=np.float64),
        bank=pool.bank,
        map_config=cfg.to_dict(),
        training_log=log,
        info={
            "n_frames": len(frames),
            "frame_names": [f.name for f in frames],
            "image_size": list(frames[0].size),
            "n_points": pool.n_points,
            "n_train_views": len(pool.feats_VCHW),
            "steps_run": len(log["step"]),
            "holdout_leaf_accuracy": (log["best_eval_acc"] or [float("nan")])[0],
            "timings": timings,
        },
    )


def _tree_bytes(tree) -> bytes:
    """The PartitionTree's own file format as bytes (through a temp file, removed after)."""
    import tempfile

    fd, tmp = tempfile.mkstemp(suffix=".tree")
    os.close(fd)
    try:
        tree.save(tmp)
        return Path(tmp).read_bytes()
    finally:
        os.unlink(tmp)


# ---------------------------------------------------------------------------------------------
# Reptile
# ---------------------------------------------------------------------------------------------


def reptile(
    scenes: Sequence[Sequence] | Sequence[ScenePool],
    config: MapConfig | None = None,
    *,
    outer_steps: int = 300,
    inner_steps: int = 2,
    inner_lr: float = 0.05,
    epsilon: float = 5e-4,
    out_path: str | os.PathLike | None = None,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """Reptile meta-learning of a classifier initialisation over several scenes.

    Each outer step draws one scene, runs ``inner_steps`` SGD steps from θ on its batches to
    get θ̃, and moves θ along θ̃ − θ. The move is an Adam step of learning rate ``epsilon`` on
    the direction −(θ̃ − θ) (the common Reptile implementation): plain interpolation
    θ += ε(θ̃ − θ) with ε = 5e-4 would move θ by 1e-3 of two SGD steps per outer step,
    which needs orders of magnitude more outer steps than minutes on 2 cores allow.

    ``scenes``: frame lists (prepared here with ``config``) or prepared :class:`ScenePool`.
    All scenes must share the branching (the classifier's shape). Returns the state dict and,
    with ``out_path``, writes it as an initialisation file for ``MapConfig.init_path``.
    """
    cfg = (config or MapConfig()).validate()
    _set_threads(cfg.num_threads)
    if len(scenes) == 0:
        raise InputError("scenes: reptile needs at least one scene")
    pools = [s if isinstance(s, ScenePool) else prepare_scene(s, cfg) for s in scenes]
    shapes = {tuple(p.leaf_id_table.shape) for p in pools}
    if len(shapes) != 1:
        raise InputError(f"scenes: all scenes need one branching, got {sorted(shapes)}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    ccfg = cfg.classifier_config(pools[0].in_channels, pools[0].leaf_id_table.shape)
    meta = HierarchicalClassifier(ccfg).train()
    fast = HierarchicalClassifier(ccfg).train()
    outer = torch.optim.Adam(meta.parameters(), lr=epsilon)
    for _ in range(outer_steps):
        pool = pools[int(rng.integers(len(pools)))]
        fast.load_state_dict(meta.state_dict())
        inner = torch.optim.SGD(fast.parameters(), lr=inner_lr)
        for _ in range(inner_steps):
            x, y = _sample_batch(pool, rng, cfg.batch_size, cfg.crop)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                logits = fast(x, y)
            loss = masked_hierarchical_loss(logits, y, cfg.label_smoothing)
            inner.zero_grad(set_to_none=True)
            loss.backward()
            inner.step()
        outer.zero_grad(set_to_none=True)
        for p_meta, p_fast in zip(meta.parameters(), fast.parameters(), strict=True):
            p_meta.grad = (p_meta.detach() - p_fast.detach()).clone()
        outer.step()
    state = {k: v.detach().clone() for k, v in meta.state_dict().items()}
    if out_path is not None:
        save_init(
            state,
            out_path,
            {
                "outer_steps": outer_steps,
                "inner_steps": inner_steps,
                "inner_lr": inner_lr,
                "epsilon": epsilon,
                "n_scenes": len(pools),
                "map_config": cfg.to_dict(),
            },
        )
    return state


__all__ = [
    "MapConfig",
    "ScenePool",
    "map_scene",
    "prepare_scene",
    "reptile",
    "save_init",
    "train_classifier",
]
