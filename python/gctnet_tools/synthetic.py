"""Synthetic two-view correspondence sets that look like SIFT nearest-neighbour matches.

Training data for GCT-Net when no image collection is at hand. Each pair:

* Cameras: image width 640-1600 px (landscape or portrait), focal 500-2000 px (with
  a field of view of at most ~100 deg), principal point near the centre; the second
  camera is the same camera half of the time.
* Pose: camera 2 sits at a baseline of 2-40 % of the median scene depth in a random
  direction with lateral and forward components, looks at the scene (rotation then
  up to ~30 deg, from the look-at, a small random tilt and a roll). With
  `stereo_rig_prob` > 0, that share of the pairs is a stereo rig instead: camera 2
  beside camera 1 along its x axis (the same baseline range), optical axes nearly
  parallel (rotation up to `rig_max_rotation_deg`), as calibrated stereo cameras
  are; off (0) by default.
* Scene: 1-4 planes at different depths and tilts; keypoints in image 1 are
  clustered (Gaussian blobs, each blob on one plane) plus a uniform share on the
  background plane, as SIFT keypoints cluster on textured regions.
* Inliers: visible scene points seen in both views, with 0.5-1.5 px Gaussian noise.
* Outliers, 50-95 % of the N rows, of four kinds in per-pair random proportions:
  uniform (a keypoint of image 1 matched to a random point of image 2), nearby
  wrong keypoint (the true match displaced by 8-60 px), repeated structure (the
  true match displaced by a per-pair period vector times +-1 or +-2) and
  near-epipolar (the true match slid along its epipolar line and pushed just off
  it, to a GT symmetric epipolar distance of ~1.4-16x the threshold).
* Labels as the authors define them: GT symmetric epipolar distance (docs/architecture.md,
  "Symmetric epipolar distance") < 1e-4 on the noisy normalised coordinates. So an
  outlier that by chance lies on its epipolar line is labelled an inlier, as in
  the authors' data.

Convention (docs/architecture.md, "Geometry"): X2 = R X1 + t, E = [t]x R, x2^T E x1 = 0,
rows (x1, y1, x2, y2) in camera-normalised coordinates. t is returned unit length.

Everything is batched torch in float64 on the generator's device, so the same code
feeds a GPU training loop; `xs` is cast to the requested dtype at the end.
"""

from __future__ import annotations

import dataclasses
import math

import torch

EPI_THRESHOLD = 1e-4
VALIDATION_SEED = 20240207

KIND_INLIER = 0  # built as a true match (its label still comes from the GT distance)
KIND_UNIFORM = 1
KIND_NEARBY = 2
KIND_REPEATED = 3
KIND_NEAR_EPIPOLAR = 4


@dataclasses.dataclass
class SyntheticConfig:
    width: tuple[float, float] = (640.0, 1600.0)
    aspect: tuple[float, float] = (0.56, 0.8)  # short side / long side
    portrait_prob: float = 0.2
    focal: tuple[float, float] = (500.0, 2000.0)
    min_focal_per_width: float = 0.42  # horizontal field of view <= ~100 deg
    same_camera_prob: float = 0.5
    depth: tuple[float, float] = (4.0, 40.0)  # plane depths, arbitrary units
    baseline_per_depth: tuple[float, float] = (0.02, 0.4)
    max_tilt_deg: float = 5.0
    max_roll_deg: float = 10.0
    max_planes: int = 4
    max_plane_tilt_deg: float = 50.0
    clusters: tuple[int, int] = (4, 24)
    cluster_sigma: tuple[float, float] = (0.015, 0.08)  # of the image width
    uniform_keypoint_share: float = 0.2
    noise_px: tuple[float, float] = (0.5, 1.5)
    outlier_ratio: tuple[float, float] = (0.5, 0.95)
    nearby_px: tuple[float, float] = (8.0, 60.0)
    period_px: tuple[float, float] = (15.0, 80.0)
    near_epipolar_factor: tuple[float, float] = (1.2, 4.0)  # sqrt(ed / threshold)
    along_epipolar_px: tuple[float, float] = (10.0, 150.0)
    n_virtual: int = 200
    stereo_rig_prob: float = 0.0
    rig_max_rotation_deg: float = 2.0
    rig_offset: float = 0.1  # y and z of the rig's baseline direction, of its x
    oversample: float = 2.0


