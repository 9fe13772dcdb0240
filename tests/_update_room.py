"""The small room of tests/test_update.py, which benches/studies/update_study.py
(``--small-room``) measures too: one definition, so that the study's numbers are the
test's setting. It imports no pytest or conftest, so that the study can import it."""

from __future__ import annotations

import numpy as np

from srcloc.data import synthetic
from srcloc.data.frame import Frame
from srcloc.data.synthetic import DEFAULT_K
from srcloc.mapping import MapConfig, UpdateConfig

SIZE = (240, 320)
K_HALF = np.diag([0.5, 0.5, 1.0]) @ DEFAULT_K
N_LOOP = 24  # views around the room's loop: 0..11 map, 13, 15, .., 21 are the update
# A 8 x 8 tree and a 64-wide classifier: trains in seconds on 2 cores.
MAP_CONFIG = MapConfig(
    branching=(8, 8),
    width=64,
    mlp_width=64,
    steps=400,
    batch_size=8,
    crop=(20, 20),
    eval_every=50,
    patience=10,
    aug_views=0,
    novel_views=0,
    num_threads=2,
    progress=False,
)
UPDATE_CONFIG = UpdateConfig(steps=150, num_threads=2, progress=False)


def loop_frames(seed: int = 0) -> list[Frame]:
    """The room's ``N_LOOP`` views around its loop at half resolution."""
    return synthetic.make_frames(N_LOOP, seed=seed, size=SIZE, K=K_HALF)


def between(indices) -> list[Frame]:
    """Views of room 0 halfway between loop views ``i`` and ``i + 1``: never mapped."""
    room = synthetic.scene(0)
    return [
        room.render(room.pose_at((i + 0.5) / N_LOOP, 0), K_HALF, SIZE, name=f"query-{i}")
        for i in indices
    ]


def errors_cm_deg(model, queries) -> np.ndarray:
    """(N, 2) cm / deg of each query's pose (inf without one)."""
    from srcloc.evaluation import pose_errors_cm_deg

    return np.array(
        [
            pose_errors_cm_deg(model.localize(q.image, q.K).cam_to_world, q.cam_to_world)
            for q in queries
        ]
    )


def recall(errors: np.ndarray) -> float:
    """Share of (cm, deg) rows within 5 cm and 5°."""
    return float(np.mean((errors[:, 0] < 5) & (errors[:, 1] < 5)))
