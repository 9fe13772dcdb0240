"""The hierarchical classifier: shapes, FiLM conditioning, decoding, training on tensors."""

import numpy as np
import pytest
import torch

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch work)
from conftest import tiny_map_config
from srcloc.errors import InputError, SrclocError
from srcloc.mapping import MapConfig, ScenePool, evaluate_pool, train_classifier
from srcloc.models import classifier
from srcloc.models.classifier import (
    ClassifierConfig,
    HierarchicalClassifier,
    leaf_accuracy,
    masked_hierarchical_loss,
    native_bf16,
)

torch.set_num_threads(1)

SMALL = ClassifierConfig(in_channels=16, branching=(4, 5), width=16, mlp_width=16)


def _net(cfg=SMALL, seed=0):
    torch.manual_seed(seed)
    return HierarchicalClassifier(cfg).eval()


def test_forward_shapes_and_three_levels():
    cfg = ClassifierConfig(in_channels=8, branching=(3, 4, 5), width=8, mlp_width=8)
    net = _net(cfg)
    feats = torch.randn(2, 8, 6, 7)
    paths = torch.randint(0, 3, (2, 3, 6, 7))
    logits = net(feats, paths)
    assert [tuple(lg.shape) for lg in logits] == [(2, 3, 6, 7), (2, 4, 6, 7), (2, 5, 6, 7)]
    table = np.arange(60).reshape(3, 4, 5)
    leaf, prob, path = net.predict(feats, table)
    assert leaf.shape == (2, 6, 7) and prob.shape == (2, 6, 7) and path.shape == (2, 3, 6, 7)
    assert torch.equal(leaf, torch.as_tensor(table)[path[:, 0], path[:, 1], path[:, 2]])
    assert bool(((prob > 0) & (prob <= 1)).all())


def test_film_parent_labels_change_only_deeper_levels():
    net = _net()
    feats = torch.randn(1, 16, 8, 8)
    paths_a = torch.zeros(1, 2, 8, 8, dtype=torch.int64)
    paths_b = paths_a.clone()
    paths_b[:, 0] = 3  # other parent everywhere
    with torch.no_grad():
        la, lb = net(feats, paths_a), net(feats, paths_b)
    assert torch.equal(la[0], lb[0]), "level 1 must not see parent labels"
    assert (la[1] - lb[1]).abs().max() > 1e-4, "level 2 must be conditioned on the parent"
    # The level-2 label itself is not an input of level 2 (only ancestors are).
    paths_c = paths_a.clone()
    paths_c[:, 1] = 4
    with torch.no_grad():
        assert torch.equal(net(feats, paths_c)[1], la[1])


def test_predict_decodes_with_predicted_parents_and_matches_probabilities():
    net = _net()
    feats = torch.randn(2, 16, 5, 6)
    table = np.arange(20).reshape(4, 5)
    leaf, prob, path = net.predict(feats, table)
    with torch.no_grad():
        logits = net(feats, path)  # teacher-forced with the decoded parents
    p1, c1 = logits[0].softmax(1).max(1)
    p2, c2 = logits[1].softmax(1).max(1)
    assert torch.equal(c1, path[:, 0]) and torch.equal(c2, path[:, 1])
    torch.testing.assert_close(prob, p1 * p2)
    # Teacher forcing with other parents gives other level-2 logits.
    with torch.no_grad():
        assert not torch.allclose(net(feats, (path + 1) % 4)[1], logits[1])


def test_predict_never_returns_absent_children():
    net = _net()
    feats = torch.randn(3, 16, 6, 6)
    table = np.full((4, 5), -1, dtype=np.int64)
    # Parent 0 has no children at all (absent node); parents 1..3 have a few.
    table[1, [0, 3]] = [0, 1]
    table[2, 4] = 2
    table[3, [1, 2, 4]] = [3, 4, 5]
    leaf, prob, path = net.predict(feats, table)
    assert bool((leaf >= 0).all())
    assert not bool((path[:, 0] == 0).any())
    assert torch.equal(leaf, torch.as_tensor(table)[path[:, 0], path[:, 1]])


