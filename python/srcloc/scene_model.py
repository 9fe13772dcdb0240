"""`SceneModel`: everything localization needs about one mapped scene, in one file.

The file is a ``torch.save`` archive of plain containers, tensors and bytes only, so it loads
with ``weights_only=True`` (no code runs on load). It holds the extractor's name and weights
digest (the classifier is only meaningful on the features it was trained on), the classifier
config and state dict, the partition tree (its own serialised file, bytes) with the leaf id
table, leaf candidates and centres as arrays, the mapping config, the per-step training log,
the format version and the srcloc version that wrote it. Since format 2 it also holds the
descriptor bank of the mapping frames (:mod:`srcloc.matching`); format-1 files load without
one and localize without the matching refinement.

Format 3 makes the file small (issue #17): the classifier's weights are stored as float16,
the bank's descriptors as int8 codes in the scene's 64 principal directions
(:class:`srcloc.matching.DescriptorBank`), and the leaf candidates and
centres are not stored twice (they are read back from the tree). A model holds its weights
at float16 precision in memory too (:func:`stored_precision`), so a mapped model and the
file it writes localize alike.

Format 4 (issue #33, models that grow: :func:`srcloc.mapping.update_scene`) adds the bank's
cell positions (``bank["cells"]``, ``bank["grid_hw"]``), from which an update rehearses the
mapping views, and ``leaf_candidates`` where they are no longer the tree's (an update adds
candidates to the leaves that its new points reach beyond); format-3 files still load.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from srcloc.errors import InputError, ModelFileError
from srcloc.fileio import atomic_write
from srcloc.matching import DescriptorBank
from srcloc.models.classifier import ClassifierConfig, HierarchicalClassifier

FORMAT_VERSION = 4
MAGIC = "srcloc-scene-model"


def stored_precision(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``state`` with every floating tensor rounded to float16 and back to float32: the
    values a format-3 file stores (integer tensors are kept as they are)."""
    return {
        k: (v.detach().half().float() if v.is_floating_point() else v.detach()).contiguous()
        for k, v in state.items()
    }


def _srcloc_version() -> str:
    import srcloc

    return srcloc.__version__


