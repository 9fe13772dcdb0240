"""srcloc.distributed on a real Ray: a local Ray on this machine, and a cluster started with
`ray start` (loopback only). Small scenes and a small MapConfig keep it to minutes."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from conftest import tiny_map_config, write_frames_folder
from srcloc.cli import main
from srcloc.data import few_shot
from srcloc.data.synthetic import DEFAULT_K, make_frames
from srcloc.distributed import map_scenes
from srcloc.errors import InputError
from srcloc.localize import LocalizeConfig
from srcloc.mapping import MapConfig, map_scene
from srcloc.scene_model import SceneModel
from srcloc.specs import expand_specs, open_dataset

SIZE = (240, 320)
K_HALF = np.diag([0.5, 0.5, 1.0]) @ DEFAULT_K
CFG = MapConfig(**tiny_map_config(32, 30, 4, 16, eval_every=10, aug_views=0, seed=3))
SHOTS = 4  # of 6 frames: the other 2 are the queries of eval-many


@pytest.fixture(scope="module", autouse=True)
def _ray_installed():
    if importlib.util.find_spec("ray") is None:
        pytest.fail("Ray is not installed: pip install 'srcloc[distributed]'", pytrace=False)


@pytest.fixture(scope="module")
def rooms(tmp_path_factory) -> list[str]:
    """Specs of two small rendered rooms ("frames" folders of 6 frames)."""
    root = tmp_path_factory.mktemp("rooms")
    specs = []
    for seed in (1, 2):
        frames = make_frames(6, seed=seed, size=SIZE, K=K_HALF)
        specs.append(f"frames:{write_frames_folder(root / f'room{seed}', frames)}")
    return specs


@pytest.fixture(scope="module")
def mapped(rooms, tmp_path_factory):
    """Both rooms and a bad spec mapped on a local Ray; the first task's worker is killed."""
    tmp = tmp_path_factory.mktemp("mapped")
    marker = tmp / "killed-once"
    os.environ["SRCLOC_TEST_FAIL_FIRST_ATTEMPT"] = str(marker)  # the local Ray inherits it
    try:
        rows = map_scenes(
            [*rooms, f"frames:{tmp / 'nowhere'}"],
            CFG,
            tmp / "models",
            cpus_per_scene=1,
            shots=SHOTS,
            progress=False,
        )
    finally:
        del os.environ["SRCLOC_TEST_FAIL_FIRST_ATTEMPT"]
    return rows, tmp / "models", marker


def test_bad_scene_fails_alone_and_a_killed_worker_is_retried(mapped):
    rows, out, marker = mapped
    assert marker.exists()  # one worker did die mid-task ...
    assert [(r.scene, r.status) for r in rows] == [
        ("room1", "mapped"),
        ("room2", "mapped"),
        ("nowhere", "failed"),
    ]  # ... and its scene was retried and completed
    assert "nowhere" in rows[2].error and "\n" not in rows[2].error
    for r in rows[:2]:
        model = SceneModel.load(out / f"{r.scene}.srcloc")
        assert r.frames == SHOTS == model.info["n_frames"]
        assert r.mapping_s > 0 and r.size_mb > 0
        assert r.holdout_leaf_accuracy == model.info["holdout_leaf_accuracy"]
    # Nothing else in the folder: no temp files, no model for the bad scene.
    names = sorted(p.name for p in out.iterdir())
    assert names == ["room1.srcloc", "room2.srcloc", "summary.csv", "summary.json"]
    summary = json.loads((out / "summary.json").read_text())["scenes"]
    assert summary == [dataclasses.asdict(r) for r in rows]
    csv_lines = (out / "summary.csv").read_text().splitlines()
    assert csv_lines[0].startswith("scene,spec,status,frames,mapping_s,holdout_leaf_accuracy")
    assert len(csv_lines) == 4


