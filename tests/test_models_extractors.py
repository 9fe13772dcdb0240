"""Feature extractors: registry, ALIKED grid features against kornia's own dense map, SuperPoint."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from srcloc import _core
from srcloc.errors import InputError, ModelFileError, SrclocError
from srcloc.models.extractors import (
    GRID_STRIDE,
    Selu,
    SuperPointExtractor,
    available_extractors,
    get_extractor,
)

torch.set_num_threads(2)


def _image(h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, size=(h // 8, w // 8, 3)).astype(np.uint8)
    return np.kron(img, np.ones((8, 8, 1), dtype=np.uint8))  # blocky texture


def test_registry_names_and_errors():
    assert {"aliked-n16", "superpoint"} <= set(available_extractors())
    with pytest.raises(InputError, match="unknown"):
        get_extractor("nope")
    with pytest.raises(SrclocError, match="superpoint_v1.pth"):
        get_extractor("superpoint")
    with pytest.raises(InputError, match="no such file"):
        get_extractor("superpoint", "/nonexistent/superpoint_v1.pth")


def test_aliked_grid_features_match_kornia_dense_map_pooled():
    ex = get_extractor("aliked-n16")
    assert not any(p.requires_grad for p in ex.parameters()) and not ex.training
    img = _image()
    feats = ex.extract(img)
    assert feats.shape == (128, 240 // GRID_STRIDE, 320 // GRID_STRIDE)
    torch.testing.assert_close(feats.norm(dim=0), torch.ones(30, 40), atol=1e-4, rtol=0)
    # Peer: kornia's full dense map of the same half-resolution image, pooled onto the grid.
    from kornia.feature import ALIKED

    peer = ALIKED(model_name="aliked-n16")
    peer.load_state_dict(torch.load(ex.weights_path, weights_only=True), strict=True)
    peer.eval()
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
    half = F.interpolate(x, scale_factor=0.5, mode="bilinear", antialias=True)
    with torch.inference_mode():
        dense, _ = peer.extract_dense_map(half)
    ref = F.normalize(F.avg_pool2d(dense, 4), dim=1)[0]
    cos = (ref * feats).sum(0)
    assert float(cos.mean()) > 0.9, float(cos.mean())
    # The fine map is kornia's first level (its dense map's first 32 channels) at half
    # resolution, each pixel's direction, as (H/2, W/2, 32) rows (kornia pads the image its
    # own way, so pixels near the border differ); the grid is extract()'s.
    grid, fine = ex.extract_levels(img)
    torch.testing.assert_close(grid, feats)
    assert ex.fine_stride_px == 2 and fine.shape == (120, 160, ex.fine_channels) == (120, 160, 32)
    torch.testing.assert_close(fine.norm(dim=2), torch.ones(120, 160), atol=1e-4, rtol=0)
    cos = (F.normalize(dense[0, :32], dim=0).permute(1, 2, 0) * fine).sum(2)
    assert float(cos[4:-4, 4:-4].min()) > 0.999 and float(cos.mean()) > 0.97, float(cos.mean())
    # The fine map first and the rest from its state (a tracked frame, then a relocalized
    # one) are the same maps.
    fine_first, state = ex.extract_fine(img)
    torch.testing.assert_close(fine_first, fine)
    torch.testing.assert_close(ex.extract_rest(state), feats)
    # Batch and single-image paths agree; bad images are input errors.
    batch = ex.extract([img, img[::-1].copy()])
    torch.testing.assert_close(batch[0], feats)
    with pytest.raises(InputError, match="multiples of 8"):
        ex.extract(img[:100])
    with pytest.raises(InputError, match="uint8"):
        ex.extract(img.astype(np.float32))


def test_srcloc_selu_is_torchs_to_float32_rounding():
    g = torch.Generator().manual_seed(0)
    x = 4 * torch.randn(2, 16, 24, 32, generator=g)
    x.view(-1)[:6] = torch.tensor([float("nan"), float("inf"), -float("inf"), -100.0, 0.0, -1e-7])
    gate = Selu()
    for layout in (torch.contiguous_format, torch.channels_last):
        got = x.clone(memory_format=layout)
        storage = got.data_ptr()
        with torch.inference_mode():
            out = gate(got)
        assert out.data_ptr() == storage  # in place, as nn.SELU(inplace=True)
        torch.testing.assert_close(out, F.selu(x), atol=1e-6, rtol=3e-7, equal_nan=True)
    # What the kernel cannot take runs torch's: autograd, bf16, a strided slice.
    leaf = x[:, :, 8:, 8:].clone().requires_grad_(True)
    out = gate(leaf * 1.0)
    out.sum().backward()
    torch.testing.assert_close(leaf.grad, torch.autograd.grad(F.selu(leaf).sum(), leaf)[0])
    torch.testing.assert_close(gate(x.bfloat16()), F.selu(x.bfloat16()), equal_nan=True)
    strided = x.clone()[..., ::2]
    torch.testing.assert_close(gate(strided), F.selu(x[..., ::2]), equal_nan=True)
    # The binding's own checks name the argument.
    with pytest.raises(InputError, match="^values: must be C-contiguous"):
        _core.selu_(np.zeros((4, 4), np.float32)[:, ::2], 1)
    with pytest.raises(InputError, match="^values: must be a float32"):
        _core.selu_(np.zeros(4), 1)
    read_only = np.zeros(4, np.float32)
    read_only.flags.writeable = False
    with pytest.raises(InputError, match="^values: must be writeable"):
        _core.selu_(read_only, 1)


def test_aliked_gates_are_srclocs_selu_and_give_torchs_features():
    ex = get_extractor("aliked-n16")
    gates = {id(m.gate) for m in ex.net.modules() if hasattr(m, "gate")}
    assert len(gates) == 1 and isinstance(ex.net.gate, Selu)
    peer = get_extractor("aliked-n16")
    gate = torch.nn.SELU(inplace=True)
    for module in peer.net.modules():
        if hasattr(module, "gate"):
            module.gate = gate
    img = _image(seed=3)
    for got, want in zip(ex.extract_levels(img), peer.extract_levels(img), strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def _fake_superpoint_weights(path, seed=0):
    g = torch.Generator().manual_seed(seed)
    shapes = {"conv1a": (64, 1), "conv1b": (64, 64), "conv2a": (64, 64), "conv2b": (64, 64),
              "conv3a": (128, 64), "conv3b": (128, 128), "conv4a": (128, 128),
              "conv4b": (128, 128), "convPa": (256, 128), "convDa": (256, 128)}  # fmt: skip
    state = {}
    for name, (co, ci) in shapes.items():
        state[f"{name}.weight"] = 0.1 * torch.randn(co, ci, 3, 3, generator=g)
        state[f"{name}.bias"] = torch.zeros(co)
    state["convPb.weight"] = torch.randn(65, 256, 1, 1, generator=g)
    state["convPb.bias"] = torch.zeros(65)
    state["convDb.weight"] = torch.randn(256, 256, 1, 1, generator=g)
    state["convDb.bias"] = torch.zeros(256)
    torch.save(state, path)
    return state


def test_superpoint_loads_magic_leap_layout(tmp_path):
    state = _fake_superpoint_weights(tmp_path / "sp.pth")
    ex = get_extractor("superpoint", tmp_path / "sp.pth")
    assert isinstance(ex, SuperPointExtractor)
    img = _image()
    feats = ex.extract(img)
    assert feats.shape == (256, 30, 40)
    # Reference: the Magic Leap forward written out with functional convs.
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
    x = (x * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)

    def c(x, n, pad=1):
        return F.conv2d(x, state[f"{n}.weight"], state[f"{n}.bias"], padding=pad)

    for a, b in (("conv1a", "conv1b"), ("conv2a", "conv2b"), ("conv3a", "conv3b")):
        x = F.max_pool2d(F.relu(c(F.relu(c(x, a)), b)), 2)
    x = F.relu(c(F.relu(c(x, "conv4a")), "conv4b"))
    ref = F.normalize(c(F.relu(c(x, "convDa")), "convDb", pad=0), dim=1)[0]
    torch.testing.assert_close(feats, ref, atol=1e-4, rtol=1e-4)
    del state["convDb.bias"]
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ModelFileError, match="superpoint_v1.pth layout"):
        get_extractor("superpoint", tmp_path / "bad.pth")
