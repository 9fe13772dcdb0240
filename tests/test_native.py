"""The native query path (issue #20): `srcloc export` of the mapped SUN3D scene, read back in
Python, localized by the Rust crate (`crates/srcloc_native`, its example `localize_images`)
and by the C program `examples/c/localize_images.c` — each in its own process, without
Python — against the Python path and the ground truth.

The export's classifier is float32, so the Python path it must equal is
`LocalizeConfig(bf16=False)`; the default bf16 path is compared in the bench
(`benches/native_localize.py`) and docs/measurements.md ("Native query path").
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pytest

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from _native_example import localize_images
from srcloc.confidence import SPREAD_BLOCKS
from srcloc.errors import ModelFileError
from srcloc.evaluation import pose_errors_cm_deg
from srcloc.export import (
    EXPORT_FORMAT_VERSION,
    export_model,
    read_export,
    write_query_files,
)
from srcloc.localize import LocalizeConfig

ROOT = Path(__file__).resolve().parent.parent
# Parity: the same model, the same float32 networks, the same RANSAC seed.
PARITY_CM, PARITY_DEG = 0.1, 0.05


@pytest.fixture(scope="module")
def native(sun3d_mapped, tmp_path_factory):
    """(frames, model, export folder, query folder, localize_images binary, its env)."""
    frames, model = sun3d_mapped
    tmp = tmp_path_factory.mktemp("native")
    export_model(model, tmp / "scene.srcnative")
    queries = [f for i, f in enumerate(frames) if i % 5]
    write_query_files(queries, tmp / "queries")
    binary, env = localize_images()
    return frames, model, tmp / "scene.srcnative", tmp / "queries", binary, env


def _localize_native(native, names, *args):
    """The native example's JSON lines for the queries `names` (PPM files of the query
    folder) after its arguments `args`, which may name inputs of their own."""
    _, _, export, queries, binary, env = native
    result = subprocess.run(
        [str(binary), str(export), *args, *(str(queries / f"{n}.ppm") for n in names)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in result.stdout.splitlines()]


def test_the_export_holds_the_model(native):
    _, model, export, _, _, _ = native
    read = read_export(export)
    assert read.manifest["format_version"] == EXPORT_FORMAT_VERSION
    assert read.manifest["image_size"] == list(model.info["image_size"])
    np.testing.assert_array_equal(read.arrays["leaf_id_table"], model.leaf_id_table)
    np.testing.assert_array_equal(read.arrays["leaf_candidates"], model.leaf_candidates)
    np.testing.assert_array_equal(read.arrays["bank_codes"], model.bank.codes_MK.numpy())
    np.testing.assert_array_equal(read.arrays["bank_points"], model.bank.points_M3)
    np.testing.assert_array_equal(read.arrays["bank_leaf_starts"], model.bank.leaf_starts)
    np.testing.assert_array_equal(read.arrays["bank_fine"], model.bank.fine_codes_MC.numpy())
    assert set(read.manifest["files"]) >= {"extractor.onnx", "fine.onnx", "classifier.onnx"}


def test_the_graphs_compute_what_the_modules_do(native):
    import onnxruntime

    frames, model, export, _, _, _ = native
    image = np.asarray(frames[1].image)
    localizer = model.localizer()
    features, fine = localizer.extractor.extract_levels(image)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 2
    extractor = onnxruntime.InferenceSession(str(export / "extractor.onnx"), options)
    onnx_features, onnx_fine = extractor.run(None, {"image_HW3": image})
    np.testing.assert_allclose(onnx_features, features.numpy(), atol=1e-5)
    assert read_export(export).manifest["fine_stride_px"] == model.bank.fine_stride_px == 2
    np.testing.assert_allclose(onnx_fine, fine.numpy(), atol=1e-4)
    # The tracked step's graph: the same fine map, without the rest of the extractor.
    (fine_alone,) = onnxruntime.InferenceSession(str(export / "fine.onnx"), options).run(
        None, {"image_HW3": image}
    )
    np.testing.assert_allclose(fine_alone, fine.numpy(), atol=1e-4)
    classifier = onnxruntime.InferenceSession(str(export / "classifier.onnx"), options)
    leaf, prob = classifier.run(None, {"features_CHW": features.numpy()})
    leaf_BHW, prob_BHW, _ = localizer.classifier.predict(features[None], model.leaf_id_table)
    # Float32 both: a leaf may differ only where two children tie to rounding.
    assert np.mean(leaf == leaf_BHW[0].numpy().ravel()) > 0.999
    np.testing.assert_allclose(prob, prob_BHW[0].numpy().ravel(), atol=1e-4)


# The native --projected mode and LocalizeConfig.match_projected.
PROJECTED_MODES = {"never": False, "always": True, "rescue": None}


@pytest.mark.parametrize("projected", list(PROJECTED_MODES))
def test_native_poses_equal_the_python_float32_path(native, projected):
    # The rescue runs with min_confidence 1 on both sides, so that the match refinement's
    # confidence (a logistic's, below 1) falls short of it and the projected match runs, as
    # it would on a hard view.
    frames, model, _, _, _, _ = native
    queries = [f for i, f in enumerate(frames) if i % 5][::10]
    if projected != "never":
        queries = queries[:2]  # the projected match makes each query slower
    min_confidence = 1.0 if projected == "rescue" else LocalizeConfig().min_confidence
    found = _localize_native(
        native,
        [f.name for f in queries],
        "--intrinsics",
        str(native[3] / f"{queries[0].name}.K.txt"),
        "--threads",
        "2",
        "--projected",
        projected,
        "--min-confidence",
        str(min_confidence),
    )
    cfg = LocalizeConfig(
        num_threads=2,
        bf16=False,
        match_projected=PROJECTED_MODES[projected],
        min_confidence=min_confidence,
    )
    ran = []
    for frame, rust in zip(queries, found, strict=True):
        np.testing.assert_array_equal(frame.K, queries[0].K)
        python = model.localize(frame.image, frame.K, cfg)
        assert rust["estimated_cam_to_world"] is not None, frame.name
        assert python.estimated_cam_to_world is not None, frame.name
        apart_cm, apart_deg = pose_errors_cm_deg(
            np.array(rust["estimated_cam_to_world"]), python.estimated_cam_to_world
        )
        assert apart_cm < PARITY_CM and apart_deg < PARITY_DEG, (frame.name, apart_cm, apart_deg)
        assert abs(rust["confidence"] - python.confidence) < 1e-3, frame.name
        assert rust["found"] == python.found, frame.name
        assert rust["intrinsics_suspect"] == python.intrinsics_suspect, frame.name
        # The evidence itself, so that parity holds whatever the calibrations weigh.
        for key, value in python.evidence.items():
            if key.endswith("_similarity"):
                tolerance = 1e-3
            elif key.endswith("_spread"):
                tolerance = 1.001 / np.prod(SPREAD_BLOCKS)  # one block, where a near tie flips
            elif key == "principal_offset":
                tolerance = 0.005  # of the image diagonal: 4 px at 640 x 480
            else:
                tolerance = 0.01 * value  # counts: as many, to a near tie's rounding
            assert abs(rust["evidence"][key] - value) <= tolerance, (frame.name, key)
        ran.append(python.evidence["projected_pixels"] > 0)
        assert (rust["evidence"]["projected_pixels"] > 0) == ran[-1], frame.name
        if ran[-1]:
            # The inliers are the projected match's: as many, to a near tie's rounding.
            assert abs(rust["n_inliers"] - python.n_inliers) <= 0.01 * python.n_inliers
    if projected == "never":
        assert not any(ran), ran
    elif projected == "always":
        assert all(ran), ran
    else:
        assert any(ran), "the rescue ran on no query"


@pytest.mark.parametrize("projected", list(PROJECTED_MODES))
def test_the_same_network_outputs_give_the_same_pose_bit_for_bit(native, projected, tmp_path):
    # Python's torch outputs fed to both query paths: the Python `_core.localize_grid` on the
    # SceneModel's arrays, and the native `Localizer::localize_outputs` on the export's.
    # One query core, so that the poses, inliers, evidence and confidence are equal exactly.
    from srcloc import _core

    frames, model, _, _, _, _ = native
    localizer = model.localizer()
    cfg = LocalizeConfig(num_threads=2, bf16=False, match_projected=PROJECTED_MODES[projected])
    queries = [f for i, f in enumerate(frames) if i % 5][::13]
    pythons = []
    for frame in queries:
        features = localizer.extractor.extract(np.asarray(frame.image))
        leaf, prob = localizer.leaves(features, cfg)
        prefix = tmp_path / frame.name
        features.numpy().astype("<f4").tofile(f"{prefix}.features_CHW.f32")
        leaf.astype("<i8").tofile(f"{prefix}.leaf_N.i64")
        prob.astype("<f4").tofile(f"{prefix}.prob_N.f32")
        pythons.append(
            _core.localize_grid(localizer.scene, features.numpy(), leaf, prob, frame.K, cfg)
        )
    (tmp_path / "K.txt").write_text(" ".join(repr(float(v)) for v in queries[0].K.ravel()))
    natives = _localize_native(
        native,
        [],
        "--network-outputs",
        "--intrinsics",
        str(tmp_path / "K.txt"),
        "--threads",
        "2",
        "--projected",
        projected,
        *(str(tmp_path / f.name) for f in queries),
    )
    for frame, python, rust in zip(queries, pythons, natives, strict=True):
        np.testing.assert_array_equal(frame.K, queries[0].K)
        assert python["estimated_cam_to_world"] is not None, frame.name
        np.testing.assert_array_equal(
            rust["estimated_cam_to_world"], python["estimated_cam_to_world"]
        )
        np.testing.assert_array_equal(np.array(rust["inliers"], bool), python["inliers"])
        assert rust["evidence"] == python["evidence"], frame.name
        assert rust["confidence"] == python["confidence"], frame.name
        assert rust["score"] == python["score"], frame.name


def test_a_tracked_frame_is_the_same_pose_in_rust(native, tmp_path):
    # query_core::track from one prior (the Python pose of a frame two before the query): on
    # the same torch fine map the Python `_core.track_fine` and the native
    # `Localizer::track_outputs` agree bit for bit, and from the image the native
    # `track_with` agrees with `Localizer.track_fine` to the parity.
    from srcloc import _core

    frames, model, _, queries, _, _ = native
    localizer = model.localizer()
    cfg = LocalizeConfig(num_threads=2, bf16=False)
    before, query = frames[11], frames[13]
    prior = model.localize(before.image, before.K, cfg).cam_to_world
    np.savetxt(tmp_path / "prior.txt", prior.reshape(1, 16))
    fine, _ = localizer.extractor.extract_fine(query.image)
    prefix = tmp_path / query.name
    fine.numpy().astype("<f4").tofile(f"{prefix}.fine_HWC.f32")
    stride = localizer.extractor.fine_stride_px
    python = _core.track_fine(localizer.scene, fine.numpy(), stride, query.K, cfg, prior)
    common = ("--intrinsics", str(queries / f"{query.name}.K.txt"), "--threads", "2")
    common += ("--prior", str(tmp_path / "prior.txt"))
    (rust,) = _localize_native(native, [], "--network-outputs", *common, str(prefix))
    assert python["cam_to_world"] is not None
    np.testing.assert_array_equal(rust["estimated_cam_to_world"], python["estimated_cam_to_world"])
    assert rust["evidence"] == python["evidence"]
    assert rust["confidence"] == python["confidence"]
    assert python["evidence"]["track_points"] > 0
    assert rust["timings_ms"]["ransac"] == 0.0
    (rust,) = _localize_native(native, [query.name], *common)
    tracked = localizer.track_fine(fine, query.K, cfg, 0.0, prior)
    assert rust["found"] and tracked.found and tracked.tracked
    apart_cm, apart_deg = pose_errors_cm_deg(np.array(rust["cam_to_world"]), tracked.cam_to_world)
    assert apart_cm < PARITY_CM and apart_deg < PARITY_DEG
    assert rust["timings_ms"]["classifier"] == 0.0
    # An export of format 3 has no fine.onnx: it tracks on the whole extractor's fine map,
    # the same map to float rounding, so the same pose to the parity.
    _, _, export, _, _, _ = native
    older = tmp_path / "format-3.srcnative"
    shutil.copytree(export, older)
    (older / "fine.onnx").unlink()
    manifest = json.loads((older / "manifest.json").read_text())
    del manifest["files"]["fine.onnx"]
    manifest["format_version"] = 3
    (older / "manifest.json").write_text(json.dumps(manifest))
    (old,) = _localize_native((*native[:2], older, *native[3:]), [query.name], *common)
    assert old["found"]
    apart_cm, apart_deg = pose_errors_cm_deg(np.array(old["cam_to_world"]), tracked.cam_to_world)
    assert apart_cm < PARITY_CM and apart_deg < PARITY_DEG


def test_a_query_of_another_size_is_resized_as_python_does(native, tmp_path):
    # 2x larger (INTER_AREA, whole ratio), 0.8x (INTER_AREA, fractional weights) and 2x
    # smaller (INTER_LINEAR up): the pose equals Python's resize + localize. Without the
    # feature-metric refinement: on the blurred up-sampled image it moves the pose by
    # ~0.6 cm between two resizes one grey level apart (issue #32's closing note), which
    # would hide what this checks, the resize.
    frames, model, export, _, binary, env = native
    frame = frames[1]
    for h, w in [(960, 1280), (600, 800), (240, 320)]:
        sx, sy = w / 640, h / 480
        scale = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
        query = type("Query", (), {})()
        query.image = cv2.resize(np.asarray(frame.image), (w, h), interpolation=cv2.INTER_AREA)
        query.K, query.cam_to_world, query.name = scale @ frame.K, None, f"q{h}x{w}"
        (ppm,) = write_query_files([query], tmp_path)
        result = subprocess.run(
            [
                str(binary),
                str(export),
                "--intrinsics",
                str(tmp_path / f"{query.name}.K.txt"),
                "--threads",
                "2",
                "--no-featuremetric",
                str(ppm),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
            check=True,
        )
        rust = json.loads(result.stdout)
        cfg = LocalizeConfig(num_threads=2, bf16=False, featuremetric=False)
        python = model.localize(query.image, query.K, cfg)
        apart_cm, apart_deg = pose_errors_cm_deg(
            np.array(rust["estimated_cam_to_world"]), python.estimated_cam_to_world
        )
        assert apart_cm < PARITY_CM and apart_deg < PARITY_DEG, (query.name, apart_cm, apart_deg)


def test_native_defaults_are_localize_configs(native):
    binary, env = native[4], native[5]
    result = subprocess.run([str(binary), "--defaults"], capture_output=True, text=True, env=env)
    native_defaults = json.loads(result.stdout)
    python_defaults = asdict(LocalizeConfig())
    python_defaults.pop("bf16")  # the export's classifier is float32
    assert native_defaults == python_defaults


def test_a_broken_export_is_one_line_in_python_and_rust(native, tmp_path):
    _, _, export, queries, binary, env = native
    names = sorted(p.name for p in queries.glob("*.ppm"))[:1]

    k_file = tmp_path / "K.txt"  # --intrinsics is read before the export is opened
    shutil.copy(queries / names[0].replace(".ppm", ".K.txt"), k_file)

    def both_fail(folder: Path, expected: str) -> None:
        with pytest.raises(ModelFileError, match=re.escape(expected)) as python:
            read_export(folder)
        assert "\n" not in str(python.value)
        result = subprocess.run(
            [
                str(binary),
                str(folder),
                "--intrinsics",
                str(k_file),
                *(str(queries / n) for n in names),
            ],
            capture_output=True,
            text=True,
            env=env,
        )
        assert result.returncode == 1
        assert len(result.stderr.splitlines()) == 1 and expected in result.stderr, result.stderr

    broken = tmp_path / "broken.srcnative"
    shutil.copytree(export, broken)
    onnx = broken / "classifier.onnx"
    data = onnx.read_bytes()
    onnx.write_bytes(data[: len(data) // 2])
    both_fail(broken, "(truncated?)")
    onnx.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    both_fail(broken, "classifier.onnx is corrupt (sha256 mismatch)")
    onnx.write_bytes(data)
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["format_version"] = EXPORT_FORMAT_VERSION + 1
    (broken / "manifest.json").write_text(json.dumps(manifest))
    both_fail(broken, f"export format version {EXPORT_FORMAT_VERSION + 1} is newer")
    (broken / "manifest.json").unlink()
    both_fail(broken, "not a srcloc native export")


def test_exporting_again_replaces_the_export_whole(native, tmp_path):
    _, model, export, _, _, _ = native
    target = tmp_path / "scene.srcnative"
    shutil.copytree(export, target)
    (target / "classifier.onnx").write_bytes(b"stale")
    export_model(model, target)
    read_export(target)  # every checksum holds: nothing of the old folder is left
    assert [p.name for p in tmp_path.iterdir()] == ["scene.srcnative"]


def test_the_c_program_localizes_sun3d_queries_within_2cm_1deg(native):
    # Compiled against the static and the shared library and with AddressSanitizer, run
    # without Python in its process; it checks each pose against the ground truth itself.
    frames, _, export, queries, _, env = native
    names = [f.name for i, f in enumerate(frames) if i % 5][:6]
    result = subprocess.run(
        ["bash", str(ROOT / "examples" / "c" / "run_native.sh"), str(export), str(queries), *names],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.splitlines().count("OK") == 3, result.stdout
