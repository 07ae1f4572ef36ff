"""Type stubs of the native module `gctnet._gctnet` (re-exported by `gctnet`)."""

from os import PathLike
from typing import Literal, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str
#: The keyword options of the robust stage (`robust_essential`, `Pruner(robust=...)`).
ROBUST_OPTIONS: list[str]
#: `(err_q, err_t)` of a pair without a pose: pi and pi/2 radians.
FAILED_POSE_ERROR: Tuple[float, float]

ArrayLike = npt.ArrayLike
F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]
Index = npt.NDArray[np.int64]
Path = Union[str, PathLike]

class RobustEstimate:
    """The robust estimate of E and the pose (camera-normalised coordinates)."""

    @property
    def essential(self) -> F64: ...
    @property
    def inlier_mask(self) -> Bool: ...
    @property
    def num_inliers(self) -> int: ...
    @property
    def R(self) -> F64: ...
    @property
    def t(self) -> F64: ...
    @property
    def pose_mask(self) -> Bool: ...
    @property
    def iterations(self) -> int: ...
    @property
    def score(self) -> float: ...

class RobustFundamental:
    """The robust fundamental matrix of pixel correspondences."""

    @property
    def fundamental(self) -> F64: ...
    @property
    def inlier_mask(self) -> Bool: ...
    @property
    def num_inliers(self) -> int: ...
    @property
    def planar(self) -> bool: ...
    @property
    def plane_inliers(self) -> int: ...
    @property
    def iterations(self) -> int: ...
    @property
    def score(self) -> float: ...
    def essential(self, K1: ArrayLike, K2: ArrayLike) -> F64: ...

class Pruned:
    """The outcome for one pair: the network's outputs, its decisions, and the pose of
    the pruner's pose method."""

    @property
    def logits(self) -> Tuple[F64, ...]: ...
    @property
    def w0(self) -> Optional[F64]: ...
    @property
    def w1(self) -> Optional[F64]: ...
    @property
    def keep(self) -> Tuple[Index, ...]: ...
    @property
    def final_kept(self) -> Index: ...
    @property
    def probability(self) -> F64: ...
    @property
    def sampling_scores(self) -> F64: ...
    @property
    def inlier_probabilities(self) -> F64: ...
    @property
    def network_essential(self) -> Optional[F64]: ...
    @property
    def epipolar_distance(self) -> Optional[F64]: ...
    @property
    def network_inlier_mask(self) -> Bool: ...
    @property
    def essential(self) -> Optional[F64]: ...
    @property
    def inlier_mask(self) -> Bool: ...
    @property
    def inliers(self) -> Index: ...
    @property
    def num_inliers(self) -> int: ...
    @property
    def R(self) -> Optional[F64]: ...
    @property
    def t(self) -> Optional[F64]: ...
    @property
    def pose_mask(self) -> Optional[Bool]: ...
    @property
    def robust(self) -> Optional[RobustEstimate]: ...
    @property
    def pose_from(self) -> str: ...
    @property
    def model(self) -> str: ...
    @property
    def fundamental(self) -> Optional[RobustFundamental]: ...
    @property
    def network_fundamental(self) -> Optional[F64]: ...
    def __len__(self) -> int: ...

class Pruner:
    """GCT-Net, loaded once: prunes putative matches and estimates E and the pose."""

    def __init__(
        self,
        weights: Union[Path, bytes, None] = None,
        backend: str = "fused",
        precision: str = "f32",
        threads: Optional[int] = None,
        *,
        pose: str = "robust",
        epipolar_threshold: float = 1e-4,
        robust: Optional[dict] = None,
        fundamental: Optional[dict] = None,
        bf16_kernel: Optional[str] = None,
    ) -> None: ...
    def prune(
        self,
        xs: ArrayLike,
        scores: Optional[ArrayLike] = None,
        sides: Optional[ArrayLike] = None,
    ) -> Pruned: ...
    def prune_pixels(
        self,
        px: ArrayLike,
        K1: ArrayLike,
        K2: ArrayLike,
        scores: Optional[ArrayLike] = None,
    ) -> Pruned: ...
    def prune_fundamental(
        self,
        px: ArrayLike,
        K1: Optional[ArrayLike] = None,
        K2: Optional[ArrayLike] = None,
        scores: Optional[ArrayLike] = None,
    ) -> Pruned: ...
    def prune_batch(
        self, pairs: Union[ArrayLike, Sequence[ArrayLike]]
    ) -> list[Pruned]: ...
    @property
    def precision(self) -> str: ...
    @property
    def backend(self) -> str: ...
    @property
    def threads(self) -> Optional[int]: ...
    @property
    def pose(self) -> str: ...
    @property
    def epipolar_threshold(self) -> float: ...
    @property
    def bf16_kernel(self) -> Optional[str]: ...
    @property
    def min_points(self) -> int: ...

