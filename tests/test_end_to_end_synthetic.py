"""The demo's pipeline on the synthetic room: map 20 rendered views, localize 20 views
between them (never seen in training) and hold it to the project's synthetic targets.

The targets were a median < 2 cm / 1° and recall@5cm5° >= 90 % (the bounds below are
tighter); what `make demo` measures on this scene is in docs/measurements.md ("End to end").
"""

import numpy as np
import pytest

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from conftest import assert_localizes
from srcloc.errors import InputError
from srcloc.evaluation import evaluate, pose_errors_cm_deg
from srcloc.localize import LocalizeConfig


def test_the_benchs_model_size_row_splits_a_model_with_fine_rows(synthetic_mapped):
    # `srcloc bench` failed here, after all its mapping, on the bank's plain values.
    from srcloc.bench.stages import _model_size_row

    model = synthetic_mapped[2]
    assert model.bank.fine_codes_MC is not None
    row = _model_size_row(model)
    bank = model.bank
    tensors = (bank.codes_MK, bank.basis_CK, bank.fine_codes_MC)
    at_least_mb = sum(t.numel() * t.element_size() for t in tensors) / 1e6
    bank_mb = float(row.split("descriptor bank ")[1].split(" MB")[0])
    assert bank_mb >= round(at_least_mb, 1) > 0, row


def test_synthetic_room_meets_the_demo_targets(synthetic_mapped):
    _, queries, model = synthetic_mapped
    report = evaluate(model, queries, LocalizeConfig(num_threads=2), progress=False)
    assert_localizes(report, 20, median_t_cm=1.5, median_r_deg=0.5, recall_5cm_5deg=0.95)
    assert report.recall(2, 2) >= 0.8
    truth = {q.name: q.cam_to_world for q in queries}
    for row in report.rows:  # the estimate is kept beside its errors (srcloc bench reads it)
        errors = pose_errors_cm_deg(row.estimated_cam_to_world, truth[row.name])
        assert errors == (row.estimated_t_err_cm, row.estimated_r_err_deg), row.name
    # The sub-cell step halved the median on the demo's 60 queries (0.58 -> 0.28 cm) and cut
    # it by 30 % on these 20 (0.43 -> 0.30 cm, 1200-step model); ask for a fifth less. Both
    # without the feature-metric refinement after it, which ends both at its own precision.
    medians = {
        subcell: evaluate(
            model,
            queries,
            LocalizeConfig(num_threads=2, match_subcell=subcell, featuremetric=False),
            progress=False,
        ).median_t_cm
        for subcell in (True, False)
    }
    assert medians[True] < 0.8 * medians[False], medians

    # Images too small to hold the scene are refused by name and size, not up-sampled.
    K = queries[0].K
    for h, w in [(0, 0), (7, 9), (480, 31)]:
        with pytest.raises(InputError, match=rf"image: {h}x{w} px is too small"):
            model.localize(np.zeros((h, w, 3), np.uint8), K)
    assert model.localize(np.zeros((32, 32, 3), np.uint8), K) is not None


def test_views_off_the_mapping_walk_are_localized(synthetic_mapped):
    """Views moved 0.5 m sideways or up/down and turned 30° off the walk, the hardest cell
    of `srcloc bench viewpoints`; docs/measurements.md ("New viewpoints") has what the
    room measured there before and after the novel training views."""
    from srcloc.data import synthetic
    from srcloc.evaluation import query_leaf_accuracy

    _, _, model = synthetic_mapped
    views = synthetic.off_path_frames(20, 0, shift_m=0.5, yaw_deg=30.0)
    cfg = LocalizeConfig(num_threads=2)
    report = evaluate(model, views, cfg, progress=False)
    assert report.median_t_cm < 1.0
    assert report.recall(5, 5) >= 0.8
    # Without novel views the room's classifier got 0.30 of these cells right (1 thread).
    assert query_leaf_accuracy(model, views, cfg) >= 0.33
