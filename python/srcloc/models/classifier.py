"""The hierarchical scene-region classifier (SRC, §3.2 of the paper; docs/design.md §1 step 4).

One network per tree level. Level 1: two dilated k×k convolutions and a 1×1 MLP → ``m_1``
logits, optionally on a coarser grid (``ClassifierConfig.coarse_stride``). Level ``l ≥ 2``:
the same body, with every hidden layer modulated by FiLM (``F·γ + β``) whose ``γ, β`` a
hyper-network computes from the one-hot labels of the levels above; its k×k convolutions
optionally on a coarser grid (``ClassifierConfig.deep_stride``). The hyper-network is
linear in the concatenated one-hots, i.e. a sum of one embedding per ancestor level, which
is what a linear layer on the one-hot computes without the dense ``(B, Σm, H, W)`` input.
GroupNorm(1, C) + ReLU follow every layer but the last.

Training feeds the ground-truth parents (teacher forcing, all levels in parallel);
:meth:`HierarchicalClassifier.predict` decodes level by level with the predicted parents.
"""

from __future__ import annotations

import functools
import platform
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from srcloc.errors import InputError


@dataclass(frozen=True)
class ClassifierConfig:
    """Shape of the classifier. ``branching`` comes from the partition tree.

    The defaults are a configuration for 2 CPU cores: 3×3 convolutions 128 wide, dilation 4
    at level 1 and 2 below — the paper's 5×5 convs 256→512 wide (≈70 GFLOP per map) train
    far too slowly there. ``MapConfig`` sets ``coarse_stride`` and ``deep_stride`` (default
    here 1, what model files written before them mean).
    """

    in_channels: int = 128
    branching: tuple[int, ...] = (64, 64)
    width: int = 128
    mlp_width: int = 128
    kernel_size: int = 3
    dilations: tuple[int, ...] = (4, 2)
    n_convs: int = 2
    # Level 1's convolutions run on the features average-pooled by this many cells (its
    # dilation divided by it, at least 1: about the same context), its logits resized back:
    # 1/stride² of its FLOPs. 1 = every level at the full grid (what model files without it
    # mean).
    coarse_stride: int = 1
    # Levels >= 2 run their k×k convolutions on the features average-pooled by this many
    # cells (dilation divided by it, at least 1), FiLM-modulated by the pooled parent
    # embeddings; their output is resized back and added to a 1×1 projection of the
    # full-grid features, so the 1×1 layers still see each cell: the leaves change at every
    # region border, level 1's labels rarely. 1 = full grid, no projection (model files
    # without it).
    deep_stride: int = 1

    def validate(self) -> ClassifierConfig:
        if self.in_channels < 1:
            raise InputError(f"in_channels: must be >= 1, got {self.in_channels}")
        if not self.branching or any(int(b) < 2 for b in self.branching):
            raise InputError(f"branching: every level needs >= 2 children, got {self.branching}")
        if self.width < 1 or self.mlp_width < 1 or self.n_convs < 1:
            raise InputError("width, mlp_width and n_convs must be >= 1")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise InputError(f"kernel_size: must be odd and >= 1, got {self.kernel_size}")
        if len(self.dilations) not in (1, 2, len(self.branching)) or min(self.dilations) < 1:
            raise InputError(
                f"dilations: give 1, 2 (level 1, deeper levels) or n_levels values >= 1, "
                f"got {self.dilations}"
            )
        if self.coarse_stride < 1:
            raise InputError(f"coarse_stride: must be >= 1, got {self.coarse_stride}")
        if self.deep_stride < 1:
            raise InputError(f"deep_stride: must be >= 1, got {self.deep_stride}")
        return self

    def dilation_of(self, level: int) -> int:
        if len(self.dilations) == len(self.branching):
            return self.dilations[level]
        return self.dilations[min(level, len(self.dilations) - 1)]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["branching"] = list(self.branching)
        d["dilations"] = list(self.dilations)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ClassifierConfig:
        d = dict(d)
        d["branching"] = tuple(int(b) for b in d["branching"])
        d["dilations"] = tuple(int(b) for b in d["dilations"])
        return cls(**d).validate()


