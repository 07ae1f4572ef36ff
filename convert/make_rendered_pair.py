"""Render a synthetic image pair with a known relative pose, for testing image matching.

The scene is piecewise planar and not a single plane (a plane would make the
eight-point system degenerate): a ridge of two textured walls meeting at x = 0,
with a textured square floating in front of it. Textures are grey images that
the scikit-image wheel ships, so nothing is downloaded. Each view is ray cast at
SUPERSAMPLE x the output resolution, the texture sampled bilinearly, then
averaged down (INTER_AREA), which keeps the textures free of aliasing.

Conventions (docs/architecture.md, "Geometry"): camera 1 is the world frame, camera 2
has X2 = R X1 + t, so x2^T E x1 = 0 with E = [t]x R; t is stored unit-length.

Run:  .venv/bin/python convert/make_rendered_pair.py [--out testdata/rendered]
The output is deterministic (no random numbers; fixed OpenCV resampling).
"""

import argparse
import json
import pathlib

import cv2
import numpy as np
import skimage
import skimage.data

WIDTH, HEIGHT = 320, 240
FOCAL_PX = 300.0
SUPERSAMPLE = 3
# Camera 2: rotated by these angles (degrees, about x then y) and centred at C2
# in camera 1's frame (metres); the scene is 3 to 6 m away.
ROT_X_DEG = 2.0
ROT_Y_DEG = 5.0
C2 = np.array([0.6, -0.05, 0.1])


def intrinsics() -> np.ndarray:
    """K1, K2 as a [2, 3, 3] float64 array (the same camera twice)."""
    k = np.array(
        [[FOCAL_PX, 0.0, WIDTH / 2.0], [0.0, FOCAL_PX, HEIGHT / 2.0], [0.0, 0.0, 1.0]]
    )
    return np.stack([k, k])


def rotation() -> np.ndarray:
    ax, ay = np.deg2rad(ROT_X_DEG), np.deg2rad(ROT_Y_DEG)
    rx = np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(ax), -np.sin(ax)], [0.0, np.sin(ax), np.cos(ax)]]
    )
    ry = np.array(
        [[np.cos(ay), 0.0, np.sin(ay)], [0.0, 1.0, 0.0], [-np.sin(ay), 0.0, np.cos(ay)]]
    )
    return ry @ rx


def gt_pose() -> tuple[np.ndarray, np.ndarray]:
    """R and unit t with X2 = R X1 + t (camera 2 centred at C2)."""
    r = rotation()
    t = -r @ C2
    return r, t / np.linalg.norm(t)


def textures() -> list[np.ndarray]:
    """Grey float32 textures in 0..255, one per plane."""
    gravel = skimage.data.gravel().astype(np.float32)
    brick = skimage.data.brick().astype(np.float32)
    camera = skimage.data.camera().astype(np.float32)
    return [gravel, brick, camera]


def planes() -> list[dict]:
    """Each plane: a point, two in-plane unit axes e1, e2, and its extent in metres
    along them (u in [0, w], v in [0, h]); the texture index, its texels per metre and
    the texel where (u, v) = (0, 0) lands."""
    s = 1.0 / np.sqrt(1.0 + 0.8**2)
    # The ridge: z = 5 - 0.8 |x| for x in [-3, 3], y in [-2, 2].
    left = {
        "p0": np.array([-3.0, -2.0, 5.0 - 0.8 * 3.0]),
        "e1": np.array([s, 0.0, 0.8 * s]),
        "e2": np.array([0.0, 1.0, 0.0]),
        "extent": (3.0 / s, 4.0),
        "texture": 0,
        "texels_per_m": 110.0,
        "texel_origin": (0.0, 0.0),
    }
    right = {
        "p0": np.array([0.0, -2.0, 5.0]),
        "e1": np.array([s, 0.0, -0.8 * s]),
        "e2": np.array([0.0, 1.0, 0.0]),
        "extent": (3.0 / s, 4.0),
        "texture": 1,
        "texels_per_m": 110.0,
        "texel_origin": (0.0, 0.0),
    }
    # A square floating in front, turned 20 degrees about y.
    a = np.deg2rad(20.0)
    square = {
        "p0": np.array([-1.2, -0.1, 3.0]),
        "e1": np.array([np.cos(a), 0.0, np.sin(a)]),
        "e2": np.array([0.0, 1.0, 0.0]),
        "extent": (0.9, 0.9),
        "texture": 2,
        "texels_per_m": 420.0,
        "texel_origin": (90.0, 40.0),
    }
    return [left, right, square]


