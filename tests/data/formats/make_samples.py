"""Write the capture-format samples in this folder from the synthetic room (seed 0).

Run from the repository root: ``python tests/data/formats/make_samples.py``; the files it
writes are committed, and ``tests/test_data_readers.py`` reads them with srcloc's readers.
Each format is written here from its own documentation's conventions (COLMAP's world-to-camera
quaternions and corner-origin principal point, nerfstudio's OpenGL camera axes, ScanNet's
SensReader export, TUM RGB-D's lists and 1/5000 m depth), never through srcloc's readers, so
that the tests check the readers against the formats rather than against themselves. The
tests take the ground truth from the constants below and `synthetic.scene(SEED).pose_at`.
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from srcloc.data import synthetic

HERE = Path(__file__).resolve().parent
SEED = 0
SIZE = (96, 128)  # (H, W) of every colour image but ScanNet's
# Four views 0.012 of the loop apart (~10 cm): neighbours overlap, for the tests' check that
# one frame's depth, lifted with its pose and K, lands on the next frame's depth.
PHASES = (0.0, 0.012, 0.024, 0.036)
K_A = np.array([[110.0, 0.0, 62.3], [0.0, 105.0, 49.1], [0.0, 0.0, 1.0]])  # fx != fy
K_B = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])  # fx == fy
HOLE = (slice(0, 8), slice(0, 12))  # a corner without depth (0 = invalid in every format)

# COLMAP: image i uses camera COLMAP_CAMERA[i]; ids are deliberately out of name order.
COLMAP_IMAGE_IDS = (3, 1, 4, 2)
COLMAP_CAMERA = (1, 1, 2, 2)  # 1: PINHOLE K_A; 2: OPENCV K_B with zero distortion
# nerfstudio: the file lists the frames in this order; frame 3 overrides the intrinsics.
NERFSTUDIO_FILE_ORDER = (2, 0, 3, 1)
# ScanNet: SensReader names frames by their index in the .sens file (--frame_skip 20);
# frame 40's pose is -inf (tracking lost). Sizes are ScanNet's / 8 (colour), / 5 (depth).
SCANNET_IDS = (0, 20, 40, 60, 80)
SCANNET_LOST = 40
SCANNET_COLOR_SIZE, SCANNET_DEPTH_SIZE = (121, 162), (96, 128)
# Intrinsics of the kind ScanNet ships (fx, fy, cx, cy of a 1296x968 colour camera and of
# the 640x480 depth camera, the colour's scaled to the depth size), scaled by 1/8 and 1/5.
SCANNET_COLOR_INTRINSIC = np.array(
    [[1169.62 / 8, 0.0, (646.30 + 0.5) / 8 - 0.5], [0.0, 1167.11 / 8, (489.93 + 0.5) / 8 - 0.5]]
)
SCANNET_DEPTH_INTRINSIC = np.array(
    [[577.59 / 5, 0.0, (318.91 + 0.5) / 5 - 0.5], [0.0, 578.73 / 5, (242.68 + 0.5) / 5 - 0.5]]
)
# TUM: colour at 1/0.03 s from TUM_T0, ground truth at 100 Hz from TUM_T0 + 0.03 (so the
# first image has none, as when the mocap starts late), depth 7 ms after each image.
TUM_T0 = 1305031102.175304
TUM_FRAME_S, TUM_GT_S, TUM_DEPTH_LAG_S = 0.03, 0.01, 0.007
TUM_PHASES = (-0.012, *PHASES)  # the first has no ground truth


def tum_phase(t: float) -> float:
    """The loop phase of the TUM sample's camera at time `t` (s)."""
    return TUM_PHASES[0] + (t - TUM_T0) / TUM_FRAME_S * 0.012


def K_33(K_23: np.ndarray) -> np.ndarray:
    return np.vstack([K_23, [0.0, 0.0, 1.0]])


def _render(phase: float, K: np.ndarray, size=SIZE):
    sc = synthetic.scene(SEED)
    frame = sc.render(sc.pose_at(phase), K, size)
    depth = frame.depth.copy()
    depth[HOLE] = 0.0
    return frame.image, depth, frame.cam_to_world


def _nums(values) -> str:
    """Numbers as COLMAP writes them (17 significant digits)."""
    return " ".join(f"{float(v):.17g}" for v in values)


