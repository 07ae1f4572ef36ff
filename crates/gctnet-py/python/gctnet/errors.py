"""The exceptions gctnet raises: one class per kind of error, all subclasses of
`GctnetError`, each with the Rust library's message (the one `gct-infer` prints)."""


class GctnetError(Exception):
    """Base class of every error gctnet raises."""


class WeightsError(GctnetError):
    """A weights file that cannot be used: missing, corrupt, not converted, a missing or
    mis-shaped tensor (the message names the file and the key)."""


class InputError(GctnetError, ValueError):
    """Matches or arrays that cannot be used: wrong shape or dtype, NaN, too few points,
    pixel coordinates where camera-normalised ones are expected."""


class InvalidOptionError(GctnetError, ValueError):
    """An option outside its range, or a name (backend, precision, pose) that names no
    choice."""


class UnsupportedError(GctnetError):
    """A combination this build, backend or CPU does not offer (bf16 on candle, AMX on a
    CPU without it)."""


class DeviceError(GctnetError):
    """A compute device that does not exist or that this build cannot use."""


class GeometryError(GctnetError):
    """The geometry failed for a pair (no model found, a degenerate configuration)."""


class DataError(GctnetError):
    """A `.npy` / `.npz` file that cannot be read or written as asked."""


class DatasetError(GctnetError):
    """An evaluation set that cannot be read (the message names the file, group and
    pair)."""


class ImageError(GctnetError):
    """An image that cannot be read or matched."""


class InternalError(GctnetError):
    """A tensor computation failed: a bug, please report it with the input."""


__all__ = [
    "GctnetError",
    "WeightsError",
    "InputError",
    "InvalidOptionError",
    "UnsupportedError",
    "DeviceError",
    "GeometryError",
    "DataError",
    "DatasetError",
    "ImageError",
    "InternalError",
]