def test_a_coarse_level_1_sees_only_the_block_means_of_the_features():
    # coarse_stride 2: level 1 runs on the 2 x 2 block means, so shuffling the cells inside
    # each block leaves its logits as they are and changing a block's mean does not; level 2
    # runs on every cell and sees the shuffle.
    cfg = ClassifierConfig(
        in_channels=16, branching=(4, 5), width=16, mlp_width=16, coarse_stride=2
    )
    net = _net(cfg)
    feats = torch.randn(1, 16, 8, 10)
    blocks = feats.reshape(1, 16, 4, 2, 5, 2)
    shuffled = blocks.flip(3).flip(5).reshape(1, 16, 8, 10)
    moved = feats.clone()
    moved[..., :2, :2] += 1.0
    paths = torch.zeros(1, 2, 8, 10, dtype=torch.int64)
    with torch.no_grad():
        base, same, other = (net(x, paths) for x in (feats, shuffled, moved))
    torch.testing.assert_close(same[0], base[0])
    assert (same[1] - base[1]).abs().max() > 1e-4
    assert (other[0] - base[0]).abs().max() > 1e-4
    # Odd sizes: the last block is partial, the logits keep the full grid.
    leaf, _, _ = net.predict(torch.randn(1, 16, 7, 9), np.arange(20).reshape(4, 5))
    assert leaf.shape == (1, 7, 9)


def test_deeper_levels_with_a_deep_stride_see_cells_only_through_their_projection():
    # deep_stride 2: level 2's 3 x 3 convolutions run on the 2 x 2 block means; each cell
    # reaches its 1 x 1 layers only through the projection of its own features. With that
    # projection zeroed, shuffling the cells inside each block leaves level 2's logits as
    # they are (level 1, on the full grid, sees it); with it, level 2 sees the shuffle.
    cfg = ClassifierConfig(in_channels=16, branching=(4, 5), width=16, mlp_width=16, deep_stride=2)
    net = _net(cfg)
    assert net.levels[0].skip is None
    feats = torch.randn(1, 16, 8, 10)
    shuffled = feats.reshape(1, 16, 4, 2, 5, 2).flip(3).flip(5).reshape(1, 16, 8, 10)
    paths = torch.randint(0, 4, (1, 2, 8, 10))
    with torch.no_grad():
        base, same = (net(x, paths) for x in (feats, shuffled))
        assert (same[0] - base[0]).abs().max() > 1e-4
        assert (same[1] - base[1]).abs().max() > 1e-4
        net.levels[1].skip.weight.zero_()
        base, same = (net(x, paths) for x in (feats, shuffled))
    torch.testing.assert_close(same[1], base[1])
    # The parents still act per cell in the 1 x 1 layers: another parent at one cell
    # changes that cell's level-2 logits.
    other = paths.clone()
    other[0, 0, 3, 3] = (other[0, 0, 3, 3] + 1) % 4
    with torch.no_grad():
        moved = net(feats, other)[1]
    assert (moved[0, :, 3, 3] - base[1][0, :, 3, 3]).abs().max() > 1e-4
    leaf, _, _ = net.predict(torch.randn(1, 16, 7, 9), np.arange(20).reshape(4, 5))
    assert leaf.shape == (1, 7, 9)


def test_pooled_film_is_the_block_mean_of_the_cells_film():
    # With deep_stride 2 the k x k layers' gamma, beta come from each 2 x 2 block's parent
    # shares; FiLM being linear in the one-hot parents, that must equal the mean of the
    # block's per-cell embeddings, also for the partial blocks of an odd grid (7 x 9) and
    # under two ancestor levels. The 1 x 1 hidden layer keeps each cell's own.
    cfg = ClassifierConfig(in_channels=8, branching=(3, 4, 5), width=8, mlp_width=6, deep_stride=2)
    level = _net(cfg).levels[2]
    for emb in level.hyper:
        torch.nn.init.normal_(emb.weight)
    # -1 (unlabelled) reads as child 0, as in the per-cell embedding.
    parents = torch.stack([torch.randint(-1, m, (2, 7, 9)) for m in (3, 4)], 1)
    with torch.no_grad():
        film = level._film(parents)
        labels = parents.clamp(min=0)
        cell = sum(emb(labels[:, i]) for i, emb in enumerate(level.hyper)).permute(0, 3, 1, 2)
    start = 0
    for i, w in enumerate(level.film_widths):
        want_gamma, want_beta = 1.0 + cell[:, start : start + w], cell[:, start + w : start + 2 * w]
        if i < len(level.convs):
            want_gamma, want_beta = (
                torch.nn.functional.avg_pool2d(t, 2, ceil_mode=True, count_include_pad=False)
                for t in (want_gamma, want_beta)
            )
            assert film[i][0].shape[-2:] == (4, 5)
        torch.testing.assert_close(film[i][0], want_gamma)
        torch.testing.assert_close(film[i][1], want_beta)
        start += 2 * w


