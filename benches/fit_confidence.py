"""Fit the confidence of `srcloc.confidence` and check it on scenes the fit never saw.

    python benches/fit_confidence.py --out out/confidence [--threads 2] [--no-held-out]
    python benches/fit_confidence.py --out out/confidence --track

Maps four scenes with the default MapConfig (cached in OUT as <scene>.srcloc): two to fit
on (the synthetic room of seed 1, SUN3D fragment 2) and two held out (the synthetic room of
seed 0, SUN3D fragment 1), each with the demo's split. For every model it localizes, with
``min_confidence=0``, its own queries (positive where the pose is within 5 cm / 5°) and
images of other places, which must be rejected: the other real or synthetic scene's
queries, the synthetic room of seed 2, constant frames, noise and the model's own queries
mirrored left-right. Every query runs the projected match too (``match_projected=True``),
so that each row holds the evidence of both stages.

It fits two logistic models of the correctness on the fit scenes' evidence and prints
their coefficients, as the Rust constants they replace in
``crates/query_core/src/confidence.rs``: over :data:`srcloc.confidence.FEATURES` (the match
refinement's, ``FITTED``) and over :data:`srcloc.confidence.PROJECTED_FEATURES` (the
projected match's, ``PROJECTED_FITTED``). It prints the accept rates at a few thresholds on
both sets, of the fitted models and of ``srcloc.confidence`` as shipped (the larger of the
two stages' confidences, as a query that runs both is judged), and writes every row to
OUT/evidence.json. A synthetic room's views off its mapping walk (``OFF_PATH``: moved and
turned as in ``srcloc bench viewpoints``) are kept out of the first fit: fitted on, they
raised the acceptance of the held-out SUN3D fragment's mirrored views (docs/measurements.md,
"New viewpoints"). The second fit, whose evidence separates them, includes them: rescuing
such views is its job.

Last it fits a **temperature** ``a`` (issue #34): the confidence a default query reports (the
match refinement's, or the larger of both stages' where it is below
``DEFAULT_MIN_CONFIDENCE``) is taken as σ(z), and ``a`` minimises the log loss of σ(a z) on
the fit scenes' rows, their own right and wrong poses off the walk included. Both fits are
strongly regularised and see many foreign images, which leaves their probabilities too soft
for the mapped scene's own views; σ(a z) is the same fit sharpened or softened, and since z = 0
stays 0.5 it accepts and rejects exactly the same poses at the default ``min_confidence``.
The printed constants are the fitted ones times ``a``; ``--rows OUT/evidence.json`` refits
from rows collected before. It prints the calibration error (``srcloc.evaluation.Report``'s
bins) of the own rows of both sets before and after.

``--track`` fits the tracked step's calibration instead (``TRACK_FITTED``, over
:data:`srcloc.confidence.TRACK_FEATURES`), on the same models: each scene's video at its
frame rate (``VIDEO``: the synthetic room's walk, every frame of the SUN3D fragment), every
frame tracked (:meth:`srcloc.localize.Localizer.track_fine`) from the prior
:meth:`~srcloc.localize.Localizer.track` would give it (constant velocity from the true poses
of the two frames before) and from that prior moved further (``PRIOR_OFFSETS``, as a fast
motion or a wrong previous pose would), and the other scenes' frames tracked from the own
video's priors, which must be rejected. A row is right where the tracked pose is within
5 cm / 5°; the fit is the regularised logistic regression and the temperature of the other
fits, and the held-out scenes report accept rates and the calibration error of their rows.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SUN3D = REPO / "tests" / "data" / "sun3d-office"
FIT_SCENES = {"synthetic-1": ("synthetic", 1), "sun3d-2": ("real", "fragment-2-rgbd-frames")}
TEST_SCENES = {"synthetic-0": ("synthetic", 0), "sun3d-1": ("real", "fragment-1-rgbd-frames")}
THRESHOLDS = (0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
# (shift m, yaw deg, queries) of the off-path own queries of a synthetic room; each is also
# queried degraded as a Kinect-class camera would (`srcloc.data.degrade`). The 1 m / 45°
# views and the degraded ones give the wrong own poses that the temperature needs.
OFF_PATH = ((0.25, 15.0, 12), (0.5, 0.0, 12), (0.5, 30.0, 12), (1.0, 45.0, 12))
# Row kinds of the model's own scene; only "own" rows are fitted on.
OWN_KINDS = ("own", "off-path")
# The tracked step's video of each scene: the synthetic room's walk (frames at 30 fps from
# phase 0.1, as `srcloc bench sequence`), the SUN3D fragment's every frame.
VIDEO = {"synthetic": 40}
# (translation cm, rotation deg) ranges by which a prior is moved off the predicted one:
# small enough to converge sometimes, and far outside the basin.
PRIOR_OFFSETS = {"near": ((2.0, 5.0), (1.0, 3.0)), "far": ((10.0, 40.0), (5.0, 20.0))}
# The keys of a row that are not its evidence.
ROW_KEYS = ("model", "kind", "correct", "t_err_cm", "confidence")


def evidence(row: dict) -> dict:
    """A row's evidence alone (``srcloc.confidence`` takes the evidence's keys, no other)."""
    return {k: v for k, v in row.items() if k not in ROW_KEYS}


def scene_frames(kind: str, what) -> tuple[list, list]:
    from srcloc.demo import demo_frames

    if kind == "synthetic":
        return demo_frames(None, seed=what)
    return demo_frames(str(SUN3D / what))


def off_path_queries(kind: str, what) -> list:
    """The synthetic room's views off its mapping walk, clean and degraded (none for a
    real sequence)."""
    from srcloc.data import synthetic
    from srcloc.data.degrade import degrade_frames

    if kind != "synthetic":
        return []
    clean = [
        f
        for shift_m, yaw_deg, n in OFF_PATH
        for f in synthetic.off_path_frames(n, what, shift_m=shift_m, yaw_deg=yaw_deg)
    ]
    return clean + degrade_frames(clean, seed=1000 + what)


def model_of(name: str, kind: str, what, out: Path, threads: int):
    from srcloc.mapping import MapConfig, map_scene
    from srcloc.scene_model import SceneModel

    path = out / f"{name}.srcloc"
    if path.exists():
        return SceneModel.load(path)
    mapping, _ = scene_frames(kind, what)
    t0 = time.perf_counter()
    model = map_scene(mapping, MapConfig(num_threads=threads, progress=False))
    print(f"mapped {name} in {time.perf_counter() - t0:.0f} s", flush=True)
    model.save(path)
    return model


def evidence_rows(model, scene: str, own, off_path, others: dict, threads: int) -> list[dict]:
    """One row per query: the model's evidence, its pose error and whether it is of `scene`."""
    from srcloc.confidence import unrelated_images
    from srcloc.evaluation import pose_errors_cm_deg
    from srcloc.localize import LocalizeConfig

    config = LocalizeConfig(min_confidence=0.0, match_projected=True, num_threads=threads)
    rows = []

    def add(kind: str, image, K, truth=None) -> None:
        loc = model.localize(image, K, config)
        t_cm = r_deg = float("inf")
        if truth is not None:
            t_cm, r_deg = pose_errors_cm_deg(loc.estimated_cam_to_world, truth)
        rows.append(
            {
                "model": scene,
                "kind": kind,
                "correct": bool(t_cm <= 5.0 and r_deg <= 5.0),
                "t_err_cm": t_cm,
                "confidence": loc.confidence,
                **loc.evidence,
            }
        )

    K = own[0].K
    for f in own:
        add("own", f.image, f.K, f.cam_to_world)
    for f in off_path:
        add("off-path", f.image, f.K, f.cam_to_world)
    for f in own[::3]:
        add("mirrored", np.ascontiguousarray(f.image[:, ::-1]), f.K)
    for kind, frames in others.items():
        for f in frames:
            add(kind, f.image, f.K)
    for i, image in enumerate(unrelated_images()):
        add("constant" if i < 4 else "noise", image, K)
    return rows


