"""How far the descriptor bank can be compressed (issue #17): for a mapped model of a demo
scene, each way of storing the bank's descriptors, the cosine of a stored row to the
descriptor it came from and the poses of the demo queries with the bank stored that way.

    python benches/studies/bank_compression_study.py MODEL FOLDER [MODEL FOLDER ...]

MODEL: the ``scene.srcloc`` of ``srcloc demo --data FOLDER``. The bank's descriptors are
extracted again from the model's mapping frames with its map config (the same tree, so the
same leaves), kept in all 128 channels, then stored each way. Prints one table.
"""

from __future__ import annotations

import argparse

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def stored(rows_MC, how: str):
    """The (M, C) unit rows (a tensor) as they come back from storage ``how``."""
    import torch

    from srcloc.matching import principal_basis, quantize_rows

    if how == "bf16":
        return rows_MC.bfloat16().float()
    if how == "int8":
        return quantize_rows(rows_MC).float()
    if how == "int4":
        peak = rows_MC.abs().amax(1, keepdim=True)
        return torch.round(rows_MC * 7 / peak).clamp(-7, 7)
    dims = int(how.removeprefix("pca").removesuffix("+int8"))
    basis = principal_basis(rows_MC, dims)
    return quantize_rows(rows_MC @ basis).float() @ basis.T


def full_bank(model, folder: str):
    """The model's :class:`srcloc.matching.DescriptorBank` rebuilt from its mapping frames,
    all channels kept."""
    from study_tools import demo_split

    from srcloc import matching
    from srcloc.mapping import MapConfig
    from srcloc.mapping.prepare import prepare_scene

    mapping, _ = demo_split(folder)
    assert [f.name for f in mapping] == model.info["frame_names"], "not this folder's model"
    dimensions, matching.BANK_DIMENSIONS = matching.BANK_DIMENSIONS, 10**6  # every channel
    try:
        return prepare_scene(mapping, MapConfig.from_dict(model.map_config)).bank
    finally:
        matching.BANK_DIMENSIONS = dimensions


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("pairs", nargs="+", help="MODEL FOLDER pairs")
    args = p.parse_args()
    import numpy as np
    import torch
    import torch.nn.functional as F
    from study_tools import demo_split

    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig
    from srcloc.matching import DescriptorBank, quantize_rows
    from srcloc.scene_model import SceneModel

    if len(args.pairs) % 2:
        p.error("give MODEL FOLDER pairs")
    print("| scene | stored as | cosine median / p5 | median error | recall 2 cm / 2° |")
    print("|---|---|---|---|---|")
    for model_path, folder in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        model = SceneModel.load(model_path)
        _, queries = demo_split(folder)
        bank = full_bank(model, folder)
        rows = torch.from_numpy(bank.descriptors_of(np.arange(len(bank))))
        for how in ("bf16", "int8", "int4", "pca96+int8", "pca64+int8", "pca48+int8", "pca32+int8"):
            back = F.normalize(stored(rows, how), dim=1)
            cosine = (back * rows).sum(1).numpy()
            # The rows as stored, in the identity basis (their int8 codes add a cosine
            # error of ~1e-4, well below every way compared).
            model.bank = DescriptorBank(
                quantize_rows(back), torch.eye(back.shape[1]), bank.points_M3, bank.leaf_starts
            )
            model.__dict__.pop("_localizer", None)
            report = evaluate(model, queries, LocalizeConfig(), progress=False)
            print(
                f"| {folder} | {how} | {np.median(cosine):.4f} / {np.percentile(cosine, 5):.4f} "
                f"| {report.median_t_cm:.2f} cm / {report.median_r_deg:.2f}° "
                f"| {100 * report.recall(2, 2):.0f} % |",
                flush=True,
            )


if __name__ == "__main__":
    main()
