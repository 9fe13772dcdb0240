"""Views from where no mapping camera stood: the off-path synthetic queries of
`srcloc bench viewpoints`, the temporal split of `srcloc bench temporal`, and the novel
training views splatted from the mapping frames' depth (srcloc.mapping.novel_views)."""

import math

import numpy as np
import pytest
import torch

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from srcloc.bench import temporal_split
from srcloc.data import synthetic
from srcloc.data.synthetic import DEFAULT_K
from srcloc.mapping import MapConfig, prepare_scene
from srcloc.mapping.novel_views import coloured_points, nearest_frames, novel_view, splat


def _yaw_deg(T: np.ndarray) -> float:
    return math.degrees(math.atan2(T[1, 2], T[0, 2]))


def test_off_path_pose_moves_and_turns_by_the_asked_amounts(synthetic_scene):
    on = synthetic_scene.pose_at(0.3)
    np.testing.assert_array_equal(synthetic_scene.off_path_pose(0.3), on)
    off = synthetic_scene.off_path_pose(0.3, side_m=0.5, up_m=-0.25, yaw_deg=30.0)
    move = off[:3, 3] - on[:3, 3]
    right = on[:3, 0] - on[2, 0] * np.array([0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    np.testing.assert_allclose(move, 0.5 * right + [0.0, 0.0, -0.25], atol=1e-12)
    # Turning about the world vertical keeps the pitch and adds the yaw.
    np.testing.assert_allclose(off[2, 2], on[2, 2], atol=1e-12)
    assert (_yaw_deg(off) - _yaw_deg(on) - 30.0 + 180.0) % 360.0 - 180.0 == pytest.approx(0.0)
    np.testing.assert_allclose(off[:3, :3].T @ off[:3, :3], np.eye(3), atol=1e-12)


def test_off_path_frames_go_each_way_by_the_shift():
    seed, shift = 3, 0.5
    frames = synthetic.off_path_frames(8, seed, shift_m=shift, yaw_deg=15.0)
    room = synthetic.scene(seed)
    ups, sides = [], []
    for i, f in enumerate(frames):
        on = room.pose_at((i + 0.37) / 8, seed)
        move = f.cam_to_world[:3, 3] - on[:3, 3]
        assert np.linalg.norm(move) == pytest.approx(shift)
        ups.append(round(move[2] / shift))
        sides.append(round(float(np.hypot(move[0], move[1])) / shift))
        turn = (_yaw_deg(f.cam_to_world) - _yaw_deg(on) + 180.0) % 360.0 - 180.0
        assert abs(turn) == pytest.approx(15.0)
        assert f.depth.min() > 0 and f.image.std() > 10
    assert sorted(ups) == [-1, -1, 0, 0, 0, 0, 1, 1] and sum(sides) == 4


def test_temporal_split_maps_from_the_first_half_only():
    frames = list(range(50))
    mapping, queries = temporal_split(frames, stride=3)
    assert mapping == list(range(0, 25, 3)) and queries == list(range(25, 50))


def test_splat_keeps_the_nearest_surface_and_leaves_holes_empty():
    # Two fronto-parallel squares seen by a camera at the origin: red at 1 m over blue at 2 m.
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]])
    g = np.linspace(-0.3, 0.3, 241)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    near = np.column_stack([xy * 0.5, np.ones(len(xy))])  # covers the middle only
    far = np.column_stack([xy * 2.0, np.full(len(xy), 2.0)])
    points = np.concatenate([far, near]).astype(np.float32)
    colours = np.concatenate(
        [np.tile([0, 0, 255], (len(far), 1)), np.tile([255, 0, 0], (len(near), 1))]
    )
    image, depth = splat(points, colours.astype(np.uint8), np.eye(4), K, (64, 64))
    # Projections: the near square spans 100 * 0.15 / 1 = ±15 px, the far one ±30 px.
    np.testing.assert_array_equal(image[32, 32], [255, 0, 0])
    assert depth[32, 32] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_array_equal(image[32, 55], [0, 0, 255])
    assert depth[32, 55] == pytest.approx(2.0, abs=1e-6)
    assert depth[0, 0] == 0.0 and depth[63, 63] == 0.0
    np.testing.assert_array_equal(image[0, 0], [0, 0, 0])


def test_a_novel_view_is_the_view_the_room_renders_there():
    frames = synthetic.make_frames(20, seed=0)
    room = synthetic.scene(0)
    pose = room.off_path_pose(5 / 20, side_m=0.3, up_m=0.2, yaw_deg=20.0)
    near = nearest_frames(pose, frames, 3)
    assert 5 in near
    clouds = [coloured_points(frames[i]) for i in near]
    view = novel_view(pose, clouds, DEFAULT_K, frames[0].size, "v")
    truth = room.render(pose)
    valid = view.depth > 0
    assert 0.5 < valid.mean() < 1.0  # the turn shows walls no mapping frame saw
    depth_err_m = np.abs(view.depth[valid] - truth.depth[valid])
    assert np.median(depth_err_m) < 0.01 and np.percentile(depth_err_m, 95) < 0.03
    colour_err = np.abs(view.image.astype(float) - truth.image.astype(float))[valid]
    assert colour_err.mean() < 15.0  # half-resolution splat: blurred, not wrong
    assert view.image[~valid].std() > 0  # holes are inpainted, not black


