"""CLI smoke tests through subprocess: bad arguments and corrupt inputs give one-line errors."""

import subprocess

import pytest

from conftest import SUN3D_FRAGMENT1, run_cli

SUN3D = str(SUN3D_FRAGMENT1)


def _one_line_error(result: subprocess.CompletedProcess, code: int, *fragments: str) -> None:
    assert result.returncode == code, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr  # no traceback
    for fragment in fragments:
        assert fragment in lines[0]


def test_unknown_dataset_kind(tmp_path):
    result = run_cli("map", "nonsense:foo", "-o", str(tmp_path / "m.srcloc"))
    _one_line_error(
        result,
        1,
        "dataset spec 'nonsense:foo'",
        "frames:DIR",
        "colmap:DIR",
        "nerfstudio:FILE",
        "scannet:DIR",
        "tum:DIR",
    )
    assert not (tmp_path / "m.srcloc").exists()


def test_missing_frames_folder(tmp_path):
    result = run_cli("map", f"frames:{tmp_path / 'nowhere'}", "-o", str(tmp_path / "m.srcloc"))
    _one_line_error(result, 1, "nowhere", "not a folder")


def test_missing_and_corrupt_model_files(tmp_path):
    _one_line_error(
        run_cli("eval", str(tmp_path / "none.srcloc"), "synthetic"), 1, "no such model file"
    )
    corrupt = tmp_path / "corrupt.srcloc"
    corrupt.write_bytes(b"PK\x03\x04 this is not a model")
    _one_line_error(run_cli("eval", str(corrupt), "synthetic"), 1, str(corrupt))


def test_localize_checks_images_before_loading_the_model(tmp_path):
    k_file = tmp_path / "K.txt"
    k_file.write_text("525 0 320\n0 525 240\n0 0 1\n")
    result = run_cli(
        "localize",
        str(tmp_path / "none.srcloc"),
        str(tmp_path / "missing.png"),
        "--intrinsics",
        str(k_file),
    )
    _one_line_error(result, 1, "missing.png", "not an image")


def test_bad_thread_count(tmp_path):
    result = run_cli("map", f"frames:{SUN3D}", "--threads", "0", "-o", str(tmp_path / "m.srcloc"))
    _one_line_error(result, 1, "--threads")


@pytest.mark.parametrize("args", [["map"], ["localize", "m.srcloc"], ["eval"]])
def test_missing_arguments_are_usage_errors(args):
    result = run_cli(*args)
    assert result.returncode == 2
    assert "usage: srcloc" in result.stderr


def test_localize_requires_intrinsics(tmp_path):
    result = run_cli("localize", "m.srcloc", "q.png")
    assert result.returncode == 2
    assert "--intrinsics" in result.stderr


def test_bench_rejects_a_bad_thread_count():
    _one_line_error(run_cli("bench", "--threads", "0"), 1, "--threads")


def test_bench_mapping_rejects_too_few_frames():
    _one_line_error(run_cli("bench", "mapping", "--frames", "1"), 1, "--frames")


@pytest.mark.parametrize(
    "command",
    [["map", "synthetic"], ["update", "m.srcloc", "synthetic"], ["pretrain", "synthetic:1"]],
)
def test_a_missing_output_folder_is_one_line_before_any_work(command, tmp_path):
    missing = tmp_path / "no such folder" / "out.srcloc"
    _one_line_error(run_cli(*command, "-o", str(missing)), 1, "-o", "does not exist")


def test_bench_sequence_rejects_too_short_a_video():
    _one_line_error(run_cli("bench", "sequence", "--queries", "3"), 1, "--queries")


def test_bench_mapping_with_a_missing_folder(tmp_path):
    # The folder is read before any mapping starts, so this fails at once.
    result = run_cli("bench", "mapping", "--data", str(tmp_path / "nowhere"), "--frames", "2")
    _one_line_error(result, 1, "nowhere", "not a folder")


def test_demo_with_a_missing_folder(tmp_path):
    result = run_cli("demo", "--data", str(tmp_path / "nowhere"), "-o", str(tmp_path / "out"))
    _one_line_error(result, 1, "nowhere", "not a folder")


def test_extractor_study_ranks_the_shipped_weights_above_random_ones():
    """docs/design.md §5's measurement on the SUN3D sample: with the pretrained ALIKED weights a
    grid descriptor's nearest neighbour 10 frames later is the same 3D spot far more often
    than with random weights (measured values: docs/measurements.md, "Extractor")."""
    import json

    result = run_cli("--json", "extractor-study", SUN3D, "--gaps", "10", "--pairs", "2")
    assert result.returncode == 0, result.stderr
    rows = {r["extractor"]: r for r in json.loads(result.stdout)["rows"]}
    trained, random = rows["aliked-n16"], rows["aliked-n16-random"]
    assert trained["cells"] == random["cells"] > 1000
    assert trained["precision"] > 0.7
    assert trained["precision"] > random["precision"] + 0.15


def test_extractor_study_with_too_large_a_gap():
    _one_line_error(run_cli("extractor-study", SUN3D, "--gaps", "99"), 1, "gaps", "99 apart")


def test_bench_viewpoints_and_temporal_say_which_data_they_take(tmp_path):
    _one_line_error(run_cli("bench", "viewpoints", "--data", SUN3D), 1, "--data", "--seeds")
    _one_line_error(run_cli("bench", "temporal"), 1, "--data", "frames")
    result = run_cli("bench", "temporal", "--data", str(tmp_path / "nowhere"))
    _one_line_error(result, 1, "nowhere", "not a folder")
    _one_line_error(run_cli("bench", "viewpoints", "--queries", "0"), 1, "--queries")
    _one_line_error(run_cli("bench", "temporal", "--degrade", "both"), 1, "--degrade")


def test_the_outdoor_scene_options_fail_in_one_line_before_any_work(tmp_path):
    out = str(tmp_path / "out")
    _one_line_error(
        run_cli("demo", "--scene", "outdoor", "--data", SUN3D, "-o", out), 1, "--scene", "--data"
    )
    result = run_cli("bench", "viewpoints", "--scene", "outdoor", "--degrade", "both")
    _one_line_error(result, 1, "degrade", "rendered")
    _one_line_error(run_cli("bench", "mapping", "--scene", "outdoor"), 1, "--scene", "viewpoints")