@pytest.mark.parametrize("field", ["coarse_stride", "deep_stride"])
def test_classifier_configs_without_a_stride_read_as_the_full_grid(field):
    # Model files written before the field existed hold configs without it.
    old = ClassifierConfig().to_dict()
    del old[field]
    assert getattr(ClassifierConfig.from_dict(old), field) == 1
    with pytest.raises(InputError, match=field):
        ClassifierConfig(**{field: 0}).validate()


def test_bad_inputs_are_input_errors():
    net = _net()
    with pytest.raises(InputError, match="features"):
        net.predict(torch.randn(1, 15, 4, 4), np.arange(20).reshape(4, 5))
    with pytest.raises(InputError, match="leaf_id_table"):
        net.predict(torch.randn(1, 16, 4, 4), np.arange(20).reshape(5, 4))
    with pytest.raises(InputError, match="kernel_size"):
        ClassifierConfig(kernel_size=4).validate()
    with pytest.raises(InputError, match="branching"):
        ClassifierConfig(branching=(64, 1)).validate()
    with pytest.raises(SrclocError, match="steps"):
        MapConfig(steps=-1).validate()


# (machine, avx512_bf16, amx_tile, Arm "Features" flags, oneDNN bf16 at all) -> native?
# The AVX-512 Xeon without bf16 instructions is the case oneDNN's own check got wrong: it
# runs bf16 there, by emulation, slower than float32.
CPUS = {
    "avx512 xeon without bf16": (("x86_64", False, False, set(), True), False),
    "avx2 only (zen 3)": (("x86_64", False, False, set(), False), False),
    "avx512_bf16 (zen 4, cooper lake)": (("x86_64", True, False, set(), True), True),
    "amx (sapphire rapids)": (("x86_64", True, True, set(), True), True),
    "arm with bf16 (neoverse v1)": (("aarch64", False, False, {"asimd", "bf16"}, True), True),
    "arm without bf16 (neoverse n1)": (("aarch64", False, False, {"asimd"}, True), False),
    "other": (("riscv64", False, False, set(), True), False),
}


@pytest.mark.parametrize("cpu", sorted(CPUS))
def test_native_bf16_only_where_the_cpu_has_bf16_instructions(cpu, monkeypatch):
    (machine, avx512_bf16, amx, arm_flags, mkldnn), expected = CPUS[cpu]
    monkeypatch.setattr(classifier.platform, "machine", lambda: machine)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(classifier, "_arm_cpu_features", lambda: arm_flags)
    monkeypatch.setattr(classifier, "onednn_runs_bf16", lambda: mkldnn)
    native_bf16.cache_clear()
    try:
        assert native_bf16() is expected
        assert MapConfig().use_bf16 is expected
    finally:
        native_bf16.cache_clear()


