"""`srcloc demo`: map a scene from a few frames, localize the others, show the errors.

Without data it renders a built-in synthetic scene, the room or the outdoor courtyard (no
files, no network); with a real "frames" folder it maps from every 5th frame and queries the
rest.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from srcloc.errors import InputError

SYNTHETIC_MAPPING_FRAMES = 20
SYNTHETIC_QUERY_FRAMES = 60
# Query phases sit between mapping phases without coinciding with any of them.
SYNTHETIC_QUERY_OFFSET = 0.37
REAL_MAPPING_STRIDE = 5
_TITLES = {"room": "synthetic room", "outdoor": "outdoor courtyard"}


@dataclass
class DemoResult:
    report: object  # srcloc.evaluation.Report
    mapping_s: float
    model_bytes: int
    out_dir: Path


def demo_frames(
    data: str | None, seed: int = 0, n_mapping: int | None = None, scene: str = "room"
) -> tuple[list, list]:
    """(mapping frames, query frames) of a synthetic scene (``scene``: "room" or "outdoor")
    or of a real frames folder.

    ``n_mapping``: that many mapping frames (spread over a real sequence, or rendered around
    the scene's loop) instead of the demo's 20 views / every 5th frame; the queries are the
    other frames (the synthetic scene's are rendered between its mapping views).
    """
    if data is None:
        from srcloc.data import synthetic

        mapping = synthetic.make_frames(
            n_mapping or SYNTHETIC_MAPPING_FRAMES, seed=seed, kind=scene
        )
        queries = synthetic.make_frames(
            SYNTHETIC_QUERY_FRAMES, seed=seed, offset=SYNTHETIC_QUERY_OFFSET, kind=scene
        )
        for q in queries:
            q.name = f"query-{q.name}"
        return mapping, queries
    from srcloc.data import few_shot, read_frames

    frames = read_frames(data)
    if n_mapping is not None:
        mapping = few_shot(frames, n_mapping)
    elif len(frames) < 2 * REAL_MAPPING_STRIDE:
        raise InputError(f"--data {data}: needs at least {2 * REAL_MAPPING_STRIDE} frames")
    else:
        mapping = frames[::REAL_MAPPING_STRIDE]
    names = {f.name for f in mapping}
    return mapping, [f for f in frames if f.name not in names]


def run_demo(
    data: str | None = None,
    out_dir: str | Path = "srcloc-demo",
    map_config=None,
    localize_config=None,
    seed: int = 0,
    progress: bool = True,
    scene: str = "room",
) -> DemoResult:
    """Map the demo's scene (``data``, a real frames folder, or the synthetic ``scene``,
    "room" or "outdoor", of ``seed``), localize its queries, and write the model, the
    reports and the cameras' plot to ``out_dir``. ``map_config`` / ``localize_config``
    (None: the defaults) are used as given."""
    from srcloc.data.synthetic import check_kind
    from srcloc.evaluation import evaluate
    from srcloc.mapping import MapConfig, map_scene

    check_kind(scene)
    if data is not None and scene != "room":
        raise InputError(f"--scene: {scene} is a synthetic scene; --data maps the folder's own")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mapping, queries = demo_frames(data, seed, scene=scene)
    t0 = time.perf_counter()
    config = map_config or MapConfig(seed=seed, progress=progress)
    model = map_scene(mapping, config)
    mapping_s = time.perf_counter() - t0
    model_path = out / "scene.srcloc"
    model.save(model_path)
    report = evaluate(model, queries, localize_config, progress=progress)
    report.to_json(out / "report.json")
    report.to_csv(out / "report.csv")
    report.plot_cameras(
        out / "cameras.png",
        queries,
        mapping,
        title=f"srcloc demo: {data or _TITLES[scene]}",
    )
    return DemoResult(report, mapping_s, model_path.stat().st_size, out)
