"""What the `srcloc bench` tables share: the CPU's name, the precisions they run in, the
reports of srcloc's and the baselines' results, and the cells those reports fill.

:mod:`srcloc.bench.stages` (per-stage times), :mod:`srcloc.bench.mapping` and
:mod:`srcloc.bench.views` build their tables from these.
"""

from __future__ import annotations

import dataclasses
import io
import math
import platform
from collections.abc import Sequence

import numpy as np

from srcloc.evaluation import RECALL_THRESHOLDS, Report, rows_from_estimates


def cpu_name() -> str:
    """The CPU's model name and whether it has bf16 instructions, for the tables' headers."""
    from srcloc.models.classifier import cpuinfo_field, native_bf16

    model = cpuinfo_field("model name") or platform.processor() or platform.machine()
    return f"{model}, {'with' if native_bf16() else 'no'} bf16 instructions"


def precisions() -> list[tuple[str, bool]]:
    """(label, bf16) of the precisions the benches map and localize in: float32 always;
    bf16 where the CPU has bf16 instructions (:func:`~srcloc.models.classifier.native_bf16`),
    and also where oneDNN only emulates it but the default before issue #31 picked it
    (AVX-512 without bf16), as that A/B."""
    from srcloc.models.classifier import native_bf16, onednn_runs_bf16

    if native_bf16():
        return [("float32", False), ("bf16", True)]
    if onednn_runs_bf16():
        return [("float32", False), ("bf16 emulated, the default before #31", True)]
    return [("float32", False)]


BEFORE_31 = "float32, every level on the full grid (before #31)"


def before_31(base):
    """``base`` as every model was mapped before issue #31 (float32 here, every level on the
    full grid), or None where ``base`` is that already (``coarse_stride`` and
    ``deep_stride`` 1): the benches' A/B, labelled :data:`BEFORE_31`."""
    if base.coarse_stride == 1 and base.deep_stride == 1:
        return None
    return dataclasses.replace(base, bf16=False, coarse_stride=1, deep_stride=1)


def map_variants(base) -> list[tuple[str, object]]:
    """(label, MapConfig) of the mappings the benches time: ``base`` in each of
    :func:`precisions`, then :func:`before_31` where there is one."""
    variants = [(label, dataclasses.replace(base, bf16=bf16)) for label, bf16 in precisions()]
    before = before_31(base)
    return variants + ([(BEFORE_31, before)] if before is not None else [])


def accuracy_summary(report: Report) -> str:
    """Median error, the recall at the second of :data:`RECALL_THRESHOLDS` and the no-pose
    count, in one table cell."""
    t, r = RECALL_THRESHOLDS[1]
    return (
        f"{report.median_t_cm:.2f} cm / {report.median_r_deg:.2f} deg, "
        f"recall {t:g}cm{r:g}deg {100 * report.recall(t, r):.0f} %, "
        f"no pose {report.failures}"
    )


# The recalls (cm, °) of the viewpoint tables' two columns: the rooms', and the outdoor
# scene's, whose target is issue #32's 25 cm / 2° (5 cm / 5° beside it, the rooms' judge).
ROOM_RECALLS = ((2.0, 2.0), (5.0, 5.0))
OUTDOOR_RECALLS = ((5.0, 5.0), (25.0, 2.0))


def recall_header(recalls: Sequence[tuple[float, float]] = ROOM_RECALLS) -> str:
    """The column names of :func:`accuracy_cells`'s recalls, e.g. ``recall 2cm2deg``."""
    return " | ".join(f"recall {t:g}cm{r:g}deg" for t, r in recalls)


def accuracy_cells(report: Report, recalls: Sequence[tuple[float, float]] = ROOM_RECALLS) -> str:
    """Median, the ``recalls`` (by default at 2 cm/2° and 5 cm/5°), no-pose count: the
    viewpoint tables' cells.

    No pose counts the poses the confidence rejected too; how many, and how many of those
    were within the last recall's thresholds, follow in brackets."""
    t_max, r_max = recalls[-1]
    rejected = [r for r in report.rows if not r.found and math.isfinite(r.estimated_t_err_cm)]
    right = sum(r.estimated_t_err_cm <= t_max and r.estimated_r_err_deg <= r_max for r in rejected)
    why = f" ({len(rejected)} rejected, {right} of them right)" if rejected else ""
    cells = " | ".join(f"{100 * report.recall(t, r):.0f} %" for t, r in recalls)
    return (
        f"{report.median_t_cm:.2f} cm / {report.median_r_deg:.2f} deg | {cells} | "
        f"{report.failures}/{len(report.rows)}{why}"
    )


def report_of(names: Sequence[str], truths: Sequence[np.ndarray], results: Sequence) -> Report:
    """Report of srcloc Localizations or baseline results (both carry these fields)."""
    return Report(
        rows_from_estimates(
            names,
            [r.cam_to_world for r in results],
            truths,
            [r.n_inliers for r in results],
            [r.timings_ms for r in results],
        )
    )


def baseline_reports(mapping: Sequence, query_frames: Sequence, threads: int, cloud=None) -> list:
    """(name, Report, median ms/query, median depth residual cm) of the HLoc-style and
    nearest-frame baselines on one split, at ``threads`` threads; the residual
    (:meth:`srcloc.evaluation.MapCloud.residual_cm`) is NaN without ``cloud``."""
    from srcloc.baselines import hloc_baseline, nearest_frame_baseline

    truths = [q.cam_to_world for q in query_frames]
    names = [q.name for q in query_frames]
    out = []
    for name, run in (("HLoc-style", hloc_baseline), ("nearest-frame", nearest_frame_baseline)):
        results = run(mapping, query_frames, num_threads=threads)
        report = report_of(names, truths, results)
        poses = [r.cam_to_world for r in results]
        out.append(
            (
                name,
                report,
                report.median_timings_ms().get("total", float("nan")),
                median_residual_cm(cloud, query_frames, poses),
            )
        )
    return out


def median_residual_cm(cloud, frames: Sequence, poses: Sequence) -> float:
    """Median over the frames of :meth:`MapCloud.residual_cm` (NaN without ``cloud``)."""
    if cloud is None:
        return float("nan")
    residuals = [cloud.residual_cm(f, p) for f, p in zip(frames, poses, strict=True)]
    finite = [r for r in residuals if math.isfinite(r)]
    return float(np.median(finite)) if finite else float("nan")


def spread(frames: Sequence, n: int) -> list:
    """At most ``n`` frames, every k-th from the first."""
    return list(frames[:: max(1, len(frames) // n)][:n])


def saved_bytes(d: dict) -> int:
    """Size in bytes of the model file holding ``d`` (a SceneModel's to_dict())."""
    import torch

    buf = io.BytesIO()
    torch.save(d, buf)
    return buf.tell()