def test_ray_gives_the_in_process_model(mapped, rooms):
    _, out, _ = mapped
    frames = few_shot(open_dataset(rooms[0]).train, SHOTS)
    local = map_scene(frames, dataclasses.replace(CFG, num_threads=1, progress=False))
    remote = SceneModel.load(out / "room1.srcloc")
    assert local.classifier_state.keys() == remote.classifier_state.keys()
    for k, v in local.classifier_state.items():
        assert torch.equal(v, remote.classifier_state[k]), k
    assert local.tree_bytes == remote.tree_bytes
    query = open_dataset(rooms[0]).test[-1]  # not a mapping frame
    # Every pose found, however confident: these tiny test models are not meant to be trusted.
    every = LocalizeConfig(min_confidence=0.0)
    a = local.localize(query.image, query.K, every)
    b = remote.localize(query.image, query.K, every)
    assert a.cam_to_world is not None and np.array_equal(a.cam_to_world, b.cam_to_world)


def test_resume_skips_good_models_and_force_or_damage_maps_again(mapped, rooms, tmp_path):
    _, out, _ = mapped
    for name in ("room1.srcloc", "room2.srcloc"):
        (tmp_path / name).write_bytes((out / name).read_bytes())
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.srcloc")}
    rows = map_scenes(rooms, CFG, tmp_path, cpus_per_scene=1, shots=SHOTS, progress=False)
    assert [r.status for r in rows] == ["skipped", "skipped"]
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.srcloc")} == before
    assert rows[0].mapping_s > 0 and rows[0].frames == SHOTS  # read back from the model

    (tmp_path / "room2.srcloc").write_bytes(b"half a model")  # damaged: mapped again
    rows = map_scenes(
        rooms[:1], CFG, tmp_path, cpus_per_scene=1, shots=SHOTS, force=True, progress=False
    )
    assert [r.status for r in rows] == ["mapped"]
    assert (tmp_path / "room1.srcloc").stat().st_mtime_ns != before["room1.srcloc"]
    rows = map_scenes(rooms, CFG, tmp_path, cpus_per_scene=1, shots=SHOTS, progress=False)
    assert [r.status for r in rows] == ["skipped", "mapped"]
    SceneModel.load(tmp_path / "room2.srcloc")
    # Mapped again, the same model (deterministic for the seed).
    again = SceneModel.load(tmp_path / "room1.srcloc").classifier_state
    first = SceneModel.load(out / "room1.srcloc").classifier_state
    assert all(torch.equal(v, first[k]) for k, v in again.items())


def test_eval_many_reports_each_scene(mapped, rooms, tmp_path, capsys):
    _, out, _ = mapped
    missing = f"frames:{Path(rooms[0]).parent / 'room3'}"
    code = main(["eval-many", str(out), *rooms, missing, "-o", str(tmp_path), "--seed", "1"])
    assert code == 1  # room3 has no model
    summary = json.loads((tmp_path / "summary.json").read_text())["scenes"]
    assert [(s["scene"], s["status"]) for s in summary] == [
        ("room1", "evaluated"),
        ("room2", "evaluated"),
        ("room3", "failed"),
    ]
    assert "room3.srcloc: no such model file" in summary[2]["error"]
    for s in summary[:2]:
        assert s["queries"] == 2  # the 6 frames less the 4 mapping frames
        report = json.loads((tmp_path / s["scene"] / "report.json").read_text())
        assert len(report["frames"]) == 2
        assert (tmp_path / s["scene"] / "report.csv").is_file()
    printed = capsys.readouterr()
    assert "median_t_cm" in printed.out and "1 scene(s) failed: room3" in printed.err


def test_bad_arguments_are_one_line_errors(rooms, tmp_path):
    with pytest.raises(InputError, match="cpus_per_scene: must be >= 1"):
        map_scenes(rooms, CFG, tmp_path, cpus_per_scene=0)
    with pytest.raises(InputError, match="both name 'room1'"):
        map_scenes([rooms[0], rooms[0] + "/"], CFG, tmp_path)
    with pytest.raises(InputError, match="dataset spec 'nonsense:x'"):
        map_scenes(["nonsense:x"], CFG, tmp_path)


