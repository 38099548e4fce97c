"""Registration of the template to coarse captures, detailed scans and user scans (paper §3).

Every sample goes through the same steps:

1. **3-D landmarks.** The runtime's ONNX detector (MediaPipe, 468 points) runs on colour
   images of the sample: on every RGB frame of a coarse capture, each landmark lifted to 3-D
   through the frame's depth (median over a small window, moved into the cloud's frame by the
   fusion's frame pose, then the median over frames); on a frontal rendering of a scan, each
   landmark lifted through the rendering's triangle-id buffer onto the scan surface (detected
   twice per rendering, the second time with eyes and a mouth painted behind the scan's holes:
   3.77 against 4.18 mm 3-D landmark error on 8 detailed scans). Landmarks may also be given
   (user scans).
2. **Similarity alignment** of the template's embedded landmarks (:class:`LandmarkSet`: the
   bundle's ``lm_vertices``/``lm_bary``) to the 3-D landmarks: weighted Umeyama, re-solved twice without the landmarks
   whose residual exceeds three times the median.
3. **Base-model fit** (the paper's order for detailed scans, "fit the base model first with
   the 3D landmarks"; on by default for detailed scans and user scans, off for coarse captures,
   where it measured worse): shape and expression coefficients of the bundle's PCA model by ridge regression
   on the landmarks, then a few rounds on closest-point correspondences of the whole surface,
   alternating with the similarity.
4. **Non-rigid ICP** (:mod:`fv_training.registration.nonrigid_icp`) of the (fitted) template to the sample's
   points, with the landmark term.
5. **Up-sampling in UV** (detailed and user scans, :mod:`fv_training.registration.uv_upsampling`): the
   registration resampled on the UV texel grid (``uv_size``) and moved along its normals onto
   the scan, which gives the scan's fine detail as a displacement map in the template's UV.

The result is a :class:`~fv_training.synth.hybrid_dataset.Registration` in the template topology, in
the sample's frame, with colours sampled from the sample and the error against the ground
truth that synthesis kept (per-vertex distance to the true surface in the template topology, over
the narrow face, in mm).

Modules: :mod:`.template` (settings, what a bundle gives), :mod:`.landmarks` (step 1),
:mod:`.register` (steps 2-5 for one sample), :mod:`.user_scans`, :mod:`.datasets` (whole folders),
:mod:`.nonrigid_icp` on a :mod:`.deformation_graph`, :mod:`.uv_upsampling`. The names below are
the package's API.
"""

from .datasets import register_dataset, summarize_registrations
from .landmarks import capture_landmarks, lift_with_depth, mesh_landmarks
from .register import (fit_base_model, ground_truth_error, register_capture, register_points, register_scan,
                       robust_similarity, surface_distance_mm, texture_colours)
from .template import LandmarkSet, RegisterConfig, RegistrationError, Template, template_sha256
from .user_scans import (DISPLACEMENT_STEP_MM, DISPLACEMENT_ZERO, read_landmark_file, read_scan, register_scan_files,
                         register_user_scan)

__all__ = [
    "DISPLACEMENT_STEP_MM", "DISPLACEMENT_ZERO", "LandmarkSet", "RegisterConfig", "RegistrationError", "Template",
    "capture_landmarks", "fit_base_model", "ground_truth_error", "lift_with_depth", "mesh_landmarks",
    "read_landmark_file", "read_scan", "register_capture", "register_dataset", "register_points", "register_scan",
    "register_scan_files", "register_user_scan", "robust_similarity", "summarize_registrations",
    "surface_distance_mm", "template_sha256", "texture_colours",
]
