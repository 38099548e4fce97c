"""fv runtime: load an fv bundle and evaluate its face model with onnxruntime (no torch).

Public API:
    load_bundle(path=None) -> Bundle       validated bundle (embedded default when None)
    FaceModel.load(path=None)              base model: evaluate(shape, exp, tex) -> Face
    BundleError, ParameterError, ConfigError
"""

from .bundle import Bundle, default_bundle_path, load_bundle
from .config import ConfigError, SampleConfig
from .contract import CONTRACT_VERSION, BundleError
from .model import Face, FaceModel, ParameterError

__version__ = "0.1.0"

__all__ = [
    "CONTRACT_VERSION",
    "Bundle",
    "BundleError",
    "ConfigError",
    "Face",
    "FaceModel",
    "ParameterError",
    "SampleConfig",
    "__version__",
    "default_bundle_path",
    "load_bundle",
]