@dataclasses.dataclass
class PairBatch:
    xs: torch.Tensor  # [B, 1, N, 4] camera-normalised (x1, y1, x2, y2)
    labels: torch.Tensor  # [B, N] bool, ed < EPI_THRESHOLD
    ed: torch.Tensor  # [B, N] float64 GT symmetric epipolar distance
    R: torch.Tensor  # [B, 3, 3] float64
    t: torch.Tensor  # [B, 3] float64, unit
    virt: torch.Tensor  # [B, V, 4] noise-free GT correspondences (essential loss)
    K1: torch.Tensor  # [B, 3, 3]
    K2: torch.Tensor  # [B, 3, 3]
    size1: torch.Tensor  # [B, 2] (width, height) px
    size2: torch.Tensor  # [B, 2]
    kind: torch.Tensor  # [B, N] int8, KIND_* of how each row was built
    pixels: torch.Tensor  # [B, N, 4] the same rows in pixels

    def to(self, device) -> "PairBatch":
        return PairBatch(
            **{
                f.name: getattr(self, f.name).to(device)
                for f in dataclasses.fields(self)
            }
        )

    def slice(self, start: int, stop: int) -> "PairBatch":
        return PairBatch(
            **{
                f.name: getattr(self, f.name)[start:stop]
                for f in dataclasses.fields(self)
            }
        )

    @staticmethod
    def cat(batches: list["PairBatch"]) -> "PairBatch":
        return PairBatch(
            **{
                f.name: torch.cat([getattr(b, f.name) for b in batches])
                for f in dataclasses.fields(PairBatch)
            }
        )


def skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrix."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [
            torch.stack([z, -v[..., 2], v[..., 1]], -1),
            torch.stack([v[..., 2], z, -v[..., 0]], -1),
            torch.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def essential_from_pose(r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[B,3,3], [B,3] -> unit-Frobenius E = [t]x R, [B,3,3]."""
    e = skew(t) @ r
    return e / e.flatten(1).norm(dim=1)[:, None, None]


def symmetric_epipolar_distance(x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """x [B,N,4], e [B,3,3] -> [B,N] (docs/architecture.md, "Symmetric epipolar distance")."""
    ones = torch.ones_like(x[..., :1])
    x1 = torch.cat([x[..., 0:2], ones], -1)
    x2 = torch.cat([x[..., 2:4], ones], -1)
    ex1 = x1 @ e.transpose(1, 2)
    etx2 = x2 @ e
    num = (x2 * ex1).sum(-1) ** 2
    return num * (
        1.0 / (ex1[..., 0] ** 2 + ex1[..., 1] ** 2 + 1e-15)
        + 1.0 / (etx2[..., 0] ** 2 + etx2[..., 1] ** 2 + 1e-15)
    )


def rodrigues(axis_angle: torch.Tensor) -> torch.Tensor:
    """[B,3] rotation vectors -> [B,3,3]."""
    theta = axis_angle.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = skew(axis_angle / theta)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    s = torch.sin(theta)[..., None]
    c = torch.cos(theta)[..., None]
    return eye + s * k + (1 - c) * (k @ k)


class _Rng:
    """Uniform / normal draws from one torch.Generator, all float64 on its device."""

    def __init__(self, generator: torch.Generator):
        self.g = generator
        self.device = generator.device

    def uniform(self, shape, lo, hi) -> torch.Tensor:
        u = torch.rand(shape, generator=self.g, device=self.device, dtype=torch.float64)
        return lo + (hi - lo) * u

    def log_uniform(self, shape, lo, hi) -> torch.Tensor:
        return torch.exp(self.uniform(shape, math.log(lo), math.log(hi)))

    def normal(self, shape) -> torch.Tensor:
        return torch.randn(
            shape, generator=self.g, device=self.device, dtype=torch.float64
        )

    def integers(self, shape, lo, hi_per_row: torch.Tensor) -> torch.Tensor:
        """Integers in [lo, hi) with hi per row ([B] tensor, broadcast over shape[1:])."""
        u = self.uniform(shape, 0.0, 1.0)
        hi = hi_per_row.to(device=self.device, dtype=torch.float64)
        hi = hi.reshape((-1,) + (1,) * (len(shape) - 1))
        return (lo + (u * (hi - lo)).floor()).clamp_max(hi - 1).long()


def _cameras(rng: _Rng, b: int, cfg: SyntheticConfig):
    long_side = rng.uniform((b,), *cfg.width)
    short_side = long_side * rng.uniform((b,), *cfg.aspect)
    portrait = rng.uniform((b,), 0, 1) < cfg.portrait_prob
    w = torch.where(portrait, short_side, long_side).round()
    h = torch.where(portrait, long_side, short_side).round()
    f_lo = torch.maximum(torch.full_like(w, cfg.focal[0]), cfg.min_focal_per_width * w)
    f = f_lo + (cfg.focal[1] - f_lo).clamp_min(0) * rng.uniform((b,), 0, 1)
    cx = w / 2 + 0.01 * w * rng.normal((b,))
    cy = h / 2 + 0.01 * h * rng.normal((b,))
    k = torch.zeros((b, 3, 3), dtype=torch.float64, device=rng.device)
    k[:, 0, 0] = f
    k[:, 1, 1] = f
    k[:, 0, 2] = cx
    k[:, 1, 2] = cy
    k[:, 2, 2] = 1.0
    return k, torch.stack([w, h], -1)


def _unproject(k: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """[B,3,3], [B,M,2] px -> rays [B,M,3] with z = 1."""
    x = (uv[..., 0] - k[:, None, 0, 2]) / k[:, None, 0, 0]
    y = (uv[..., 1] - k[:, None, 1, 2]) / k[:, None, 1, 1]
    return torch.stack([x, y, torch.ones_like(x)], -1)


def _project(k: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    z = xyz[..., 2]
    u = k[:, None, 0, 0] * xyz[..., 0] / z + k[:, None, 0, 2]
    v = k[:, None, 1, 1] * xyz[..., 1] / z + k[:, None, 1, 2]
    return torch.stack([u, v], -1)


def _to_normalised(k: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    return _unproject(k, uv)[..., :2]


def _inside(uv: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    return (
        (uv[..., 0] >= 0)
        & (uv[..., 1] >= 0)
        & (uv[..., 0] <= size[:, None, 0] - 1)
        & (uv[..., 1] <= size[:, None, 1] - 1)
    )


def _clustered_keypoints(
    rng: _Rng, b: int, m: int, size: torch.Tensor, cfg: SyntheticConfig
):
    """Pixel positions [B,M,2] in image 1 and each one's cluster (-1: uniform)."""
    cmax = cfg.clusters[1]
    n_clusters = rng.integers((b,), cfg.clusters[0], torch.full((b,), cmax + 1))
    centres = rng.uniform((b, cmax, 2), 0, 1) * size[:, None, :]
    sigma = rng.log_uniform((b, cmax), *cfg.cluster_sigma) * size[:, None, 0]
    cluster = rng.integers((b, m), 0, n_clusters)
    uniform = rng.uniform((b, m), 0, 1) < cfg.uniform_keypoint_share
    c = torch.gather(centres, 1, cluster[..., None].expand(-1, -1, 2))
    s = torch.gather(sigma, 1, cluster)
    uv = c + s[..., None] * rng.normal((b, m, 2))
    uv = torch.where(
        uniform[..., None], rng.uniform((b, m, 2), 0, 1) * size[:, None, :], uv
    )
    uv = torch.minimum(uv.clamp_min(0), size[:, None, :] - 1)
    return uv, torch.where(uniform, torch.full_like(cluster, -1), cluster)


def _look_at(c2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World-to-camera rotation of a camera at c2 looking at target, y kept down."""
    z = target - c2
    z = z / z.norm(dim=-1, keepdim=True)
    y_ref = torch.zeros_like(z)
    y_ref[:, 1] = 1.0
    x = torch.linalg.cross(y_ref, z)
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], 1)


def generate(
    batch: int,
    n: int,
    generator: torch.Generator,
    config: SyntheticConfig | None = None,
    dtype: torch.dtype = torch.float32,
) -> PairBatch:
    """`batch` pairs of `n` correspondences each, on the generator's device."""
    if batch < 1 or n < 8:
        raise ValueError(f"need batch >= 1 and n >= 8, got batch={batch}, n={n}")
    cfg = config or SyntheticConfig()
    rng = _Rng(generator)
    dev = rng.device
    b = batch
    m = max(n, int(math.ceil(cfg.oversample * n)))

    k1, size1 = _cameras(rng, b, cfg)
    k2_own, size2_own = _cameras(rng, b, cfg)
    same = (rng.uniform((b,), 0, 1) < cfg.same_camera_prob)[:, None]
    k2 = torch.where(same[..., None], k1, k2_own)
    size2 = torch.where(same, size1, size2_own)

    # Scene planes: plane 0 is the background (the farthest); plane p passes through
    # the point at depth d_p on the ray of a random image point, normal tilted from -z.
    p = cfg.max_planes
    n_planes = rng.integers((b,), 1, torch.full((b,), p + 1))
    depth = rng.log_uniform((b, p), *cfg.depth)
    depth = torch.sort(depth, dim=1, descending=True).values
    anchor = (
        _unproject(k1, rng.uniform((b, p, 2), 0, 1) * size1[:, None, :])
        * depth[..., None]
    )
    tilt_axis = torch.cat(
        [
            rng.normal((b, p, 2)),
            torch.zeros((b, p, 1), dtype=torch.float64, device=dev),
        ],
        -1,
    )
    tilt_axis = tilt_axis / tilt_axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    tilt = rng.uniform((b, p, 1), 0, math.radians(cfg.max_plane_tilt_deg))
    rot = rodrigues((tilt_axis * tilt).reshape(-1, 3)).reshape(b, p, 3, 3)
    minus_z = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64, device=dev)
    normal = rot @ minus_z
    offset = (normal * anchor).sum(-1)  # n . X = offset on the plane

    # Keypoints in image 1 and their scene points.
    uv1_true, cluster = _clustered_keypoints(rng, b, m, size1, cfg)
    cmax = cfg.clusters[1]
    plane_of_cluster = rng.integers((b, cmax), 0, n_planes)
    plane = torch.where(
        cluster >= 0,
        torch.gather(plane_of_cluster, 1, cluster.clamp_min(0)),
        torch.zeros_like(cluster),
    )
    ray = _unproject(k1, uv1_true)
    pn = torch.gather(normal, 1, plane[..., None].expand(-1, -1, 3))
    po = torch.gather(offset, 1, plane)
    lam = po / (pn * ray).sum(-1)
    # Grazing rays hit a plane far away (or behind): keep such points at a bounded
    # depth; they remain valid scene points, only off their plane.
    lam = torch.where(lam > 0, lam, torch.full_like(lam, cfg.depth[1]))
    lam = lam.clamp(0.5 * cfg.depth[0], 2.0 * cfg.depth[1])
    pts = ray * lam[..., None]

    # Relative pose: camera centre c2 in camera-1 coordinates, looking at the scene.
    d_med = depth.gather(1, (n_planes - 1)[:, None] // 2)[:, 0]
    direction = rng.normal((b, 3)) * torch.tensor(
        [1.0, 0.4, 0.8], dtype=torch.float64, device=dev
    )
    direction = direction / direction.norm(dim=-1, keepdim=True)
    c2 = direction * (rng.log_uniform((b,), *cfg.baseline_per_depth) * d_med)[:, None]
    target = torch.stack([torch.zeros_like(d_med), torch.zeros_like(d_med), d_med], -1)
    target = target + 0.1 * d_med[:, None] * rng.normal((b, 3))
    r = _look_at(c2, target)
    small = rng.normal((b, 3)) * torch.tensor(
        [1.0, 1.0, 0.0], dtype=torch.float64, device=dev
    )
    small = (
        small
        / small.norm(dim=-1, keepdim=True)
        * rng.uniform((b, 1), 0, math.radians(cfg.max_tilt_deg))
    )
    roll = torch.zeros((b, 3), dtype=torch.float64, device=dev)
    roll[:, 2] = rng.uniform(
        (b,), -math.radians(cfg.max_roll_deg), math.radians(cfg.max_roll_deg)
    )
    r = rodrigues(roll) @ rodrigues(small) @ r
    if cfg.stereo_rig_prob > 0:
        # Drawn only when asked for, so that the default stream (and every set made
        # from it) stays as it was.
        rig = rng.uniform((b,), 0, 1) < cfg.stereo_rig_prob
        side = rng.normal((b, 3)) * cfg.rig_offset
        side[:, 0] = torch.where(rng.uniform((b,), 0, 1) < 0.5, -1.0, 1.0)
        side = side / side.norm(dim=-1, keepdim=True)
        c2_rig = side * c2.norm(dim=-1, keepdim=True)
        axis = rng.normal((b, 3))
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        angle = rng.uniform((b, 1), 0, math.radians(cfg.rig_max_rotation_deg))
        r_rig = rodrigues(axis * angle)
        c2 = torch.where(rig[:, None], c2_rig, c2)
        r = torch.where(rig[:, None, None], r_rig, r)
    t = -(r @ c2[..., None])[..., 0]
    t_unit = t / t.norm(dim=-1, keepdim=True)

    pts2 = pts @ r.transpose(1, 2) + t[:, None, :]
    uv2_true = _project(k2, pts2)
    visible = (pts2[..., 2] > 1e-6) & _inside(uv2_true, size2)

    # Visible candidates first (stable), then cut to n rows.
    order = torch.sort((~visible).to(torch.int8), dim=1, stable=True).indices[:, :n]
    uv1_true = torch.gather(uv1_true, 1, order[..., None].expand(-1, -1, 2))
    uv2_true = torch.gather(uv2_true, 1, order[..., None].expand(-1, -1, 2))
    visible = torch.gather(visible, 1, order)

    ratio = rng.uniform((b,), *cfg.outlier_ratio)
    n_true = ((1.0 - ratio) * n).round().long()
    n_true = torch.minimum(n_true, visible.sum(1))
    slot = torch.arange(n, device=dev)[None, :]
    is_true = slot < n_true[:, None]

    # Outlier kinds in per-pair proportions.
    mix = rng.uniform((b, 4), 0.05, 1.0)
    kind_cum = torch.cumsum(mix / mix.sum(1, keepdim=True), 1)
    u = rng.uniform((b, n), 0, 1)
    kind = 1 + (u[..., None] > kind_cum[:, None, :]).sum(-1).clamp_max(3)
    # Displacement-based kinds need a true image-2 position inside the image.
    kind = torch.where(
        visible | (kind == KIND_UNIFORM), kind, torch.full_like(kind, KIND_UNIFORM)
    )
    kind = torch.where(is_true, torch.zeros_like(kind), kind)

    uv2 = uv2_true.clone()
    # Uniform: a random point of image 2.
    uv2_uniform = rng.uniform((b, n, 2), 0, 1) * size2[:, None, :]
    # Nearby wrong keypoint.
    ang = rng.uniform((b, n), 0, 2 * math.pi)
    rad = rng.uniform((b, n), *cfg.nearby_px)
    uv2_nearby = uv2_true + rad[..., None] * torch.stack(
        [torch.cos(ang), torch.sin(ang)], -1
    )
    # Repeated structure: two period vectors per pair, multiples +-1, +-2.
    pang = rng.uniform((b, 2), 0, 2 * math.pi)
    plen = rng.uniform((b, 2), *cfg.period_px)
    period = plen[..., None] * torch.stack([torch.cos(pang), torch.sin(pang)], -1)
    which = rng.integers((b, n), 0, torch.full((b,), 2))
    mult = rng.integers((b, n), 1, torch.full((b,), 3)).to(torch.float64)
    mult = mult * torch.where(rng.uniform((b, n), 0, 1) < 0.5, -1.0, 1.0)
    uv2_repeat = uv2_true + mult[..., None] * torch.gather(
        period, 1, which[..., None].expand(-1, -1, 2)
    )
    # Near-epipolar: slide along the epipolar line of the true match, then push off
    # it so that ed ~ factor^2 * threshold.
    e_gt = essential_from_pose(r, t_unit)
    x1n_true = _to_normalised(k1, uv1_true)
    x2n_true = _to_normalised(k2, uv2_true)
    ones = torch.ones_like(x1n_true[..., :1])
    line = torch.cat([x1n_true, ones], -1) @ e_gt.transpose(1, 2)  # l = E x1 in image 2
    lnorm = line[..., 0:2].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    perp = line[..., 0:2] / lnorm
    along = torch.stack([-perp[..., 1], perp[..., 0]], -1)
    f2 = k2[:, None, 0, 0, None]
    slide_px = rng.uniform((b, n), *cfg.along_epipolar_px) * torch.where(
        rng.uniform((b, n), 0, 1) < 0.5, -1.0, 1.0
    )
    x2n_slid = x2n_true + along * (slide_px[..., None] / f2)
    lt = torch.cat([x2n_slid, ones], -1) @ e_gt  # E^T x2
    ltn2 = (lt[..., 0:2] ** 2).sum(-1)
    factor = rng.uniform((b, n), *cfg.near_epipolar_factor)
    # ed = d^2 |l|^2 (1/|l|^2 + 1/|l'|^2) for a point at normalised distance d from l.
    d_off = factor * torch.sqrt(
        EPI_THRESHOLD / (1.0 + lnorm[..., 0] ** 2 / ltn2.clamp_min(1e-12))
    )
    sign = torch.where(rng.uniform((b, n), 0, 1) < 0.5, -1.0, 1.0)
    x2n_near = x2n_slid + perp * (sign * d_off)[..., None]
    uv2_near = torch.stack(
        [
            x2n_near[..., 0] * k2[:, None, 0, 0] + k2[:, None, 0, 2],
            x2n_near[..., 1] * k2[:, None, 1, 1] + k2[:, None, 1, 2],
        ],
        -1,
    )

    kinds = kind[..., None]
    uv2 = torch.where(kinds == KIND_UNIFORM, uv2_uniform, uv2)
    uv2 = torch.where(kinds == KIND_NEARBY, uv2_nearby, uv2)
    uv2 = torch.where(kinds == KIND_REPEATED, uv2_repeat, uv2)
    uv2 = torch.where(kinds == KIND_NEAR_EPIPOLAR, uv2_near, uv2)
    # A displaced match that left image 2 becomes a uniform one: SIFT matches lie
    # inside the image.
    outside = ~_inside(uv2, size2) & (kind != KIND_INLIER)
    uv2 = torch.where(outside[..., None], uv2_uniform, uv2)
    kind = torch.where(outside, torch.full_like(kind, KIND_UNIFORM), kind)

    # Keypoint localisation noise on every row (both images), per-pair sigma.
    sigma = rng.uniform((b, 1, 1), *cfg.noise_px)
    uv1 = uv1_true + sigma * rng.normal((b, n, 2))
    uv2 = uv2 + sigma * rng.normal((b, n, 2))
    uv1 = torch.minimum(uv1.clamp_min(0), size1[:, None, :] - 1)
    uv2 = torch.minimum(uv2.clamp_min(0), size2[:, None, :] - 1)

    # Shuffle the rows so that row order carries no information.
    perm = torch.argsort(rng.uniform((b, n), 0, 1), dim=1)
    uv1 = torch.gather(uv1, 1, perm[..., None].expand(-1, -1, 2))
    uv2 = torch.gather(uv2, 1, perm[..., None].expand(-1, -1, 2))
    kind = torch.gather(kind, 1, perm)

    x = torch.cat([_to_normalised(k1, uv1), _to_normalised(k2, uv2)], -1)
    ed = symmetric_epipolar_distance(x, e_gt)

    # Virtual correspondences for the essential-matrix loss: random image-1 points
    # at random depths, projected exactly (no visibility needed: x2^T E x1 = 0
    # holds for the projective point either way).
    v = cfg.n_virtual
    vray = _unproject(k1, rng.uniform((b, v, 2), 0, 1) * size1[:, None, :])
    vpts = vray * rng.log_uniform((b, v, 1), *cfg.depth)
    vpts2 = vpts @ r.transpose(1, 2) + t[:, None, :]
    virt = torch.cat([vray[..., :2], vpts2[..., :2] / vpts2[..., 2:3]], -1)

    return PairBatch(
        xs=x.to(dtype)[:, None],
        labels=ed < EPI_THRESHOLD,
        ed=ed,
        R=r,
        t=t_unit,
        virt=virt.to(dtype),
        K1=k1,
        K2=k2,
        size1=size1,
        size2=size2,
        kind=kind.to(torch.int8),
        pixels=torch.cat([uv1, uv2], -1),
    )


def validation_set(
    num_pairs: int = 64,
    n: int = 2000,
    seed: int = VALIDATION_SEED,
    chunk: int = 16,
    config: SyntheticConfig | None = None,
    dtype: torch.dtype = torch.float32,
) -> PairBatch:
    """The fixed held-out set: always generated on the CPU, so it is the same set
    whatever device trains; chunked so that memory stays small."""
    g = torch.Generator(device="cpu")
    g.manual_seed(seed)
    parts = []
    done = 0
    while done < num_pairs:
        step = min(chunk, num_pairs - done)
        parts.append(generate(step, n, g, config, dtype))
        done += step
    return PairBatch.cat(parts)
