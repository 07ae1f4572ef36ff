"""gctnet: GCT-Net correspondence pruning, essential matrix and relative pose, from the
Rust library (no PyTorch at run time).

    import gctnet
    pruner = gctnet.Pruner()                 # the bundled weights, fused CPU engine, f32
    pruned = pruner.prune(xs)                # xs: [N, 4] camera-normalised matches
    pruned.inlier_mask, pruned.R, pruned.t   # NumPy arrays

`Pruner` runs the network and the robust stage (the same options and defaults as the
Rust library and `gct-infer`), `Pruner.prune_fundamental` the fundamental matrix of
uncalibrated images' pixels; `robust_essential` and `robust_fundamental` are the robust
stage alone;
`match_images` detects and matches SIFT in two images and prunes the matches;
`Dataset`, `pose_error` and `summarise` evaluate as `gct-infer eval` does; `gctnet.ray`
runs a whole evaluation set on a Ray cluster. Errors are the classes of
`gctnet.errors`.
"""

from . import errors
from ._gctnet import (
    FAILED_POSE_ERROR,
    ROBUST_OPTIONS,
    Dataset,
    ImageMatches,
    Pair,
    Pruned,
    Pruner,
    RobustEstimate,
    RobustFundamental,
    __version__,
    match_images,
    pose_error,
    precision_recall_f1,
    robust_essential,
    robust_fundamental,
    summarise,
)
from .errors import (
    DataError,
    DatasetError,
    DeviceError,
    GctnetError,
    GeometryError,
    ImageError,
    InputError,
    InternalError,
    InvalidOptionError,
    UnsupportedError,
    WeightsError,
)

__all__ = [
    "FAILED_POSE_ERROR",
    "ROBUST_OPTIONS",
    "Dataset",
    "ImageMatches",
    "Pair",
    "Pruned",
    "Pruner",
    "RobustEstimate",
    "RobustFundamental",
    "__version__",
    "match_images",
    "pose_error",
    "precision_recall_f1",
    "robust_essential",
    "robust_fundamental",
    "summarise",
    "errors",
    *errors.__all__,
]