def collect(scenes: dict, other_synthetic: int, out: Path, threads: int) -> list[dict]:
    """Evidence of every scene's model on its own queries and on images of other places."""
    queries = {name: scene_frames(*spec)[1] for name, spec in scenes.items()}
    extra = scene_frames("synthetic", other_synthetic)[1][::3]
    rows = []
    for name, spec in scenes.items():
        model = model_of(name, *spec, out, threads)
        others = {f"other:{o}": q[::3] for o, q in queries.items() if o != name}
        others[f"other:synthetic-{other_synthetic}"] = extra
        off_path = off_path_queries(*spec)
        rows += evidence_rows(model, name, queries[name], off_path, others, threads)
        print(f"collected {name}", flush=True)
    return rows


def video_of(kind: str, what) -> list:
    """The scene's video at its frame rate (:data:`VIDEO`)."""
    from srcloc.data import read_frames, synthetic

    if kind == "synthetic":
        return synthetic.walk_frames(VIDEO["synthetic"], what, start=0.1)
    return read_frames(str(SUN3D / what))


def moved(cam_to_world: np.ndarray, offset: tuple, rng) -> np.ndarray:
    """``cam_to_world`` moved by a random translation and rotation in ``offset``'s ranges
    ((lo, hi) cm, (lo, hi) deg), in the camera's frame."""
    from scipy.spatial.transform import Rotation

    (t_lo, t_hi), (r_lo, r_hi) = offset
    unit = rng.normal(size=(2, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(unit[0] * np.radians(rng.uniform(r_lo, r_hi))).as_matrix()
    delta[:3, 3] = unit[1] * rng.uniform(t_lo, t_hi) / 100.0
    return cam_to_world @ delta


def track_rows(model, scene: str, video: list, foreign: list, threads: int) -> list[dict]:
    """One row per tracked frame of ``video`` and prior kind ("predicted", each of
    :data:`PRIOR_OFFSETS`), and per frame of ``foreign`` tracked from the video's predicted
    priors: the tracked step's evidence, its pose error and whether it is right."""
    from srcloc.evaluation import pose_errors_cm_deg
    from srcloc.localize import LocalizeConfig, predicted_cam_to_world, to_working_size

    localizer = model.localizer()
    config = LocalizeConfig(min_confidence=0.0, num_threads=threads).validate()
    rng = np.random.default_rng(0)
    rows = []

    def add(kind: str, frame, prior: np.ndarray, truth=None) -> None:
        image, K = to_working_size(frame.image, frame.K, localizer.image_size)
        fine, _ = localizer.extractor.extract_fine(image)
        loc = localizer.track_fine(fine, K, config, 0.0, prior)
        t_cm = r_deg = float("inf")
        if truth is not None and loc.estimated_cam_to_world is not None:
            t_cm, r_deg = pose_errors_cm_deg(loc.estimated_cam_to_world, truth)
        correct = bool(t_cm <= 5.0 and r_deg <= 5.0)
        rows.append(
            {
                "model": scene,
                "kind": kind,
                "correct": correct,
                "t_err_cm": t_cm,
                "confidence": loc.confidence,
                **loc.evidence,
            }
        )

    priors = [
        predicted_cam_to_world([video[i - 2].cam_to_world, video[i - 1].cam_to_world])
        for i in range(2, len(video))
    ]
    for frame, prior in zip(video[2:], priors, strict=True):
        add("predicted", frame, prior, frame.cam_to_world)
        for kind, offset in PRIOR_OFFSETS.items():
            add(kind, frame, moved(prior, offset, rng), frame.cam_to_world)
    for frame, prior in zip(foreign, priors[:: max(1, len(priors) // len(foreign))], strict=False):
        add("foreign", frame, prior)
    return rows


def collect_track(scenes: dict, out: Path, threads: int) -> list[dict]:
    """The tracked step's rows of every scene's model on its video and the others' frames."""
    from srcloc.threads import torch_threads

    with torch_threads(threads):
        videos = {name: video_of(*spec) for name, spec in scenes.items()}
        rows = []
        for name, spec in scenes.items():
            model = model_of(name, *spec, out, threads)
            foreign = [f for o, v in videos.items() if o != name for f in v[::4]]
            rows += track_rows(model, name, videos[name], foreign, threads)
            print(f"collected the tracked rows of {name}", flush=True)
    return rows


def fit_track(args, out: Path) -> None:
    """``--track``: the tracked step's calibration (see the module's docstring)."""
    from srcloc.confidence import TRACK_FEATURES, track_confidence_of, track_feature_vector

    path = out / "track_evidence.json"
    if args.rows:
        saved = json.loads(Path(args.rows).read_text())
    else:
        saved = {
            "fit": collect_track(FIT_SCENES, out, args.threads),
            "test": [] if args.no_held_out else collect_track(TEST_SCENES, out, args.threads),
        }
        path.write_text(json.dumps(saved, indent=1, default=float))
    fit_rows = [r for r in saved["fit"] if r["track_points"] > 0]
    x = np.array([track_feature_vector(evidence(r)) for r in fit_rows])
    labels = np.array([r["correct"] for r in fit_rows])
    weights, intercept = logistic_fit(x, labels, args.c)
    a = temperature(labels, 1.0 / (1.0 + np.exp(-(x @ weights + intercept))))
    print(f"temperature a = {a:.4f} (the printed constants are the fit times a)")
    fit = (a * weights, a * intercept)
    print_coefficients("TRACK_FITTED", TRACK_FEATURES, *fit)
    for title, rows in (("fit scenes", saved["fit"]), ("held-out scenes", saved["test"])):
        if not rows:
            continue
        shipped = np.array([track_confidence_of(evidence(r)) for r in rows])
        x = np.array([track_feature_vector(evidence(r)) for r in rows])
        fitted = np.where(
            [r["track_points"] > 0 for r in rows], 1.0 / (1.0 + np.exp(-(x @ fit[0] + fit[1]))), 0.0
        )
        for name, p in (("fitted", fitted), ("as shipped", shipped)):
            print(f"{title}, {name}: calibration error {calibration_error(rows, p):.3f}")
            for threshold in THRESHOLDS:
                parts = []
                for kind in ("predicted", *PRIOR_OFFSETS, "foreign"):
                    for right in (True, False):
                        sel = np.array([r["kind"] == kind and r["correct"] == right for r in rows])
                        if sel.any():
                            share = 100 * (p[sel] >= threshold).mean()
                            what = f"{kind} {'right' if right else 'wrong'}"
                            parts.append(f"{what} {share:.1f} % of {sel.sum()}")
                print(f"  >= {threshold:.1f}: " + ", ".join(parts))


def logistic_fit(x: np.ndarray, labels: np.ndarray, c: float) -> tuple[np.ndarray, float]:
    """(weights, intercept) of a logistic regression of ``labels`` on the rows of ``x``."""
    from sklearn.linear_model import LogisticRegression

    # Standardised features, so that the (strong) regularisation treats them alike and puts
    # the boundary mid-way between the classes where they separate; then folded back.
    mean, std = x.mean(0), np.maximum(x.std(0), 1e-9)
    fit = LogisticRegression(C=c, max_iter=10_000).fit((x - mean) / std, labels)
    weights = fit.coef_[0] / std
    return weights, fit.intercept_[0] - float(weights @ mean)


def print_coefficients(title: str, names: tuple[str, ...], weights, intercept: float) -> None:
    """The fit as the Rust constant it replaces in crates/query_core/src/confidence.rs."""
    print(f"pub const {title}: [(&str, f64); {len(names) + 1}] = [")
    for name, w in zip(names, weights, strict=True):
        print(f'    ("{name}", {w:.4f}),')
    print(f'    ("intercept", {intercept:.4f}),\n];')


def rates(rows: list[dict], probability: np.ndarray) -> str:
    """Accept rate of the correct own queries and of every kind of foreign image."""
    lines = []
    for threshold in THRESHOLDS:
        accepted = probability >= threshold
        parts = []
        for own in OWN_KINDS:
            good = np.array([r["kind"] == own and r["correct"] for r in rows])
            bad = np.array([r["kind"] == own and not r["correct"] for r in rows])
            if good.any():
                parts.append(f"{own} correct {100 * accepted[good].mean():.1f} % of {good.sum()}")
            if bad.any():
                parts.append(f"{own} wrong {100 * accepted[bad].mean():.1f} % of {bad.sum()}")
        for kind in sorted({r["kind"] for r in rows} - set(OWN_KINDS)):
            sel = np.array([r["kind"] == kind for r in rows])
            parts.append(f"{kind} {100 * accepted[sel].mean():.1f} % of {sel.sum()}")
        lines.append(f"  >= {threshold:.1f}: " + ", ".join(parts))
    return "\n".join(lines)


def default_confidence(leaf: np.ndarray, projected: np.ndarray) -> np.ndarray:
    """What a default query reports: the match refinement's confidence, or the larger of
    both stages' where it is below ``DEFAULT_MIN_CONFIDENCE`` (the projected match rescues)."""
    from srcloc.confidence import DEFAULT_MIN_CONFIDENCE

    return np.where(leaf >= DEFAULT_MIN_CONFIDENCE, leaf, np.maximum(leaf, projected))


def shipped_stages(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """The match refinement's and the projected match's confidence of each row, by
    ``srcloc.confidence`` as shipped."""
    from srcloc.confidence import confidence_of, projected_confidence_of

    leaf = np.array([confidence_of(evidence(r)) for r in rows])
    return leaf, np.array([projected_confidence_of(evidence(r)) for r in rows])


def fitted_stages(rows: list[dict], leaf_fit, projected_fit) -> tuple[np.ndarray, np.ndarray]:
    """The same two confidences by the two fits."""
    from srcloc.confidence import feature_vector, projected_feature_vector

    def p(x: np.ndarray, fit) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-(x @ fit[0] + fit[1])))

    leaf = p(np.array([feature_vector(evidence(r)) for r in rows]), leaf_fit)
    projected = p(np.array([projected_feature_vector(evidence(r)) for r in rows]), projected_fit)
    return leaf, projected


def sharpened(p: np.ndarray, a: float) -> np.ndarray:
    """σ(a · logit p), 0 and 1 kept."""
    z = np.log(np.clip(p, 1e-300, None)) - np.log(np.clip(1.0 - p, 1e-300, None))
    return np.where((p > 0) & (p < 1), 1.0 / (1.0 + np.exp(-a * z)), p)


def temperature(labels: np.ndarray, p: np.ndarray) -> float:
    """The ``a`` of σ(a · logit p) of least log loss on rows of ``labels`` (right or not)
    against Platt's targets, (N₊ + 1) / (N₊ + 2) for a right pose and 1 / (N₋ + 2) for the
    others: the fit scenes' rows are separable at p = 0.5, where 0/1 targets drive ``a`` to
    infinity and claim a certainty no finite sample shows (Platt 1999). Rows at exactly 0 or
    1 (no pose, or a suspect camera model) say nothing of ``a`` and are left out."""
    from scipy.optimize import minimize_scalar

    keep = (p > 0) & (p < 1)
    z, labels = np.log(p[keep]) - np.log(1.0 - p[keep]), labels[keep]
    n_right, n_other = labels.sum(), (~labels).sum()
    target = np.where(labels, (n_right + 1) / (n_right + 2), 1 / (n_other + 2))

    def loss(a: float) -> float:
        q = np.clip(1.0 / (1.0 + np.exp(-a * z)), 1e-15, 1 - 1e-15)
        return -float(np.sum(target * np.log(q) + (1 - target) * np.log(1 - q)))

    return float(minimize_scalar(loss, bounds=(0.01, 100.0), method="bounded").x)


def calibration_error(rows: list[dict], p: np.ndarray) -> float:
    """``srcloc.evaluation.Report.calibration_error`` of ``rows`` with confidences ``p``."""
    from srcloc.evaluation import FrameResult, Report

    return Report(
        [
            # A right pose as 0 cm off, a wrong one as 100, no pose as none (not binned).
            FrameResult(str(i), 0.0, 0.0, 0, confidence=float(c), estimated_t_err_cm=(
                0.0 if r["correct"] else 100.0 if np.isfinite(r["t_err_cm"]) else np.inf),
                estimated_r_err_deg=0.0)
            for i, (r, c) in enumerate(zip(rows, p, strict=True))
        ]
    ).calibration_error()  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/confidence", help="model cache and evidence")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--c", type=float, default=0.1, help="inverse regularisation strength")
    parser.add_argument(
        "--no-held-out", action="store_true", help="fit only (skip mapping the held-out scenes)"
    )
    parser.add_argument("--rows", help="an evidence.json of an earlier run: fit on its rows")
    parser.add_argument(
        "--track", action="store_true", help="fit the tracked step's calibration instead"
    )
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.track:
        fit_track(args, out)
        return
    from srcloc.confidence import (
        COEFFICIENTS,
        FEATURES,
        PROJECTED_COEFFICIENTS,
        PROJECTED_FEATURES,
        feature_vector,
        projected_feature_vector,
    )

    if args.rows:
        saved = json.loads(Path(args.rows).read_text())
        fit_rows, test_rows = saved["fit"], saved["test"]
    else:
        fit_rows = collect(FIT_SCENES, 2, out, args.threads)
        test_rows = [] if args.no_held_out else collect(TEST_SCENES, 3, out, args.threads)
        (out / "evidence.json").write_text(
            json.dumps({"fit": fit_rows, "test": test_rows}, indent=1, default=float)
        )
    correct = [r["kind"] in OWN_KINDS and r["correct"] for r in fit_rows]
    leaf_rows = [i for i, r in enumerate(fit_rows) if r["kind"] != "off-path"]
    leaf_x = np.array([feature_vector(evidence(fit_rows[i])) for i in leaf_rows])
    leaf_fit = logistic_fit(leaf_x, np.array([correct[i] for i in leaf_rows]), args.c)
    projected_x = np.array([projected_feature_vector(evidence(r)) for r in fit_rows])
    projected_fit = logistic_fit(projected_x, np.array(correct), args.c)
    labels = np.array(correct)
    a = temperature(labels, default_confidence(*fitted_stages(fit_rows, leaf_fit, projected_fit)))
    print(f"temperature a = {a:.4f} (the printed constants are the fits times a)")
    print_coefficients("FITTED", FEATURES, *(a * v for v in leaf_fit))
    print_coefficients("PROJECTED_FITTED", PROJECTED_FEATURES, *(a * v for v in projected_fit))
    a_shipped = temperature(labels, default_confidence(*shipped_stages(fit_rows)))
    print(f"temperature of srcloc.confidence as shipped: {a_shipped:.4f}; its constants times it:")
    for title, names, table in (
        ("FITTED", FEATURES, COEFFICIENTS),
        ("PROJECTED_FITTED", PROJECTED_FEATURES, PROJECTED_COEFFICIENTS),
    ):
        weights = [a_shipped * table[n] for n in names]
        print_coefficients(title, names, weights, a_shipped * table["intercept"])
    for title, rows in (("fit scenes", fit_rows), ("held-out scenes", test_rows)):
        for kind in OWN_KINDS:
            own = [r for r in rows if r["kind"] == kind]
            if own:
                p = default_confidence(*shipped_stages(own))
                print(
                    f"{title}, {kind}: calibration error as shipped "
                    f"{calibration_error(own, p):.3f}, times the shipped temperature "
                    f"{calibration_error(own, sharpened(p, a_shipped)):.3f} ({len(own)} rows)"
                )

    # A row ran both stages (``match_projected=True``), judged as such a query is: by the
    # larger of the two confidences.
    for title, rows in (("fit scenes", fit_rows), ("held-out scenes", test_rows)):
        if not rows:
            continue
        print(f"{title}, fitted models:")
        print(rates(rows, np.maximum(*fitted_stages(rows, leaf_fit, projected_fit))))
        print(f"{title}, srcloc.confidence as shipped:")
        print(rates(rows, np.maximum(*shipped_stages(rows))))


if __name__ == "__main__":
    main()
