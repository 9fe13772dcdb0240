"""Export a scene model for the native query path (``crates/srcloc_native``, the C ABI).

``srcloc export scene.srcloc -o scene.srcnative`` writes a folder that a native app reads
without Python or torch:

- ``extractor.onnx``: the model's extractor, ``image_HW3`` uint8 ``(H, W, 3)`` RGB at the
  working size → ``features_CHW`` float32 ``(C, H/8, W/8)`` and, when the extractor has
  one, its fine map ``fine_HWC`` float32 ``(H/s, W/s, c)`` of unit vectors
  (:meth:`Extractor.extract_levels`);
- ``fine.onnx``, when the extractor has a fine map: its first level alone, ``image_HW3`` →
  ``fine_HWC`` (:meth:`Extractor.extract_fine`), what a tracked video frame runs;
- ``classifier.onnx``: :meth:`HierarchicalClassifier.predict`'s level-by-level decoding,
  ``features_CHW`` → ``leaf_N`` int64 (−1: no leaf) and ``prob_N`` float32 per grid pixel,
  row-major — the classifier in float32, i.e. ``LocalizeConfig(bf16=False)``;
- the arrays localization reads, raw little-endian, their dtype and shape in the manifest:
  ``leaf_id_table``, ``leaf_candidates`` ``(n_leaves, q, 3)`` float64 world points
  (NaN-padded) and, when the model has a descriptor bank, ``bank_codes`` ``(M, K)`` int8,
  ``bank_basis`` ``(C, K)`` float32, ``bank_points`` ``(M, 3)`` float32 world points and
  ``bank_leaf_starts`` ``(n_leaves + 1,)`` int64 and, when it has them, ``bank_fine``
  ``(M, c)`` int8, the rows' fine descriptors (:class:`srcloc.matching.DescriptorBank`);
- ``manifest.json``: magic, ``format_version``, the srcloc version, the ONNX opset, the
  working ``image_size`` ``[H, W]`` px, the extractor's name and weights digest, the
  confidence calibrations (:mod:`srcloc.confidence`: ``confidence`` of the match
  refinement, ``projected_confidence`` of the projected match, from format 2 on), the fine
  map's ``fine_stride_px`` (from format 3 on; 0: none, and the feature-metric refinement
  skips), and the byte size and SHA-256 of every other file. Format 4 added ``fine.onnx``.

The folder is written beside the target and renamed over it. :func:`read_export` (and the
Rust ``Localizer::open``) fails with one line on a missing, foreign, newer, truncated or
corrupt export.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from srcloc.errors import InputError, ModelFileError
from srcloc.fileio import writable_parent

# 2: the projected match's calibration, `projected_confidence`. 3: the fine map
# (`fine_HWC`, `bank_fine`, `fine_stride_px`) of the feature-metric refinement. 4: `fine.onnx`,
# the fine map alone, for the tracked step.
EXPORT_FORMAT_VERSION = 4
EXPORT_MAGIC = "srcloc-native-export"
MANIFEST = "manifest.json"
# 18: the first opset whose Resize has `antialias` (the extractor's half-size input).
ONNX_OPSET = 18
_DTYPES = {"int8": np.int8, "int64": np.int64, "float32": np.float32, "float64": np.float64}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _graphs(model):
    """The modules exported: (extractor graph, fine-map graph, decoder graph), in eval mode;
    the fine-map graph is :meth:`Extractor.forward_fine`'s map, without the rest."""
    import torch
    from torch import nn

    class ExtractorGraph(nn.Module):
        """``(H, W, 3)`` uint8 → ``(C, H/8, W/8)`` and the fine map (when the extractor has
        one), as :meth:`Extractor.extract_levels`."""

        def __init__(self, extractor) -> None:
            super().__init__()
            self.extractor = extractor

        def forward(self, image_HW3: torch.Tensor):
            x = image_HW3.permute(2, 0, 1)[None].float() / 255.0
            grid, fine = self.extractor.forward_levels(x)
            return grid[0] if fine is None else (grid[0], fine[0])

    class FineGraph(ExtractorGraph):
        """``(H, W, 3)`` uint8 → the fine map alone, as :meth:`Extractor.extract_fine`."""

        def forward(self, image_HW3: torch.Tensor):
            x = image_HW3.permute(2, 0, 1)[None].float() / 255.0
            return self.extractor.forward_fine(x)[0][0]

    class DecoderGraph(nn.Module):
        """:meth:`HierarchicalClassifier.predict` on one map, flattened: ``(C, h, w)`` →
        leaf ``(h·w,)`` int64, prob ``(h·w,)`` float32. The children that exist below each
        decoded prefix are a constant table per level, indexed by the prefix's row-major
        index over the levels above."""

        def __init__(self, classifier, leaf_id_table: np.ndarray) -> None:
            super().__init__()
            self.levels = classifier.levels
            table = torch.as_tensor(np.asarray(leaf_id_table), dtype=torch.int64)
            exists = table >= 0
            n = table.ndim
            self.branching = [int(b) for b in table.shape]
            for lv in range(n):
                node_exists = exists.flatten(lv + 1).any(-1) if lv + 1 < n else exists
                self.register_buffer(f"valid_{lv}", node_exists.reshape(-1, self.branching[lv]))
            self.register_buffer("leaf_of_path", table.flatten())

        def forward(self, features_CHW: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            feats = features_CHW[None]
            _, _, h, w = feats.shape
            prefix = torch.zeros((1, h, w), dtype=torch.int64)
            path: list[torch.Tensor] = []
            prob = torch.ones((1, h, w), dtype=torch.float32)
            for lv, net in enumerate(self.levels):
                logits = net(feats, torch.stack(path, 1) if lv else None).float()
                valid = getattr(self, f"valid_{lv}")[prefix].permute(0, 3, 1, 2)
                logits = logits.masked_fill(~valid, float("-inf"))
                p, c = logits.softmax(1).max(1)
                path.append(c)
                prob = prob * p
                prefix = prefix * self.branching[lv] + c
            return self.leaf_of_path[prefix].flatten(), prob.flatten()

    extractor = model.extractor()
    return (
        ExtractorGraph(extractor).eval(),
        FineGraph(extractor).eval(),
        DecoderGraph(model.classifier(), model.leaf_id_table).eval(),
    )


def _export_onnx(module, example, path: Path, inputs: list[str], outputs: list[str]) -> None:
    import logging

    import torch

    # The exporter reports its progress on stdout and warns about what it skips (operators
    # of packages that are not installed) through its logger and warnings.
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with (
            warnings.catch_warnings(),
            open(os.devnull, "w") as quiet,
            contextlib.redirect_stdout(quiet),
        ):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module,
                (example,),
                input_names=inputs,
                output_names=outputs,
                opset_version=ONNX_OPSET,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
            program.save(str(path), external_data=False)
    finally:
        logger.setLevel(level)


def export_model(model, output: str | os.PathLike) -> dict[str, Any]:
    """Write the export of ``model`` (a :class:`srcloc.SceneModel`) to the folder
    ``output`` (replaced atomically if it exists) and return its manifest."""
    import torch

    import srcloc
    from srcloc.confidence import (
        COEFFICIENTS,
        FEATURES,
        PROJECTED_COEFFICIENTS,
        PROJECTED_FEATURES,
        SPREAD_BLOCKS,
    )

    target = writable_parent(output, "output")
    if target.exists() and not (target.is_dir() and (target / MANIFEST).is_file()):
        if not (target.is_dir() and not any(target.iterdir())):
            raise InputError(f"output: {target} exists and is not a srcloc export folder")
    h, w = (int(v) for v in model.info["image_size"])
    channels = int(model.classifier_config.in_channels)
    extractor, fine_graph, decoder = _graphs(model)
    arrays: dict[str, np.ndarray] = {
        "leaf_id_table": np.asarray(model.leaf_id_table, np.int64),
        "leaf_candidates": np.asarray(model.leaf_candidates, np.float64),
    }
    if model.bank is not None:
        bank = model.bank
        arrays |= {
            "bank_codes": bank.codes_MK.numpy().astype(np.int8),
            "bank_basis": bank.basis_CK.float().numpy(),
            "bank_points": np.asarray(bank.points_M3, np.float32),
            "bank_leaf_starts": np.asarray(bank.leaf_starts, np.int64),
        }
    fine_stride_px = 0
    if model.bank is not None and model.bank.fine_codes_MC is not None:
        arrays["bank_fine"] = model.bank.fine_codes_MC.numpy().astype(np.int8)
        fine_stride_px = int(model.bank.fine_stride_px)
    extractor_outputs = ["features_CHW", "fine_HWC"] if fine_stride_px else ["features_CHW"]
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 is for the temp name only
        _export_onnx(
            extractor,
            torch.zeros((h, w, 3), dtype=torch.uint8),
            tmp / "extractor.onnx",
            ["image_HW3"],
            extractor_outputs,
        )
        if fine_stride_px:
            _export_onnx(
                fine_graph,
                torch.zeros((h, w, 3), dtype=torch.uint8),
                tmp / "fine.onnx",
                ["image_HW3"],
                ["fine_HWC"],
            )
        _export_onnx(
            decoder,
            torch.zeros((channels, h // 8, w // 8)),
            tmp / "classifier.onnx",
            ["features_CHW"],
            ["leaf_N", "prob_N"],
        )
        described = {}
        for name, array in arrays.items():
            data = np.ascontiguousarray(array)
            data.astype(data.dtype.newbyteorder("<"), copy=False).tofile(tmp / f"{name}.bin")
            described[name] = {
                "file": f"{name}.bin",
                "dtype": data.dtype.name,
                "shape": list(data.shape),
            }
        files = sorted(p.name for p in tmp.iterdir())
        manifest = {
            "magic": EXPORT_MAGIC,
            "format_version": EXPORT_FORMAT_VERSION,
            "srcloc_version": srcloc.__version__,
            "onnx_opset": ONNX_OPSET,
            "image_size": [h, w],
            "channels": channels,
            "extractor": {"name": model.extractor_name, "weights_sha256": model.extractor_digest},
            "classifier_precision": "float32",
            "arrays": described,
            "confidence": {
                "features": list(FEATURES),
                "coefficients": dict(COEFFICIENTS),
                "spread_blocks": list(SPREAD_BLOCKS),
            },
            "projected_confidence": {
                "features": list(PROJECTED_FEATURES),
                "coefficients": dict(PROJECTED_COEFFICIENTS),
            },
            "fine_stride_px": fine_stride_px,
            "files": {
                name: {"bytes": (tmp / name).stat().st_size, "sha256": _sha256(tmp / name)}
                for name in files
            },
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        for name in [*files, MANIFEST]:
            with open(tmp / name, "rb") as f:
                os.fsync(f.fileno())
        _replace_folder(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _replace_folder(tmp: Path, target: Path) -> None:
    """Rename ``tmp`` to ``target``; an existing ``target`` is moved aside first and removed
    after, so that a reader sees the old export or the new one, never a mix."""
    if not target.exists():
        os.replace(tmp, target)
        return
    old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old"))
    os.replace(target, old / "export")
    os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)


@dataclass
class NativeExport:
    """An export read back and verified: its manifest and its arrays by name."""

    path: Path
    manifest: dict[str, Any]
    arrays: dict[str, np.ndarray]


def read_export(path: str | os.PathLike) -> NativeExport:
    """Read and verify an export folder; :class:`srcloc.ModelFileError` in one line saying
    why it cannot (missing, not an export, newer format, a file missing, truncated or
    corrupt)."""
    path = Path(path)
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise ModelFileError(f"{path}: not a srcloc native export (no {MANIFEST})")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{path}: corrupt {MANIFEST} ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("magic") != EXPORT_MAGIC:
        raise ModelFileError(f"{path}: not a srcloc native export (magic mismatch)")
    version = manifest.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise ModelFileError(f"{path}: invalid export format version {version!r}")
    if version > EXPORT_FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: export format version {version} is newer than this srcloc reads "
            f"({EXPORT_FORMAT_VERSION}); written by srcloc {manifest.get('srcloc_version')}, "
            "upgrade srcloc"
        )
    try:
        for name, entry in manifest["files"].items():
            file = path / name
            if not file.is_file():
                raise ModelFileError(f"{path}: {name} is missing")
            size = file.stat().st_size
            if size != entry["bytes"]:
                raise ModelFileError(
                    f"{path}: {name} has {size} bytes, the manifest says {entry['bytes']} "
                    "(truncated?)"
                )
            if _sha256(file) != entry["sha256"]:
                raise ModelFileError(f"{path}: {name} is corrupt (sha256 mismatch)")
        arrays = {}
        for name, entry in manifest["arrays"].items():
            if entry["file"] not in manifest["files"]:
                raise ModelFileError(f"{path}: array {name} is not in the manifest's files")
            dtype = np.dtype(_DTYPES[entry["dtype"]]).newbyteorder("<")
            data = np.fromfile(path / entry["file"], dtype=dtype)
            arrays[name] = data.reshape([int(v) for v in entry["shape"]])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelFileError(f"{path}: incomplete or inconsistent export ({exc!r})") from exc
    return NativeExport(path, manifest, arrays)


def onnxruntime_library() -> Path:
    """The ONNX Runtime shared library of the installed ``onnxruntime`` wheel, which the
    native query path loads (``ORT_DYLIB_PATH``); :class:`srcloc.SrclocError` if there is
    none."""
    from srcloc.errors import SrclocError

    spec = importlib.util.find_spec("onnxruntime")
    for root in (spec.submodule_search_locations or []) if spec else []:
        found = sorted((Path(root) / "capi").glob("libonnxruntime.so*"))
        if found:
            return found[0]
    raise SrclocError(
        "no ONNX Runtime library: install the 'native' extra (pip install onnxruntime)"
    )


def write_query_files(frames, folder: str | os.PathLike) -> list[Path]:
    """Write query frames for a native program that cannot decode the dataset's images:
    ``NAME.ppm`` (binary 8-bit RGB), ``NAME.K.txt`` (K's 9 values, row-major) and, where the
    frame has a pose, ``NAME.cam_to_world.txt`` (16 values, row-major, camera → world).
    Returns the PPM paths in frame order."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for frame in frames:
        image = np.ascontiguousarray(frame.image, dtype=np.uint8)
        h, w = image.shape[:2]
        ppm = folder / f"{frame.name}.ppm"
        ppm.write_bytes(b"P6\n%d %d\n255\n" % (w, h) + image.tobytes())
        np.savetxt(folder / f"{frame.name}.K.txt", np.asarray(frame.K).reshape(1, 9), "%.17g")
        if frame.cam_to_world is not None:
            pose = np.asarray(frame.cam_to_world).reshape(1, 16)
            np.savetxt(folder / f"{frame.name}.cam_to_world.txt", pose, "%.17g")
        paths.append(ppm)
    return paths


__all__ = [
    "EXPORT_FORMAT_VERSION",
    "NativeExport",
    "export_model",
    "onnxruntime_library",
    "read_export",
    "write_query_files",
]
