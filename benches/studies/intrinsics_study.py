"""The camera-model check (``LocalizeConfig.check_intrinsics``) on one model of synthetic
room ``--seed``: for each query set and each wrong camera model, the share of queries
flagged ``intrinsics_suspect``, accepted, and right (5 cm / 5°) among the estimated poses,
the median fitted focal ratio and principal offset, and the check's median time.

    python benches/studies/intrinsics_study.py MODEL [--seed 0] [--queries 20] [--threads 2]

MODEL: the room mapped from its demo's 20 views (``srcloc demo -o DIR``'s ``scene.srcloc``).
Camera models: the true K; both focal lengths 0.8× and 1.3× the true ones (K's principal
point kept); the principal point moved by 10 % of the image width; and the image resized to
half its size with the full-size K kept (what a user gets who resizes images and not K).
"""

from __future__ import annotations

import time

import study_tools  # first: it sets OMP_WAIT_POLICY


def main() -> None:
    import cv2
    import numpy as np

    from srcloc import SceneModel
    from srcloc.geometry import pose_errors_cm_deg
    from srcloc.localize import LocalizeConfig

    args = study_tools.room_study_args(__doc__.splitlines()[0])
    model = SceneModel.load(args.model)
    query_sets = study_tools.room_query_sets(args.seed, args.queries)

    def focal(scale):
        def change(image, K):
            K = K.copy()
            K[0, 0] *= scale
            K[1, 1] *= scale
            return image, K

        return change

    def principal(image, K):
        K = K.copy()
        K[0, 2] += 0.1 * image.shape[1]
        return image, K

    def half_size(image, K):
        h, w = image.shape[:2]
        return cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA), K

    models = {
        "true K": lambda image, K: (image, K),
        "focal 0.8x": focal(0.8),
        "focal 1.3x": focal(1.3),
        "principal point +10% width": principal,
        "half-size image, K kept": half_size,
    }
    for check in (True, False):
        cfg = LocalizeConfig(num_threads=args.threads, check_intrinsics=check)
        for set_name, frames in query_sets.items():
            for model_name, change in models.items():
                flagged = accepted = right = estimated = 0
                ratios, offsets, gains, ms, check_ms = [], [], [], [], []
                for frame in frames:
                    image, K = change(frame.image, np.asarray(frame.K, float))
                    t = time.perf_counter()
                    loc = model.localize(image, K, cfg)
                    ms.append(1e3 * (time.perf_counter() - t))
                    check_ms.append(loc.timings_ms["confidence"])
                    flagged += loc.intrinsics_suspect
                    accepted += loc.found
                    if loc.estimated_cam_to_world is not None:
                        estimated += 1
                        cm, deg = pose_errors_cm_deg(loc.estimated_cam_to_world, frame.cam_to_world)
                        right += cm < 5 and deg < 5
                    if loc.evidence.get("focal_ratio", 0) > 0:
                        ratios.append(loc.evidence["focal_ratio"])
                        offsets.append(loc.evidence["principal_offset"])
                        gains.append(loc.evidence["intrinsics_gain_z"])
                n = len(frames)
                print(
                    f"check={check} | {set_name} | {model_name}: flagged {flagged}/{n}, "
                    f"accepted {accepted}/{n}, right {right}/{estimated} estimated, "
                    f"focal ratio median {np.median(ratios) if ratios else float('nan'):.3f} "
                    f"[{min(ratios, default=float('nan')):.3f}, "
                    f"{max(ratios, default=float('nan')):.3f}], principal offset median "
                    f"{np.median(offsets) if offsets else float('nan'):.3f}, "
                    f"gain z [{min(gains, default=float('nan')):.2f}, "
                    f"{max(gains, default=float('nan')):.2f}], "
                    f"query {np.median(ms):.1f} ms, confidence stage {np.median(check_ms):.2f} ms",
                    flush=True,
                )


if __name__ == "__main__":
    main()