def test_masked_loss_ignores_unlabelled_pixels():
    logits = [torch.randn(1, 4, 3, 3), torch.randn(1, 5, 3, 3)]
    paths = torch.randint(0, 4, (1, 2, 3, 3))
    paths_masked = paths.clone()
    paths_masked[:, :, 0, 0] = -1
    full = masked_hierarchical_loss(logits, paths, 0.0)
    masked = masked_hierarchical_loss(logits, paths_masked, 0.0)
    keep = torch.ones(3, 3, dtype=torch.bool)
    keep[0, 0] = False
    ref = sum(
        torch.nn.functional.cross_entropy(lg.permute(0, 2, 3, 1)[0][keep], paths[0, lv][keep])
        for lv, lg in enumerate(logits)
    )
    torch.testing.assert_close(masked, ref)
    assert not torch.isclose(full, masked)
    pred = paths.clone()
    pred[0, 1, 2, 2] = (pred[0, 1, 2, 2] + 1) % 4
    assert leaf_accuracy(pred, paths) == pytest.approx(8 / 9)


def _tensor_pool(seed: int, n_views: int = 6, h: int = 12, w: int = 16) -> ScenePool:
    """A pool whose leaf is a (noisy) function of each cell's feature: learnable to ~100 %."""
    g = torch.Generator().manual_seed(seed)
    branching = (4, 4)
    codes = torch.nn.functional.normalize(torch.randn(16, 16, generator=g), dim=1)
    leaves = torch.randint(0, 16, (n_views + 2, h, w), generator=g)
    feats = codes[leaves].permute(0, 3, 1, 2) + 0.05 * torch.randn(
        n_views + 2, 16, h, w, generator=g
    )
    paths = torch.stack([leaves // 4, leaves % 4], 1)
    paths[:, :, 0, :3] = -1  # some unlabelled cells
    return ScenePool(
        tree=None,
        leaf_id_table=np.arange(16).reshape(branching),
        feats_VCHW=feats[:n_views].to(torch.bfloat16),
        paths_VLHW=paths[:n_views],
        holdout_feats=feats[n_views:],
        holdout_paths=paths[n_views:],
        extractor_name="test",
        extractor_digest="0" * 64,
        in_channels=16,
    )


def _small_cfg(**kw) -> MapConfig:
    base = tiny_map_config(
        16,
        150,
        2,
        8,
        dilations=(2, 1),
        # The tensor pools' labels change from cell to cell, which only a level 1 on the
        # full grid can follow (a scene's level-1 regions span many cells).
        coarse_stride=1,
        lr=3e-3,
        eval_every=50,
        patience=10,
        progress=False,
        seed=3,
    )
    base.update(kw)
    return MapConfig(**base)


def test_training_learns_held_out_cells_and_logs_every_step():
    pool = _tensor_pool(0)
    net, log = train_classifier(pool, _small_cfg())
    assert len(log["step"]) == len(log["loss"]) == len(log["acc"]) == 150
    assert log["eval_step"] == [50, 100, 150]
    assert log["loss"][-1] < log["loss"][0]
    # The returned net is the one whose held-out accuracy was logged (measured the same
    # way, under the training precision); fp32 inference must have learned the cells too.
    held_out = evaluate_pool(
        net, pool.holdout_feats, pool.holdout_paths, pool.leaf_id_table, _small_cfg().use_bf16
    )
    assert held_out == pytest.approx(log["best_eval_acc"][0], abs=1e-6)
    _, _, pred_fp32 = net.predict(pool.holdout_feats, pool.leaf_id_table)
    assert leaf_accuracy(pred_fp32, pool.holdout_paths) >= 0.9


def test_training_is_deterministic_for_a_seed():
    pool = _tensor_pool(1)
    cfg = _small_cfg(steps=20, eval_every=10)
    a, log_a = train_classifier(pool, cfg)
    b, log_b = train_classifier(pool, cfg)
    assert log_a["loss"] == log_b["loss"]
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    c, log_c = train_classifier(pool, _small_cfg(steps=20, eval_every=10, seed=4))
    assert log_c["loss"] != log_a["loss"]


def test_early_stop_and_init_state():
    pool = _tensor_pool(2)
    net, log = train_classifier(pool, _small_cfg(steps=400, target_accuracy=0.5))
    assert len(log["step"]) < 400 and log["eval_acc"][-1] >= 0.5
    # Starting from trained weights reaches the target at the first evaluation.
    _, log2 = train_classifier(pool, _small_cfg(steps=400, target_accuracy=0.5), net.state_dict())
    assert log2["eval_step"][0] == 50 and len(log2["step"]) == 50