def test_prepare_scene_adds_novel_views_without_changing_the_others():
    size, K = (240, 320), np.diag([0.5, 0.5, 1.0]) @ DEFAULT_K
    frames = synthetic.make_frames(6, seed=0, size=size, K=K)
    base = dict(branching=(4, 4), aug_views=1, holdout_frames=1, num_threads=2, progress=False)
    plain = prepare_scene(frames, MapConfig(**base, novel_views=0))
    novel = prepare_scene(frames, MapConfig(**base, novel_views=2, novel_shift_m=0.3))
    n = len(plain.feats_VCHW)
    assert n == 5 * 2 and len(novel.feats_VCHW) == n + 5 * 2
    assert torch.equal(novel.feats_VCHW[:n], plain.feats_VCHW)
    labelled = (novel.paths_VLHW[n:] >= 0).all(1).float().mean().item()
    assert 0.2 < labelled < 0.95  # holes and their margins carry no label


def test_query_leaf_accuracy_is_the_training_evaluations_accuracy(synthetic_mapped):
    from srcloc.data.labels import label_frames
    from srcloc.evaluation import query_leaf_accuracy
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import evaluate_pool

    _, queries, model = synthetic_mapped
    queries = queries[:5]
    extractor = model.extractor()
    feats = torch.stack([extractor.extract(q.image) for q in queries])
    paths = torch.from_numpy(label_frames(queries, model.tree()))
    for bf16 in (False, True):
        theirs = evaluate_pool(model.classifier(), feats, paths, model.leaf_id_table, bf16=bf16)
        ours = query_leaf_accuracy(model, queries, LocalizeConfig(bf16=bf16))
        # bf16: a bf16 copy of the weights against autocast: the same leaves on ~99 % of cells.
        assert ours == pytest.approx(theirs, abs=1e-9 if not bf16 else 0.01)


def test_the_projected_match_sharpens_poses_off_the_walk(synthetic_mapped):
    # Views 0.25 m off the walk and turned 30°: many of their leaves are wrong, so the leaf
    # match keeps few pixels; the projected match needs no leaf. Against the room's exact
    # poses its median must be clearly lower (docs/measurements.md, "New viewpoints").
    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig

    _, _, model = synthetic_mapped
    frames = synthetic.off_path_frames(10, 0, shift_m=0.25, yaw_deg=30.0)
    medians = {}
    for projected in (False, True):
        # Without the feature-metric refinement after it, which would sharpen both.
        cfg = LocalizeConfig(
            num_threads=2, match_projected=projected, min_confidence=0.0, featuremetric=False
        )
        report = evaluate(model, frames, cfg, progress=False)
        assert report.recall(5, 5) == 1.0, projected
        medians[projected] = report.median_t_cm
    assert medians[True] < 0.85 * medians[False], medians


def test_the_featuremetric_refinement_makes_poses_several_times_more_precise(synthetic_mapped):
    # The room's exact poses judge it: off the walk (0.5 m, 30 deg) and between mapping
    # views, the medians with the refinement must be well under half of those without
    # (docs/measurements.md, "Feature-metric refinement": ~4-6x), with no pose lost.
    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig

    _, queries, model = synthetic_mapped
    assert model.bank.fine_codes_MC is not None and model.bank.fine_stride_px == 2
    off_path = synthetic.off_path_frames(10, 0, shift_m=0.5, yaw_deg=30.0)
    for frames in (off_path, queries[:10]):
        medians = {}
        for refine in (False, True):
            cfg = LocalizeConfig(num_threads=2, min_confidence=0.0, featuremetric=refine)
            report = evaluate(model, frames, cfg, progress=False)
            assert report.recall(5, 5) == 1.0, refine
            medians[refine] = report.median_t_cm
        assert medians[True] < 0.5 * medians[False], medians


def test_the_projected_match_rescues_right_poses_far_from_the_walk(synthetic_mapped):
    # 0.5 m off the walk and turned 30°, a right pose can keep too few leaf-match inliers
    # for the match refinement's confidence; the projected match's evidence is what then
    # accepts it, and it accepts no wrong pose. The rate is issue #18's target.
    from srcloc.evaluation import pose_errors_cm_deg
    from srcloc.localize import LocalizeConfig

    _, _, model = synthetic_mapped
    frames = synthetic.off_path_frames(20, 0, shift_m=0.5, yaw_deg=30.0)
    accepted_right = {}
    for projected in (False, None):
        cfg = LocalizeConfig(num_threads=2, match_projected=projected)
        right = rescued = 0
        for f in frames:
            loc = model.localize(f.image, f.K, cfg)
            if loc.found:
                t_cm, r_deg = pose_errors_cm_deg(loc.cam_to_world, f.cam_to_world)
                assert t_cm <= 5.0 and r_deg <= 5.0, (f.name, projected, t_cm, r_deg)
                right += 1
                rescued += loc.evidence["projected_pixels"] > 0
        accepted_right[projected] = right
        if projected is None:
            # The leaf stage is the same in both: what None adds is what it rescued.
            assert rescued == right - accepted_right[False], (rescued, accepted_right)
    assert accepted_right[None] >= 0.95 * len(frames), accepted_right
    assert accepted_right[None] >= accepted_right[False], accepted_right
