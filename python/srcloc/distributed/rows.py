"""The summary of :func:`srcloc.distributed.map_scenes` and
:func:`~srcloc.distributed.evaluate_scenes`: a row per scene, written as
``summary.{json,csv}`` beside the models or reports, and printed as a text table."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path

from srcloc.fileio import atomic_write

SUMMARY_STEM = "summary"  # summary.json and summary.csv beside the models / reports


@dataclasses.dataclass
class MapRow:
    """One scene of :func:`srcloc.distributed.map_scenes`; ``status`` is mapped, skipped
    (resumed) or failed."""

    scene: str
    spec: str
    status: str
    frames: int | None = None
    mapping_s: float | None = None
    holdout_leaf_accuracy: float | None = None
    size_mb: float | None = None
    error: str | None = None


@dataclasses.dataclass
class EvalRow:
    """One scene of :func:`srcloc.distributed.evaluate_scenes`; recalls are fractions of
    the queries."""

    scene: str
    spec: str
    status: str
    queries: int | None = None
    median_t_cm: float | None = None
    median_r_deg: float | None = None
    recall_5cm_5deg: float | None = None
    failures: int | None = None
    error: str | None = None


def finite(value):
    """``value``, or None where it is a float that is not finite (JSON has no NaN)."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def map_row(scene: str, spec: str, status: str, info: dict, path: Path) -> MapRow:
    """The row of a scene whose model ``path`` exists, from the model's ``info``."""
    return MapRow(
        scene,
        spec,
        status,
        frames=info.get("n_frames"),
        mapping_s=info.get("timings", {}).get("total_s"),
        holdout_leaf_accuracy=finite(info.get("holdout_leaf_accuracy")),
        size_mb=path.stat().st_size / 1e6,
    )


def write_summary(out_dir: Path, rows: list) -> None:
    """summary.json and summary.csv in `out_dir`, each written atomically."""
    records = [{k: finite(v) for k, v in dataclasses.asdict(r).items()} for r in rows]
    with atomic_write(out_dir / f"{SUMMARY_STEM}.json", "w") as out:
        json.dump({"scenes": records}, out, indent=2)
    with atomic_write(out_dir / f"{SUMMARY_STEM}.csv", "w", newline="") as out:
        writer = csv.DictWriter(out, fieldnames=[f.name for f in dataclasses.fields(rows[0])])
        writer.writeheader()
        writer.writerows(records)


def table(rows: Sequence[MapRow | EvalRow]) -> str:
    """The summary rows as a fixed-width text table (the error column last, unpadded)."""
    names = [f.name for f in dataclasses.fields(rows[0]) if f.name != "spec"]

    def cell(v) -> str:
        if v is None:
            return "-"
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    cells = [names] + [[cell(getattr(r, n)) for n in names] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(names) - 1)]
    buf = io.StringIO()
    for c in cells:
        buf.write("  ".join(v.ljust(w) for v, w in zip(c, widths, strict=False)))
        buf.write(f"  {c[-1]}\n")
    return buf.getvalue().rstrip("\n")