def robust_essential(
    xs: ArrayLike,
    scores: Optional[ArrayLike] = None,
    inlier_probability: Optional[ArrayLike] = None,
    *,
    sampson_threshold: float = 1e-3,
    confidence: float = 0.9999,
    min_iterations: int = 1000,
    max_iterations: int = 100000,
    seed: int = 0,
    local_optimisation: bool = True,
    sprt: Literal["guided", "always", "never"] = "guided",
    selection_factor: float = 1.15,
    cheirality: bool = True,
    prior_floor: float = 0.1,
) -> RobustEstimate: ...
def robust_fundamental(
    px: ArrayLike,
    scores: Optional[ArrayLike] = None,
    inlier_probability: Optional[ArrayLike] = None,
    *,
    sampson_threshold: float = 1.0,
    confidence: float = 0.9999,
    min_iterations: int = 1000,
    max_iterations: int = 100000,
    seed: int = 0,
    local_optimisation: bool = True,
    sprt: Literal["guided", "always", "never"] = "always",
    selection_factor: float = 1.0,
    cheirality: bool = True,
    prior_floor: float = 0.1,
) -> RobustFundamental: ...

class ImageMatches:
    """Matches between two images and the pruner's decisions on them."""

    @property
    def pixels(self) -> F64: ...
    @property
    def xs(self) -> F64: ...
    @property
    def matches(self) -> Index: ...
    @property
    def distances(self) -> npt.NDArray[np.float32]: ...
    @property
    def ratios(self) -> npt.NDArray[np.float32]: ...
    @property
    def mutual(self) -> npt.NDArray[np.bool_]: ...
    @property
    def keypoints1(self) -> F64: ...
    @property
    def keypoints2(self) -> F64: ...
    @property
    def K1(self) -> F64: ...
    @property
    def K2(self) -> F64: ...
    @property
    def intrinsics_guessed(self) -> bool: ...
    @property
    def pruned(self) -> Pruned: ...
    def __len__(self) -> int: ...

def match_images(
    path1: Path,
    path2: Path,
    K1: Optional[ArrayLike] = None,
    K2: Optional[ArrayLike] = None,
    *,
    model: Optional[str] = None,
    pruner: Optional[Pruner] = None,
    max_keypoints: int = 2000,
    ratio: Optional[float] = None,
    contrast_threshold: float = 1e-5,
    upsample: bool = True,
) -> ImageMatches: ...

class Pair:
    """One pair of an evaluation set."""

    @property
    def name(self) -> str: ...
    @property
    def file(self) -> str: ...
    @property
    def xs(self) -> F64: ...
    @property
    def labels(self) -> Bool: ...
    @property
    def R(self) -> F64: ...
    @property
    def t(self) -> F64: ...
    @property
    def K(self) -> Optional[Tuple[F64, F64]]: ...
    def __len__(self) -> int: ...

class Dataset:
    """An evaluation set with ground truth (OANet-format HDF5 or a directory of .npz)."""

    def __init__(self, path: Path) -> None: ...
    def __len__(self) -> int: ...
    def __getitem__(self, index: int) -> Pair: ...
    def read(self, index: int) -> Pair: ...
    @property
    def path(self) -> str: ...

def pose_error(
    R: ArrayLike, t: ArrayLike, R_gt: ArrayLike, t_gt: ArrayLike
) -> Tuple[float, float]: ...
def precision_recall_f1(
    predicted: ArrayLike, labels: ArrayLike
) -> Tuple[float, float, float]: ...
def summarise(
    err_q: ArrayLike,
    err_t: ArrayLike,
    *,
    failed: Optional[ArrayLike] = None,
    precision: Optional[ArrayLike] = None,
    recall: Optional[ArrayLike] = None,
    f1: Optional[ArrayLike] = None,
    ms: Optional[ArrayLike] = None,
) -> dict: ...