def render(centre: np.ndarray, r_world_to_cam: np.ndarray) -> np.ndarray:
    """One uint8 grey view of the scene from a camera at `centre` (world frame) whose
    rotation maps world directions to camera directions."""
    w, h = WIDTH * SUPERSAMPLE, HEIGHT * SUPERSAMPLE
    f = FOCAL_PX * SUPERSAMPLE
    # Pixel centres of the supersampled grid, mapped so that averaging down lands
    # on the output grid's pixel centres.
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack(
        [(u - WIDTH * SUPERSAMPLE / 2.0) / f, (v - HEIGHT * SUPERSAMPLE / 2.0) / f]
        + [np.ones_like(u)],
        axis=-1,
    )
    d = d_cam @ r_world_to_cam  # rows: R^T d_cam, camera to world
    best = np.full((h, w), np.inf)
    value = np.full((h, w), 128.0, dtype=np.float32)
    tex = textures()
    for pl in planes():
        n = np.cross(pl["e1"], pl["e2"])
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((pl["p0"] - centre) @ n) / denom
        x = centre + s[..., None] * d
        pu = (x - pl["p0"]) @ pl["e1"]
        pv = (x - pl["p0"]) @ pl["e2"]
        hit = (
            np.isfinite(s)
            & (s > 0)
            & (s < best)
            & (pu >= 0)
            & (pu <= pl["extent"][0])
            & (pv >= 0)
            & (pv <= pl["extent"][1])
        )
        t = tex[pl["texture"]]
        map_x = (pu * pl["texels_per_m"] + pl["texel_origin"][0]).astype(np.float32)
        map_y = (pv * pl["texels_per_m"] + pl["texel_origin"][1]).astype(np.float32)
        sampled = cv2.remap(
            t, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
        )
        value = np.where(hit, sampled, value)
        best = np.where(hit, s, best)
    small = cv2.resize(value, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def build() -> dict:
    r = rotation()
    left = render(np.zeros(3), np.eye(3))
    right = render(C2, r)
    rr, t = gt_pose()
    meta = {
        "made_by": "convert/make_rendered_pair.py",
        "source": "ray-cast piecewise-planar scene textured with skimage.data gravel, "
        f"brick and camera (scikit-image {skimage.__version__}), OpenCV {cv2.__version__}",
        "image_size_wh": [WIDTH, HEIGHT],
        "K1": intrinsics()[0].tolist(),
        "K2": intrinsics()[1].tolist(),
        "R": rr.tolist(),
        "t": t.tolist(),
        "camera2_centre_m": C2.tolist(),
        "convention": "X2 = R X1 + t; x2^T E x1 = 0; image 1 is left.png",
    }
    return {"left": left, "right": right, "K1K2": intrinsics(), "meta": meta}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_out = (
        pathlib.Path(__file__).resolve().parent.parent / "testdata" / "rendered"
    )
    parser.add_argument("--out", type=pathlib.Path, default=default_out)
    args = parser.parse_args()
    data = build()
    args.out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out / "left.png"), data["left"])
    cv2.imwrite(str(args.out / "right.png"), data["right"])
    np.save(args.out / "K1K2.npy", data["K1K2"])
    with open(args.out / "gt.json", "w") as f:
        json.dump(data["meta"], f, indent=2)
        f.write("\n")
    print(f"wrote {args.out}: {WIDTH}x{HEIGHT}, t = {data['meta']['t']}")


if __name__ == "__main__":
    main()
