"""How much can any estimator get out of one-to-many candidates? (issue #3's 99 % target)

On `srcloc.pnp.synthetic_problem` (30 % inliers, q = 10), each estimator starts from the TRUE
pose and is given the TRUE inlier set, so only the candidates' information limits it:

- `nearest-3d`: least squares on the candidate nearest each pixel's hidden true 3D point (an
  oracle: no real system knows it);
- `mixture-σ`: maximum likelihood of a Gaussian mixture over each pixel's candidates
  (σ in px), the best a pixel's candidate set supports without that oracle;
- `centroid`: least squares on the mean of each pixel's candidates;
- `srcloc`: `srcloc.pnp.ransac` from scratch (no truth given).

Prints the share within 2 cm / 0.5° and the median errors.

    python benches/studies/pnp_information_study.py --trials 20
"""

from __future__ import annotations

import study_tools  # noqa: F401, I001  (first: it sets OMP_WAIT_POLICY)

# isort: split
import argparse

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from srcloc import pnp


def _pose(x: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    m[:3, 3] = x[3:]
    return m


def _params(cam_from_world: np.ndarray) -> np.ndarray:
    return np.r_[Rotation.from_matrix(cam_from_world[:3, :3]).as_rotvec(), cam_from_world[:3, 3]]


def _project(x: np.ndarray, points: np.ndarray, K: np.ndarray) -> np.ndarray:
    cam = points @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
    uv = cam @ K.T
    return uv[..., :2] / uv[..., 2:3]


def _least_squares(truth, points_N3, pixels_N2, K):
    fit = least_squares(lambda x: (_project(x, points_N3, K) - pixels_N2).ravel(), _params(truth))
    return _pose(fit.x)


def _mixture(truth, cands_NQ3, pixels_N2, K, sigma_px):
    valid = np.isfinite(cands_NQ3[..., 0])
    cands = np.where(valid[..., None], cands_NQ3, 0.0)

    def neg_log_likelihood(x):
        e2 = ((_project(x, cands, K) - pixels_N2[:, None]) ** 2).sum(-1)
        e2 = np.where(valid, e2, np.inf) / (2 * sigma_px**2)
        low = e2.min(1)
        return float((low - np.log(np.exp(-(e2 - low[:, None])).sum(1))).sum())

    fit = minimize(neg_log_likelihood, _params(truth), method="Powell", options={"xtol": 1e-7})
    return _pose(fit.x)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--sigmas", type=float, nargs="+", default=[3.0, 6.0])
    a = p.parse_args()
    errors: dict[str, list] = {}
    for seed in range(a.trials):
        prob = pnp.synthetic_problem(seed=seed)
        truth, K, inl = prob["cam_from_world"], prob["K_33"], prob["is_inlier"]
        cands, pixels = prob["candidates_NQ3"][inl], prob["pixels_N2"][inl]
        d = np.linalg.norm(cands - prob["points_N3"][inl][:, None], axis=-1)
        nearest = cands[np.arange(len(cands)), np.argmin(np.where(np.isnan(d), np.inf, d), 1)]
        found = {
            "nearest-3d": _least_squares(truth, nearest, pixels, K),
            "centroid": _least_squares(truth, np.nanmean(cands, axis=1), pixels, K),
            **{f"mixture-{s:g}px": _mixture(truth, cands, pixels, K, s) for s in a.sigmas},
            "srcloc": pnp.ransac(
                prob["pixels_N2"], prob["candidates_NQ3"], K, seed=seed
            ).cam_from_world,
        }
        for name, pose in found.items():
            errors.setdefault(name, []).append(pnp.pose_errors(truth, pose))
    print(f"{a.trials} problems, 30 % inliers, q = 10")
    print("| estimator | within 2 cm / 0.5° | median cm | median ° |")
    print("|---|---|---|---|")
    for name, errs in errors.items():
        t, r = np.array(errs).T
        ok = np.mean((t < 0.02) & (r < 0.5))
        print(f"| {name} | {100 * ok:.0f} % | {100 * np.median(t):.2f} | {np.median(r):.2f} |")


if __name__ == "__main__":
    main()
