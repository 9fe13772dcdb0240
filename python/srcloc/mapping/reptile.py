"""`reptile`: meta-learning a classifier initialisation over several scenes."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch

from srcloc.errors import InputError
from srcloc.mapping.config import MapConfig
from srcloc.mapping.init_file import save_init
from srcloc.mapping.prepare import ScenePool, prepare_scene
from srcloc.mapping.train import training_step
from srcloc.models.classifier import HierarchicalClassifier
from srcloc.threads import torch_threads


def reptile(
    scenes: Sequence[Sequence] | Sequence[ScenePool],
    config: MapConfig | None = None,
    *,
    outer_steps: int = 300,
    inner_steps: int = 2,
    inner_lr: float = 0.05,
    epsilon: float = 5e-4,
    out_path: str | os.PathLike | None = None,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """Reptile meta-learning of a classifier initialisation over several scenes.

    Each outer step draws one scene, runs ``inner_steps`` SGD steps (:func:`training_step`)
    from θ on its batches to get θ̃, and moves θ along θ̃ − θ. The move is an Adam step of
    learning rate ``epsilon`` on the direction −(θ̃ − θ) (the common Reptile
    implementation): plain interpolation θ += ε(θ̃ − θ) with ε = 5e-4 would move θ by 1e-3
    of two SGD steps per outer step, which needs orders of magnitude more outer steps than
    minutes on 2 cores allow.

    ``scenes``: frame lists (prepared here with ``config``) or prepared :class:`ScenePool`.
    All scenes must share the branching (the classifier's shape). Returns the state dict and,
    with ``out_path``, writes it as an initialisation file for ``MapConfig.init_path``.
    """
    cfg = (config or MapConfig()).validate()
    if len(scenes) == 0:
        raise InputError("scenes: reptile needs at least one scene")
    with torch_threads(cfg.num_threads):
        pools = [s if isinstance(s, ScenePool) else prepare_scene(s, cfg) for s in scenes]
        shapes = {tuple(p.leaf_id_table.shape) for p in pools}
        if len(shapes) != 1:
            raise InputError(f"scenes: all scenes need one branching, got {sorted(shapes)}")
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        ccfg = cfg.classifier_config(pools[0].in_channels, pools[0].leaf_id_table.shape)
        meta = HierarchicalClassifier(ccfg).train().to(memory_format=torch.channels_last)
        fast = HierarchicalClassifier(ccfg).train().to(memory_format=torch.channels_last)
        outer = torch.optim.Adam(meta.parameters(), lr=epsilon)
        for _ in range(outer_steps):
            pool = pools[int(rng.integers(len(pools)))]
            fast.load_state_dict(meta.state_dict())
            inner = torch.optim.SGD(fast.parameters(), lr=inner_lr)
            for _ in range(inner_steps):
                training_step(fast, inner, pool, rng, cfg)
            outer.zero_grad(set_to_none=True)
            for p_meta, p_fast in zip(meta.parameters(), fast.parameters(), strict=True):
                p_meta.grad = (p_meta.detach() - p_fast.detach()).clone()
            outer.step()
    state = {k: v.detach().clone() for k, v in meta.state_dict().items()}
    if out_path is not None:
        save_init(
            state,
            out_path,
            {
                "outer_steps": outer_steps,
                "inner_steps": inner_steps,
                "inner_lr": inner_lr,
                "epsilon": epsilon,
                "n_scenes": len(pools),
                "map_config": cfg.to_dict(),
            },
        )
    return state


__all__ = ["reptile"]
