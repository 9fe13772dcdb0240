"""Dataset specs of the command line: ``KIND:PATH`` → the frames to map from and to query."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from srcloc.errors import InputError

KINDS = {
    "frames": 'a "frames" folder (7-Scenes sequence, SUN3D/3DMatch sample): frames:DIR',
    "7scenes": "original 7-Scenes layout: 7scenes:ROOT/SCENE",
    "12scenes": "12-Scenes layout: 12scenes:ROOT/SCENE",
    "cambridge": "Cambridge Landmarks with DSAC++ rendered depth: cambridge:ROOT/SCENE",
    "ace": "ACE/DSAC* layout (rgb/ poses/ calibration/ depth/): ace:DIR",
    "colmap": "COLMAP model (cameras/images .txt or .bin) with images/ and depth/: colmap:DIR",
    "nerfstudio": "nerfstudio / ARKit transforms.json with depth: nerfstudio:FILE (or its DIR)",
    "scannet": "ScanNet scan exported from .sens (color/ depth/ pose/ intrinsic/): scannet:DIR",
    "tum": "TUM RGB-D sequence (rgb.txt depth.txt groundtruth.txt): tum:DIR",
    "synthetic": "the built-in synthetic room: synthetic or synthetic:SEED",
}


# The kinds that are one sequence, and the srcloc.data reader of each.
_SEQUENCES = {
    "frames": "read_frames",
    "colmap": "read_colmap",
    "nerfstudio": "read_nerfstudio",
    "scannet": "read_scannet",
    "tum": "read_tum",
}


@dataclass
class Dataset:
    """`train` is what mapping may draw its few shots from; `test` the query frames.

    A single sequence (frames:, colmap:, nerfstudio:, scannet:, tum:, synthetic) has no
    split: both are the whole sequence and evaluation leaves out the frames the model was
    mapped from.
    """

    spec: str
    train: list
    test: list
    few_shot_count: int | None = None


def parse_spec(spec: str) -> tuple[str, str]:
    kind, sep, path = spec.partition(":")
    if kind not in KINDS or (not sep and kind != "synthetic"):
        known = "; ".join(KINDS.values())
        raise InputError(f"dataset spec {spec!r}: expected KIND:PATH with KIND one of: {known}")
    return kind, path


def _root_and_scene(kind: str, path: str) -> tuple[Path, str]:
    p = Path(path)
    if not p.name or str(p.parent) in ("", "."):
        raise InputError(f"dataset spec {kind}:{path}: expected {kind}:ROOT/SCENE")
    return p.parent, p.name


def open_dataset(spec: str) -> Dataset:
    from srcloc import data

    kind, path = parse_spec(spec)
    if kind in _SEQUENCES:
        frames = getattr(data, _SEQUENCES[kind])(path)
        return Dataset(spec, frames, frames)
    if kind == "synthetic":
        from srcloc.data import synthetic

        try:
            seed = int(path or 0)
        except ValueError:
            raise InputError(f"dataset spec {spec!r}: SEED must be an integer") from None
        frames = synthetic.make_frames(synthetic.DEMO_FRAMES, seed=seed)
        return Dataset(spec, frames, frames)
    if kind == "ace":
        ace = data.AceLayout(path)
        return Dataset(spec, ace.split("train"), ace.split("test"))
    root, scene = _root_and_scene(kind, path)
    reader = {
        "7scenes": data.SevenScenes,
        "12scenes": data.TwelveScenes,
        "cambridge": data.Cambridge,
    }[kind](root, scene)
    return Dataset(
        spec, reader.split("train"), reader.split("test"), getattr(reader, "few_shot_count", None)
    )


# What marks a folder as one scene of a multi-scene layout (so a root is told from a scene).
_SCENE_MARKERS = {"7scenes": "TrainSplit.txt", "12scenes": "data"}


def expand_specs(specs: list[str]) -> list[str]:
    """``7scenes:ROOT`` / ``12scenes:ROOT`` → one spec per scene folder under ROOT, sorted.

    A spec naming a scene, or a folder with no scene under it, stays as it is: opening it
    then reports what is wrong with it.
    """
    out = []
    for spec in specs:
        kind, path = parse_spec(spec)
        marker = _SCENE_MARKERS.get(kind)
        root = Path(path)
        if marker is None or (root / marker).exists() or not root.is_dir():
            out.append(spec)
            continue
        scenes = sorted(p.name for p in root.iterdir() if (p / marker).exists())
        out += [f"{kind}:{root / s}" for s in scenes] if scenes else [spec]
    return out
