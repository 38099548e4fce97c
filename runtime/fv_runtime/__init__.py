"""fv runtime: fit the fv face model to photos and evaluate it, with onnxruntime (no torch).

Public API:
    fit(image, bundle=None, config=None, all_faces=False) -> [FitResult]   fit a photo
    Fitter(bundle=None, config=None)       the same, keeping the sessions for many photos
    FitConfig                              validated fit options
    load_bundle(path=None) -> Bundle       validated bundle (embedded default when None)
    FaceModel.load(path=None)              base model: evaluate(shape, exp, tex) -> Face
    BundleError, ConfigError, ImageError, NoFaceError, ParameterError
"""

__version__ = "0.1.0"

from .bundle import Bundle, default_bundle_path, load_bundle  # noqa: E402
from .config import ConfigError, SampleConfig  # noqa: E402
from .contract import CONTRACT_VERSION, BundleError  # noqa: E402
from .detect import NoFaceError  # noqa: E402
from .fit_config import FitConfig  # noqa: E402
from .fit_result import FitResult, StageReport  # noqa: E402
from .fitting import Fitter, fit  # noqa: E402
from .image_io import ImageError  # noqa: E402
from .model import Face, FaceModel, ParameterError  # noqa: E402

__all__ = [
    "CONTRACT_VERSION",
    "Bundle",
    "BundleError",
    "ConfigError",
    "Face",
    "FaceModel",
    "FitConfig",
    "FitResult",
    "Fitter",
    "ImageError",
    "NoFaceError",
    "ParameterError",
    "SampleConfig",
    "StageReport",
    "__version__",
    "default_bundle_path",
    "fit",
    "load_bundle",
]