@dataclass
class SceneModel:
    """A mapped scene: classifier + partition tree + the extractor they were trained on.

    ``leaf_id_table`` has the tree's branching as shape (−1 for absent children);
    ``leaf_candidates`` is ``(n_leaves, q, 3)`` world points, NaN-padded.
    """

    extractor_name: str
    extractor_digest: str
    classifier_config: ClassifierConfig
    classifier_state: dict[str, torch.Tensor]
    tree_bytes: bytes
    leaf_id_table: np.ndarray
    leaf_candidates: np.ndarray
    leaf_centers: np.ndarray
    map_config: dict[str, Any] = field(default_factory=dict)
    training_log: dict[str, list] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    bank: DescriptorBank | None = None
    srcloc_version: str = field(default_factory=_srcloc_version)
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        # What the file will hold, so that this model and the one loaded from its file
        # localize alike.
        self.classifier_state = stored_precision(self.classifier_state)

    # -- derived objects -------------------------------------------------------------------

    def classifier(self) -> HierarchicalClassifier:
        """A fresh classifier in eval mode with the trained weights, channels-last as it
        trained: oneDNN's fast float32 layout (docs/measurements.md, "Localization")."""
        net = HierarchicalClassifier(self.classifier_config)
        net.load_state_dict(self.classifier_state, strict=True)
        return net.to(memory_format=torch.channels_last).eval()

    def tree(self):
        """The :class:`srcloc.partition.PartitionTree` (deserialised from ``tree_bytes``)."""
        from srcloc.partition import PartitionTree

        return PartitionTree.from_bytes(self.tree_bytes)

    def extractor(self, weights_path: str | Path | None = None):
        """Build the extractor this model was trained on; refuse weights with another digest."""
        from srcloc.models.extractors import get_extractor

        ex = get_extractor(self.extractor_name, weights_path)
        if ex.weights_digest != self.extractor_digest:
            raise ModelFileError(
                f"extractor {self.extractor_name!r}: weights {ex.weights_path} (sha256 "
                f"{ex.weights_digest[:12]}…) differ from those the model was trained on "
                f"({self.extractor_digest[:12]}…)"
            )
        return ex

    # -- file I/O ----------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The file's contents, always in the current format, by this srcloc (a model loaded
        from an older file keeps the version it was read from in its fields)."""
        return {
            "magic": MAGIC,
            "format_version": FORMAT_VERSION,
            "srcloc_version": _srcloc_version(),
            "extractor_name": self.extractor_name,
            "extractor_digest": self.extractor_digest,
            "classifier_config": self.classifier_config.to_dict(),
            "classifier_state": {
                k: v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu()
                for k, v in self.classifier_state.items()
            },
            "tree_bytes": bytes(self.tree_bytes),
            "leaf_id_table": torch.from_numpy(np.ascontiguousarray(self.leaf_id_table, np.int64)),
            "map_config": dict(self.map_config),
            "training_log": {k: list(v) for k, v in self.training_log.items()},
            "info": dict(self.info),
            "bank": None if self.bank is None else self.bank.to_dict(),
            "leaf_candidates": self._grown_candidates(),
        }

    def _grown_candidates(self) -> torch.Tensor | None:
        """The leaf candidates as float32 where they differ from the tree's (an update grew
        them), else None: the file then reads them from the tree."""
        tree_candidates = self.tree().leaf_candidates
        if tree_candidates.shape == self.leaf_candidates.shape and np.array_equal(
            tree_candidates, self.leaf_candidates, equal_nan=True
        ):
            return None
        return torch.from_numpy(np.ascontiguousarray(self.leaf_candidates, np.float32))

    def save(self, path: str | os.PathLike) -> None:
        """Write the model to ``path`` atomically (temp file beside it, then rename)."""
        buf = io.BytesIO()
        torch.save(self.to_dict(), buf)
        with atomic_write(path, "wb") as f:
            f.write(buf.getbuffer())

    @classmethod
    def load(cls, path: str | os.PathLike) -> SceneModel:
        """Read a model file; :class:`srcloc.ModelFileError` saying why if it cannot."""
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"{path}: no such model file")
        if not zipfile.is_zipfile(path):
            raise ModelFileError(
                f"{path}: not a srcloc model file (not a torch archive; truncated?)"
            )
        try:
            # torch.load does not check the archive's CRCs: damaged tensor bytes would load.
            with zipfile.ZipFile(path) as zf:
                bad = zf.testzip()
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ModelFileError(f"{path}: corrupt or truncated model file ({exc})") from exc
        if bad is not None:
            raise ModelFileError(f"{path}: corrupt model file (checksum mismatch in {bad})")
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for damaged archives
            raise ModelFileError(f"{path}: corrupt or truncated model file ({exc})") from exc
        return cls.from_dict(d, str(path))

    @classmethod
    def from_dict(cls, d: Any, where: str = "model") -> SceneModel:
        if not isinstance(d, dict) or d.get("magic") != MAGIC:
            raise ModelFileError(f"{where}: not a srcloc scene model (magic mismatch)")
        version = d.get("format_version")
        if not isinstance(version, int):
            raise ModelFileError(f"{where}: missing format version")
        if version > FORMAT_VERSION:
            raise ModelFileError(
                f"{where}: format version {version} is newer than this srcloc reads "
                f"({FORMAT_VERSION}); written by srcloc {d.get('srcloc_version')}, upgrade srcloc"
            )
        if version < 1:
            raise ModelFileError(f"{where}: invalid format version {version}")
        try:
            cfg = ClassifierConfig.from_dict(d["classifier_config"])
            tree_bytes = bytes(d["tree_bytes"])
            if version >= 3:
                from srcloc.partition import PartitionTree

                try:
                    tree = PartitionTree.from_bytes(tree_bytes)
                except ModelFileError as exc:
                    raise ModelFileError(f"{where}: partition tree: {exc}") from exc
                candidates, centres = tree.leaf_candidates, tree.leaf_centers
                if version >= 4 and d.get("leaf_candidates") is not None:
                    candidates = d["leaf_candidates"].numpy()
            else:
                candidates, centres = d["leaf_candidates"].numpy(), d["leaf_centers"].numpy()
            model = cls(
                extractor_name=str(d["extractor_name"]),
                extractor_digest=str(d["extractor_digest"]),
                classifier_config=cfg,
                classifier_state={
                    k: v.float() if v.is_floating_point() else v
                    for k, v in d["classifier_state"].items()
                },
                tree_bytes=tree_bytes,
                leaf_id_table=d["leaf_id_table"].numpy(),
                leaf_candidates=np.asarray(candidates, dtype=np.float64),
                leaf_centers=np.asarray(centres, dtype=np.float64),
                map_config=dict(d["map_config"]),
                training_log=dict(d["training_log"]),
                info=dict(d.get("info", {})),
                bank=DescriptorBank.from_dict(d["bank"]) if d.get("bank") is not None else None,
                srcloc_version=str(d["srcloc_version"]),
                format_version=version,
            )
        except (KeyError, TypeError, AttributeError, InputError) as exc:
            raise ModelFileError(f"{where}: incomplete or inconsistent model file ({exc})") from exc
        model._check(where)
        return model

    def _check(self, where: str) -> None:
        branching = tuple(self.classifier_config.branching)
        if tuple(self.leaf_id_table.shape) != branching:
            raise ModelFileError(
                f"{where}: leaf_id_table shape {self.leaf_id_table.shape} does not match the "
                f"classifier branching {branching}"
            )
        n_leaves = int(self.leaf_id_table.max()) + 1
        if self.leaf_candidates.ndim != 3 or self.leaf_candidates.shape[0] != n_leaves:
            raise ModelFileError(
                f"{where}: leaf_candidates shape {self.leaf_candidates.shape} does not match "
                f"{n_leaves} leaves"
            )
        if self.bank is not None:
            self.bank.check(n_leaves, self.classifier_config.in_channels, where)
        try:
            HierarchicalClassifier(self.classifier_config).load_state_dict(
                self.classifier_state, strict=True
            )
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise ModelFileError(
                f"{where}: classifier weights do not fit its config ({first})"
            ) from exc

    @property
    def n_leaves(self) -> int:
        return int(self.leaf_candidates.shape[0])

    # -- localization --------------------------------------------------------------------------

    def localizer(self):
        """The :class:`srcloc.localize.Localizer` of this model: its extractor and classifier,
        built on the first call and kept for the next ones (also by :class:`srcloc.SceneSet`)."""
        from srcloc.localize import Localizer

        localizer = self.__dict__.get("_localizer")
        if localizer is None:
            localizer = self.__dict__["_localizer"] = Localizer(self)
        return localizer

    def localize(self, image_HW3: np.ndarray, K_33: np.ndarray, config=None):
        """Pose of one query image: a :class:`srcloc.localize.Localization`."""
        return self.localizer().localize(image_HW3, K_33, config)

    def track(self, frames, config=None):
        """Poses of a video's frames, each from the previous ones' where it can be: a
        generator of :class:`srcloc.localize.Localization` (:meth:`Localizer.track`)."""
        return self.localizer().track(frames, config)

    def localize_many(self, images, K_33: np.ndarray, config=None) -> list:
        """:meth:`localize` for each image of a sequence (one K for all)."""
        return [self.localize(image, K_33, config) for image in images]


__all__ = ["FORMAT_VERSION", "SceneModel", "stored_precision"]