class LevelNet(nn.Module):
    """One level: ``n_convs`` dilated k×k convs, a hidden 1×1 layer, 1×1 logits; FiLM optional."""

    def __init__(self, cfg: ClassifierConfig, level: int) -> None:
        super().__init__()
        # Level 1 runs whole on the coarse grid; deeper levels only their k×k convolutions.
        self.stride = cfg.coarse_stride if level == 0 else 1
        self.conv_stride = cfg.deep_stride if level > 0 else 1
        # The grid the k×k convolutions see (one of the two strides is 1).
        self.pooled_by = self.stride * self.conv_stride
        # The same context on the coarse grid, as near as a whole dilation gets.
        k, d = cfg.kernel_size, max(1, round(cfg.dilation_of(level) / self.pooled_by))
        widths = [cfg.in_channels] + [cfg.width] * cfg.n_convs
        self.convs = nn.ModuleList(
            nn.Conv2d(cin, cout, k, padding=d * (k - 1) // 2, dilation=d)
            for cin, cout in zip(widths[:-1], widths[1:], strict=True)
        )
        self.hidden = nn.Conv2d(cfg.width, cfg.mlp_width, 1)
        self.skip = (
            nn.Conv2d(cfg.in_channels, cfg.width, 1, bias=False) if self.conv_stride > 1 else None
        )
        self.out = nn.Conv2d(cfg.mlp_width, cfg.branching[level], 1)
        hidden_widths = [cfg.width] * cfg.n_convs + [cfg.mlp_width]
        self.norms = nn.ModuleList(nn.GroupNorm(1, c) for c in hidden_widths)
        self.film_widths = hidden_widths
        if level > 0:
            n_film = 2 * sum(hidden_widths)
            # One embedding per ancestor level; summed, they are a linear map of the
            # concatenated parent one-hots.
            self.hyper = nn.ModuleList(nn.Embedding(m, n_film) for m in cfg.branching[:level])
            for emb in self.hyper:
                nn.init.normal_(emb.weight, std=0.02)
        else:
            self.hyper = None

    def _film(self, parents_BLHW: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each hidden layer's ``(γ, β)``, ``(B, w, H, W)`` on the grid the layer runs on."""
        labels = [parents_BLHW[:, i].clamp(min=0) for i in range(len(self.hyper))]
        shares = None
        if self.conv_stride > 1:
            # Each block's share of every parent, (B, H/s, W/s, m): FiLM is linear in the
            # one-hot parents, so the block's mean γ, β are these shares times the
            # embeddings: one small matrix product instead of an embedding per cell, pooled.
            shares = [
                _pool(
                    F.one_hot(y, emb.num_embeddings).permute(0, 3, 1, 2).to(emb.weight.dtype),
                    self.conv_stride,
                ).permute(0, 2, 3, 1)
                for y, emb in zip(labels, self.hyper, strict=True)
            ]

        def summed(start: int, stop: int, pooled: bool) -> torch.Tensor:
            # Columns start:stop of the summed embeddings, (B, stop - start, H, W). Slicing
            # the (m, 2 Σw) weights, not the (B, H, W, 2 Σw) output, keeps the backward
            # from zero-filling an output-sized gradient per slice.
            parts = [
                share @ emb.weight[:, start:stop]
                if pooled
                else F.embedding(y, emb.weight[:, start:stop])
                for y, share, emb in zip(labels, shares or labels, self.hyper, strict=True)
            ]
            return sum(parts[1:], parts[0]).permute(0, 3, 1, 2)

        out, start = [], 0
        for i, w in enumerate(self.film_widths):
            pooled = shares is not None and i < len(self.convs)
            # gamma = 1 + delta: at initialisation FiLM is the identity.
            out.append(
                (1.0 + summed(start, start + w, pooled), summed(start + w, start + 2 * w, pooled))
            )
            start += 2 * w
        return out

    def forward(self, feats: torch.Tensor, parents_BLHW: torch.Tensor | None) -> torch.Tensor:
        film = self._film(parents_BLHW) if self.hyper is not None else None
        x = _pool(feats, self.pooled_by) if self.pooled_by > 1 else feats
        for i, conv in enumerate(self.convs):
            x = self._norm_film_relu(i, conv(x), film)
        if self.skip is not None:
            x = _resize(x, feats.shape[-2:]) + self.skip(feats)
        x = self._norm_film_relu(len(self.convs), self.hidden(x), film)
        logits = self.out(x)
        if self.stride > 1:
            logits = _resize(logits, feats.shape[-2:])
        return logits

    def _norm_film_relu(
        self, i: int, x: torch.Tensor, film: list[tuple[torch.Tensor, torch.Tensor]] | None
    ) -> torch.Tensor:
        """Layer ``i``'s norm, FiLM and ReLU."""
        x = self.norms[i](x)
        if film is not None:
            gamma, beta = film[i]
            x = x * gamma.to(x.dtype) + beta.to(x.dtype)
        return F.relu(x)


def _pool(x: torch.Tensor, stride: int) -> torch.Tensor:
    """Means over ``stride`` × ``stride`` cells; a partial block at the border is the mean
    of the cells it has."""
    return F.avg_pool2d(x, stride, ceil_mode=True, count_include_pad=False)


def _resize(x: torch.Tensor, size: torch.Size) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


@functools.cache
def native_bf16() -> bool:
    """True when the CPU has bf16 instructions: AVX512_BF16 or AMX on x86, BF16 on Arm.

    Only then do oneDNN's bf16 kernels beat float32. oneDNN *runs* bf16 on any AVX-512 CPU
    (torch's ``_is_mkldnn_bf16_supported()`` is True there), but by emulation, slower than
    float32 (docs/measurements.md, "Mapping"). ``MapConfig.bf16`` and ``LocalizeConfig.bf16``
    default to this answer.
    """
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64", "i386", "i686"):
        cpu = getattr(torch, "cpu", None)
        checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
        return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)
    if machine in ("aarch64", "arm64"):
        return "bf16" in _arm_cpu_features() and onednn_runs_bf16()
    return False


def cpuinfo_field(key: str) -> str | None:
    """The value of the first ``key`` line of Linux's /proc/cpuinfo (the key matched without
    case), or None where there is no such line or no such file."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                name, sep, value = line.partition(":")
                if sep and name.strip().lower() == key.lower():
                    return value.strip()
    except OSError:
        pass
    return None


def _arm_cpu_features() -> set[str]:
    """The Linux ``Features`` flags of an Arm CPU (empty where /proc/cpuinfo has none)."""
    return set((cpuinfo_field("Features") or "").split())


def onednn_runs_bf16() -> bool:
    """Whether this torch build's oneDNN runs bf16 at all (by emulation or not)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


class HierarchicalClassifier(nn.Module):
    """Per-pixel hierarchical classification of 1/8-grid descriptor maps."""

    def __init__(self, cfg: ClassifierConfig) -> None:
        super().__init__()
        self.cfg = cfg.validate()
        self.levels = nn.ModuleList(LevelNet(cfg, lv) for lv in range(len(cfg.branching)))

    @property
    def n_levels(self) -> int:
        return len(self.cfg.branching)

    def forward(self, feats_BCHW: torch.Tensor, paths_BLHW: torch.Tensor) -> list[torch.Tensor]:
        """Teacher-forced logits: level ``l`` is fed the ground-truth labels of levels ``< l``.

        ``paths_BLHW``: child index per level (``-1`` = unlabelled, any value is fine where the
        loss is masked). Returns one ``(B, m_l, H, W)`` logit map per level.
        """
        self._check(feats_BCHW)
        if paths_BLHW.shape[1] < self.n_levels - 1:
            raise InputError(
                f"paths: need >= {self.n_levels - 1} parent levels, got shape "
                f"{tuple(paths_BLHW.shape)}"
            )
        return [
            net(feats_BCHW, paths_BLHW[:, :lv] if lv else None)
            for lv, net in enumerate(self.levels)
        ]

    def fast_copy(self, bf16: bool = True) -> HierarchicalClassifier:
        """A copy in eval mode for CPU inference: channels-last (oneDNN's fast convolution
        layout, which also makes the FiLM products contiguous) and, with ``bf16``, bf16
        weights (the precision :func:`native_bf16` CPUs train in). The bf16 gain needs such
        a CPU; elsewhere bf16 is emulated and slower than float32.
        :meth:`predict` feeds the copy its own dtype and layout."""
        import copy

        net = copy.deepcopy(self).eval().to(memory_format=torch.channels_last)
        return net.to(torch.bfloat16) if bf16 else net

    def _check(self, feats_BCHW: torch.Tensor) -> None:
        if feats_BCHW.ndim != 4 or feats_BCHW.shape[1] != self.cfg.in_channels:
            raise InputError(
                f"features: expected (B, {self.cfg.in_channels}, H, W), got "
                f"{tuple(feats_BCHW.shape)}"
            )

    @torch.inference_mode()
    def predict(
        self, feats_BCHW: torch.Tensor, leaf_id_table: np.ndarray | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Decode level by level, each child net fed the predicted parents.

        Children absent from the tree (``leaf_id_table`` −1 below them) are never predicted.
        Returns ``(leaf_BHW int64, prob_BHW float32, path_BLHW int64)``; ``prob`` is the
        product of the per-level softmax probabilities along the decoded path.
        """
        self._check(feats_BCHW)
        weight = self.levels[0].convs[0].weight
        layout = (
            torch.channels_last
            if weight.is_contiguous(memory_format=torch.channels_last)
            else torch.contiguous_format
        )
        feats_BCHW = feats_BCHW.to(dtype=weight.dtype, memory_format=layout)
        table = torch.as_tensor(np.asarray(leaf_id_table), dtype=torch.int64)
        if tuple(table.shape) != tuple(self.cfg.branching):
            raise InputError(
                f"leaf_id_table: shape {tuple(table.shape)} does not match the classifier's "
                f"branching {self.cfg.branching}"
            )
        exists = table >= 0
        b, _, h, w = feats_BCHW.shape
        path = torch.zeros((b, self.n_levels, h, w), dtype=torch.int64)
        prob = torch.ones((b, h, w), dtype=torch.float32)
        for lv, net in enumerate(self.levels):
            logits = net(feats_BCHW, path[:, :lv] if lv else None).float()
            # Which children exist under each pixel's decoded parent prefix.
            node_exists = exists.flatten(lv + 1).any(-1) if lv + 1 < self.n_levels else exists
            valid = node_exists[tuple(path[:, i] for i in range(lv))]  # (B, H, W, m) or (m,)
            if lv == 0:
                valid = valid.view(1, -1, 1, 1)
            else:
                valid = valid.permute(0, 3, 1, 2)
            logits = logits.masked_fill(~valid, float("-inf"))
            p, c = logits.softmax(1).max(1)
            path[:, lv] = c
            prob *= p
        leaf = table[tuple(path[:, i] for i in range(self.n_levels))]
        return leaf, prob, path


def masked_hierarchical_loss(
    logits: list[torch.Tensor], paths_BLHW: torch.Tensor, label_smoothing: float = 0.1
) -> torch.Tensor:
    """Sum over levels of the mean cross-entropy over labelled pixels (label ``-1`` ignored)."""
    total = logits[0].new_zeros((), dtype=torch.float32)
    for lv, lg in enumerate(logits):
        target = paths_BLHW[:, lv]
        if (target >= 0).any():
            total = total + F.cross_entropy(
                lg.float(), target, ignore_index=-1, label_smoothing=label_smoothing
            )
    return total


def leaf_accuracy(path_pred_BLHW: torch.Tensor, path_true_BLHW: torch.Tensor) -> float:
    """Fraction of labelled pixels whose whole decoded path (i.e. leaf) is right."""
    mask = (path_true_BLHW >= 0).all(1)
    if not mask.any():
        return float("nan")
    right = (path_pred_BLHW == path_true_BLHW).all(1) & mask
    return float(right.sum()) / float(mask.sum())


__all__ = [
    "ClassifierConfig",
    "HierarchicalClassifier",
    "LevelNet",
    "leaf_accuracy",
    "masked_hierarchical_loss",
]
