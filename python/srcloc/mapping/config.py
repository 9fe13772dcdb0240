"""`MapConfig`: the options of mapping, validated, and saved inside the model file."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

from srcloc.errors import InputError
from srcloc.models.classifier import ClassifierConfig, native_bf16
from srcloc.models.extractors import DEFAULT_EXTRACTOR


@dataclass
class MapConfig:
    """Options of :func:`srcloc.mapping.map_scene` (saved inside the model file).

    Training runs ``steps`` Adam steps of ``batch_size`` random ``crop`` (rows, cols, in grid
    cells) windows of the cached feature maps; ``aug_views`` augmented copies of every mapping
    frame (scale in ``scale_range``, in-plane rotation within ±``rotation_deg`` degrees,
    brightness within ±``brightness`` grey levels) join the originals, and so do
    ``novel_views`` views per frame from virtual cameras moved within ±``novel_shift_m``
    metres and turned within ±``novel_yaw_deg`` degrees, splatted from the
    ``novel_sources`` nearest frames' depth (:mod:`srcloc.mapping.novel_views`). ``holdout_frames``
    frames are fused into the map but never trained on; their leaf accuracy, every
    ``eval_every`` steps, picks the returned weights and stops training after ``patience``
    evaluations without progress or once it reaches ``target_accuracy``.
    ``bf16``: train under bf16 autocast from a bf16 feature cache; None (the default): where
    :func:`srcloc.models.classifier.native_bf16` says the CPU runs bf16 natively
    (:attr:`use_bf16`; the model file records the answer).
    ``docs/measurements.md`` ("Mapping") has the measurements behind ``steps`` and ``bf16``.
    """

    # features
    extractor: str = DEFAULT_EXTRACTOR
    extractor_weights: str | None = None
    # map geometry
    voxel_m: float = 0.02
    branching: tuple[int, ...] = (64, 64)
    leaf_centers: int = 10
    # classifier shape: ClassifierConfig's fields and defaults, but for coarse_stride and
    # deep_stride (1 there, what model files written before them mean)
    width: int = ClassifierConfig.width
    mlp_width: int = ClassifierConfig.mlp_width
    kernel_size: int = ClassifierConfig.kernel_size
    dilations: tuple[int, ...] = ClassifierConfig.dilations
    coarse_stride: int = 4
    deep_stride: int = 2
    # training
    steps: int = 1200
    batch_size: int = 4
    crop: tuple[int, int] = (40, 56)
    lr: float = 1e-3
    label_smoothing: float = 0.1
    ema_decay: float = 0.98
    bf16: bool | None = None
    aug_views: int = 2
    scale_range: tuple[float, float] = (0.7, 1.5)
    rotation_deg: float = 30.0
    brightness: float = 20.0
    novel_views: int = 4
    novel_shift_m: float = 0.5
    novel_yaw_deg: float = 30.0
    novel_sources: int = 3
    holdout_frames: int = 1
    eval_every: int = 100
    patience: int = 4
    target_accuracy: float | None = None
    # None keeps results bit-exact for a seed; with a budget (seconds of training) the
    # result depends on the host's speed.
    time_budget_s: float | None = None
    init_path: str | None = None
    seed: int = 0
    num_threads: int | None = None
    progress: bool = True

    def validate(self, n_frames: int | None = None) -> MapConfig:
        """Return self, or raise :class:`InputError` naming the first bad field.

        ``n_frames``: the number of mapping frames, checked against ``holdout_frames``.
        """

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
        need(self.rotation_deg >= 0, "rotation_deg", "must be >= 0")
        need(self.brightness >= 0, "brightness", "must be >= 0")
        need(self.novel_views >= 0, "novel_views", "must be >= 0")
        need(self.novel_shift_m >= 0, "novel_shift_m", "must be >= 0")
        need(0 <= self.novel_yaw_deg <= 90, "novel_yaw_deg", "must be in [0, 90]")
        need(self.novel_sources >= 1, "novel_sources", "must be >= 1")
        need(self.holdout_frames >= 0, "holdout_frames", "must be >= 0")
        need(self.eval_every >= 1, "eval_every", "must be >= 1")
        need(self.patience >= 1, "patience", "must be >= 1")
        need(self.bf16 is None or isinstance(self.bf16, bool), "bf16", "True, False or None")
        need(self.num_threads is None or self.num_threads >= 1, "num_threads", "must be >= 1")
        if n_frames is not None and n_frames - self.holdout_frames < 1:
            raise InputError(
                f"frames: {n_frames} frame(s) leave none to train on with "
                f"holdout_frames={self.holdout_frames}"
            )
        ClassifierConfig(branching=tuple(self.branching), **self._classifier_kwargs()).validate()
        return self

    @property
    def use_bf16(self) -> bool:
        """Whether mapping runs in bf16: ``bf16``, or :func:`native_bf16` when it is None."""
        return native_bf16() if self.bf16 is None else self.bf16

    def _classifier_kwargs(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "mlp_width": self.mlp_width,
            "kernel_size": self.kernel_size,
            "dilations": tuple(self.dilations),
            "coarse_stride": self.coarse_stride,
            "deep_stride": self.deep_stride,
        }

    def classifier_config(self, in_channels: int, branching: Sequence[int]) -> ClassifierConfig:
        """The classifier of this config over ``in_channels`` features and a tree's branching."""
        return ClassifierConfig(
            in_channels=in_channels,
            branching=tuple(int(b) for b in branching),
            **self._classifier_kwargs(),
        ).validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples as lists), as the model file stores them."""
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MapConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InputError`."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InputError(f"MapConfig: unknown option(s) {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


__all__ = ["MapConfig"]
