"""fv runtime: fit the fv face model to photos and evaluate it, with onnxruntime (no torch).

Public API:
    fit(image, bundle=None, config=None, all_faces=False) -> [FitResult]   fit a photo
    Fitter(bundle=None, config=None)       the same, keeping the sessions for many photos:
                                           fit_image(image), find_faces(image), fit_face(image, face)
    read_image(path) -> LoadedImage        a photo file as RGB, with the conversions it needed
    write_fit_outputs(out_dir, result, image_rgb, model)   what ``fv-runtime fit`` writes
    FitConfig                              validated fit options
    load_bundle(path=None) -> Bundle       validated bundle (embedded default when None)
    FaceModel.load(path=None)              base model: evaluate(shape, exp, tex) -> Face
    DetailModel(bundle)                    the detail model's generators (bundles that have one)
    detailed_face(model, details, shape, exp, tex, latents) -> DetailedFace   any base with any details
    BundleError, ConfigError, ImageError, NoFaceError, NoLandmarks68Error, ParameterError

``image`` is a file path, an ``[H, W, C]`` array (RGB order) or a :class:`LoadedImage`.
"""

__version__ = "0.1.0"

from .bundle import Bundle, default_bundle_path, load_bundle  # noqa: E402
from .config import ConfigError, SampleConfig  # noqa: E402
from .contract import CONTRACT_VERSION, BundleError, NoLandmarks68Error  # noqa: E402
from .detail_control import DetailedFace, detailed_face  # noqa: E402
from .detail_model import DetailModel, Latent  # noqa: E402
from .detect import FaceLandmarks, NoFaceError  # noqa: E402
from .fit_config import FitConfig  # noqa: E402
from .fit_result import FitResult, StageReport  # noqa: E402
from .fit_outputs import write_fit_outputs  # noqa: E402
from .fitting import Fitter, fit  # noqa: E402
from .image_io import ImageError, LoadedImage, read_image  # noqa: E402
from .model import Face, FaceModel, ParameterError  # noqa: E402

__all__ = [
    "CONTRACT_VERSION",
    "Bundle",
    "BundleError",
    "ConfigError",
    "DetailModel",
    "DetailedFace",
    "Face",
    "FaceLandmarks",
    "FaceModel",
    "FitConfig",
    "FitResult",
    "Fitter",
    "ImageError",
    "Latent",
    "LoadedImage",
    "NoFaceError",
    "NoLandmarks68Error",
    "ParameterError",
    "SampleConfig",
    "StageReport",
    "__version__",
    "default_bundle_path",
    "detailed_face",
    "fit",
    "load_bundle",
    "read_image",
    "write_fit_outputs",
]
