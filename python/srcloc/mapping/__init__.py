"""Mapping: a few posed RGB-D frames → a :class:`srcloc.SceneModel` (docs/design.md §1 steps 1–5).

One job a module:

- :mod:`~srcloc.mapping.config`: :class:`MapConfig`, the options, validated;
- :mod:`~srcloc.mapping.augment`: augmented copies of a frame that are still valid cameras;
- :mod:`~srcloc.mapping.prepare`: :func:`prepare_scene` fuses, partitions, labels and
  extracts every view once into a :class:`ScenePool`, so a training step costs only the
  classifier;
- :mod:`~srcloc.mapping.train`: :func:`training_step` (the one optimisation step) and
  :func:`train_classifier` (Adam, weight average, early stop on held-out frames);
- :mod:`~srcloc.mapping.reptile`: :func:`reptile`, a meta-learned initialisation over scenes;
- :mod:`~srcloc.mapping.init_file`: reading and writing such initialisations;
- :mod:`~srcloc.mapping.pipeline`: :func:`map_scene`, all of the above end to end;
- :mod:`~srcloc.mapping.update`: :func:`update_scene`, more frames added to a mapped scene.
"""

from srcloc.mapping.augment import augment_frame
from srcloc.mapping.config import MapConfig
from srcloc.mapping.init_file import INIT_FORMAT_VERSION, INIT_MAGIC, load_init, save_init
from srcloc.mapping.pipeline import map_scene
from srcloc.mapping.prepare import ScenePool, holdout_indices, prepare_scene
from srcloc.mapping.reptile import reptile
from srcloc.mapping.train import evaluate_pool, sample_batch, train_classifier, training_step
from srcloc.mapping.update import UpdateConfig, update_scene

__all__ = [
    "INIT_FORMAT_VERSION",
    "INIT_MAGIC",
    "MapConfig",
    "ScenePool",
    "UpdateConfig",
    "augment_frame",
    "evaluate_pool",
    "holdout_indices",
    "load_init",
    "map_scene",
    "prepare_scene",
    "reptile",
    "sample_batch",
    "save_init",
    "train_classifier",
    "training_step",
    "update_scene",
]