def test_a_root_spec_means_every_scene_under_it(tmp_path):
    for scene in ("chess", "fire"):
        (tmp_path / "7s" / scene).mkdir(parents=True)
        (tmp_path / "7s" / scene / "TrainSplit.txt").write_text("sequence1\n")
        (tmp_path / "12s" / scene / "data").mkdir(parents=True)
    (tmp_path / "7s" / "not-a-scene").mkdir()
    assert expand_specs([f"7scenes:{tmp_path / '7s'}", f"12scenes:{tmp_path / '12s'}"]) == [
        f"7scenes:{tmp_path / '7s' / 'chess'}",
        f"7scenes:{tmp_path / '7s' / 'fire'}",
        f"12scenes:{tmp_path / '12s' / 'chess'}",
        f"12scenes:{tmp_path / '12s' / 'fire'}",
    ]
    one = f"7scenes:{tmp_path / '7s' / 'chess'}"
    assert expand_specs([one, "synthetic:4"]) == [one, "synthetic:4"]


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    # Without the loopback flag a local Ray in this process may have left in os.environ.
    env = {k: v for k, v in os.environ.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
    return subprocess.Popen(
        [sys.executable, "-m", "srcloc.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**env, "RAY_USAGE_STATS_ENABLED": "0"},
        **kwargs,
    )


def test_ctrl_c_cancels_the_tasks_and_leaves_no_files(rooms, tmp_path):
    out = tmp_path / "models"
    # The default 1200 steps: far longer than the wait below, so the tasks are mid-mapping.
    proc = _cli("map-many", *rooms, "-o", str(out), "--cpus-per-scene", "1")
    try:
        time.sleep(20)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "srcloc map-many: interrupted" in err
    assert list(out.iterdir()) == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_addresses(port: int) -> list[str]:
    """Local addresses of the TCP sockets listening on ``port`` (``ss``, iproute2)."""
    out = subprocess.run(
        ["ss", "-Hltn", f"sport = :{port}"], capture_output=True, text=True, check=True
    ).stdout
    return [line.split()[3].rsplit(":", 1)[0] for line in out.splitlines() if line.strip()]


def test_map_many_joins_a_cluster_started_with_ray_start(rooms, tmp_path):
    # A cluster started with `ray start` and joined with --address. Ray 2.61 binds a
    # cluster's servers to every interface unless the loopback flag is set, and with that
    # flag it refuses a second node: so the cluster is one head, on loopback only.
    ray = str(Path(sys.executable).with_name("ray"))
    port = _free_port()
    cmd = [ray, "start", "--head", f"--port={port}", "--num-cpus=2", "--block"]
    cmd += ["--include-dashboard=false", "--disable-usage-stats"]
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
    log = tmp_path / "head.log"
    with open(log, "w") as out:  # the child keeps its own copy of the descriptor
        # Its own process group: stopped by that group's id, whatever it started.
        head = subprocess.Popen(cmd, stdout=out, stderr=out, start_new_session=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while not _listening_addresses(port):
            assert head.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(1)
        listening = _listening_addresses(port)
        assert all("127.0.0.1" in a for a in listening), listening  # loopback only
        out = tmp_path / "models"
        proc = _cli(
            "map-many", *rooms, "-o", str(out), "--address", f"127.0.0.1:{port}",
            "--cpus-per-scene", "1", "--steps", "10", "--shots", str(SHOTS),
        )  # fmt: skip
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        summary = json.loads((out / "summary.json").read_text())["scenes"]
        assert [s["status"] for s in summary] == ["mapped", "mapped"]
        for s in summary:
            SceneModel.load(out / f"{s['scene']}.srcloc")
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