def _depth_png(depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    return np.clip(np.rint(depth_m * units_per_m), 0, 65535).astype(np.uint16)


def _fresh(name: str) -> Path:
    d = HERE / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    return d


def _imwrite(path: Path, img: np.ndarray, *params: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img, list(params)):
        raise OSError(f"cannot write {path}")


def write_colmap() -> None:
    """A COLMAP project after image_undistorter: images/, sparse/0/ (binary and, as
    model_converter writes it, text), and depth/ (uint16 mm, per image NAME with .png)."""
    d = _fresh("colmap")
    cams = {1: ("PINHOLE", 1, K_A), 2: ("OPENCV", 4, K_B)}
    model = d / "sparse" / "0"
    model.mkdir(parents=True)
    cam_lines = ["# Camera list with one line of data per camera:"]
    cam_lines.append("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]")
    cam_bin = struct.pack("<Q", len(cams))
    for cid, (name, model_id, K) in cams.items():
        # COLMAP's principal point: the top-left pixel's centre is at (0.5, 0.5).
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        if name == "OPENCV":
            params += [0.0, 0.0, 0.0, 0.0]  # k1 k2 p1 p2
        cam_lines.append(f"{cid} {name} {SIZE[1]} {SIZE[0]} " + _nums(params))
        cam_bin += struct.pack("<iiQQ", cid, model_id, SIZE[1], SIZE[0])
        cam_bin += struct.pack(f"<{len(params)}d", *params)
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    img_bin = struct.pack("<Q", len(PHASES))
    for i, phase in enumerate(PHASES):
        K = cams[COLMAP_CAMERA[i]][2]
        image, depth, cam_to_world = _render(phase, K)
        name = f"frame_{i:03d}.jpg"
        _imwrite(d / "images" / name, image[..., ::-1], cv2.IMWRITE_JPEG_QUALITY, 95)
        _imwrite(d / "depth" / f"frame_{i:03d}.png", _depth_png(depth, 1000.0))
        R_cw = cam_to_world[:3, :3].T
        t_cw = -R_cw @ cam_to_world[:3, 3]
        qx, qy, qz, qw = Rotation.from_matrix(R_cw).as_quat()
        pose = [qw, qx, qy, qz, *t_cw]
        # A few 2D points (the last image none: its points line is empty, as COLMAP writes).
        points = [] if i == len(PHASES) - 1 else [(10.5, 20.25, -1), (30.0, 40.0, 7 + i)]
        iid, cid = COLMAP_IMAGE_IDS[i], COLMAP_CAMERA[i]
        img_lines.append(f"{iid} {_nums(pose)} {cid} {name}")
        img_lines.append(" ".join(f"{_nums((x, y))} {p}" for x, y, p in points))
        img_bin += struct.pack("<i7di", iid, *pose, cid) + name.encode() + b"\0"
        img_bin += struct.pack("<Q", len(points))
        img_bin += b"".join(struct.pack("<ddq", *p) for p in points)
    (model / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (model / "images.txt").write_text("\n".join(img_lines) + "\n")
    (model / "cameras.bin").write_bytes(cam_bin)
    (model / "images.bin").write_bytes(img_bin)
    (model / "points3D.txt").write_text("# 3D point list (none here: the readers need none)\n")


def nerfstudio_K(i: int) -> np.ndarray:
    """The intrinsics of nerfstudio sample frame `i` (frame 3 has its own in the file)."""
    return K_B if i == 3 else K_A


def write_nerfstudio() -> None:
    """A transforms.json as ns-process-data / Record3D write it: shared intrinsics at the top,
    OpenGL camera-to-world matrices, PNG images and uint16 mm depth."""
    d = _fresh("nerfstudio")
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z: its own inverse
    frames = []
    for i in NERFSTUDIO_FILE_ORDER:
        K = nerfstudio_K(i)
        image, depth, cam_to_world = _render(PHASES[i], K)
        name = f"frame_{i + 1:05d}.png"
        _imwrite(d / "images" / name, image[..., ::-1])
        _imwrite(d / "depth" / name, _depth_png(depth, 1000.0))
        frame = {
            "file_path": f"images/{name}",
            "transform_matrix": (cam_to_world @ gl_from_cv).tolist(),
            "depth_file_path": f"depth/{name}",
        }
        if i == 3:  # per-frame intrinsics override the top level's
            frame.update(fl_x=K[0, 0], fl_y=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5)
        frames.append(frame)
    meta = {
        "camera_model": "OPENCV",
        "fl_x": K_A[0, 0],
        "fl_y": K_A[1, 1],
        "cx": K_A[0, 2] + 0.5,  # nerfstudio's pixel centres are at +0.5
        "cy": K_A[1, 2] + 0.5,
        "w": SIZE[1],
        "h": SIZE[0],
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": frames,
    }
    (d / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")


def write_scannet() -> None:
    """A scan as SensReader's reader.py exports it: color/N.jpg, depth/N.png (uint16 mm, the
    depth camera's), pose/N.txt (camera-to-world; -inf when tracking was lost), intrinsic/."""
    d = _fresh("scannet")
    K_c, K_d = K_33(SCANNET_COLOR_INTRINSIC), K_33(SCANNET_DEPTH_INTRINSIC)
    phases = iter(PHASES)
    for n in SCANNET_IDS:
        phase = 0.5 if n == SCANNET_LOST else next(phases)  # the lost frame looks elsewhere
        image, _, cam_to_world = _render(phase, K_c, SCANNET_COLOR_SIZE)
        _, depth, _ = _render(phase, K_d, SCANNET_DEPTH_SIZE)
        _imwrite(d / "color" / f"{n}.jpg", image[..., ::-1], cv2.IMWRITE_JPEG_QUALITY, 95)
        _imwrite(d / "depth" / f"{n}.png", _depth_png(depth, 1000.0))
        (d / "pose").mkdir(exist_ok=True)
        if n == SCANNET_LOST:
            (d / "pose" / f"{n}.txt").write_text("-inf -inf -inf -inf\n" * 4)
        else:
            np.savetxt(d / "pose" / f"{n}.txt", cam_to_world, fmt="%f")
    intrinsic = d / "intrinsic"
    intrinsic.mkdir()
    for name, K in (("intrinsic_color", K_c), ("intrinsic_depth", K_d)):
        M = np.eye(4)
        M[:3, :3] = K
        np.savetxt(intrinsic / f"{name}.txt", M, fmt="%f")
    for name in ("extrinsic_color", "extrinsic_depth"):
        np.savetxt(intrinsic / f"{name}.txt", np.eye(4), fmt="%f")


def write_tum() -> None:
    """A TUM RGB-D sequence folder: rgb.txt, depth.txt, groundtruth.txt (timestamp tx ty tz
    qx qy qz qw, camera-to-world), PNG colour, uint16 depth in 1/5000 m, and (the images are
    not TUM's 640x480) a camera-intrinsics.txt."""
    d = _fresh("tum")
    rgb_lines = ["# color images", "# file: 'synthetic room'", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: 'synthetic room'", "# timestamp filename"]
    for i, phase in enumerate(TUM_PHASES):
        t_rgb = TUM_T0 + i * TUM_FRAME_S
        t_depth = t_rgb + TUM_DEPTH_LAG_S
        image, depth, _ = _render(phase, K_A)
        _imwrite(d / "rgb" / f"{t_rgb:.6f}.png", image[..., ::-1])
        _imwrite(d / "depth" / f"{t_depth:.6f}.png", _depth_png(depth, 5000.0))
        rgb_lines.append(f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png")
        depth_lines.append(f"{t_depth:.6f} depth/{t_depth:.6f}.png")
    gt_lines = ["# ground truth trajectory", "# file: 'synthetic room'"]
    gt_lines.append("# timestamp tx ty tz qx qy qz qw")
    sc = synthetic.scene(SEED)
    per_frame = round(TUM_FRAME_S / TUM_GT_S)
    for k in range(per_frame, (len(TUM_PHASES) - 1) * per_frame + 3):  # to 20 ms past the last
        t = TUM_T0 + k * TUM_GT_S
        T = sc.pose_at(tum_phase(t))
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()  # camera-to-world
        tx, ty, tz = T[:3, 3]
        gt_lines.append(f"{t:.6f} {tx:.6f} {ty:.6f} {tz:.6f} {qx:.6f} {qy:.6f} {qz:.6f} {qw:.6f}")
    (d / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (d / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (d / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    np.savetxt(d / "camera-intrinsics.txt", K_A)


def main() -> None:
    write_colmap()
    write_nerfstudio()
    write_scannet()
    write_tum()


if __name__ == "__main__":
    main()
