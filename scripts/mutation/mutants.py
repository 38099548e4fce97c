"""The scripted mutants of the fitting core, for ``scripts/mutation/run.py`` (issue 17).

Each :class:`Mutant` is one plausible bug, written as an exact ``find`` -> ``replace`` edit of one
module: a sign, an offset, an order or a constant that a real change could get wrong, rather than
an arbitrary operator flip. ``find`` is the code as it is when the mutant was written, kept short
(the arithmetic itself, not names that a refactor renames) and unique in its module; when a
change moves or rewrites it, the runner reports the mutant *stale* instead of running it, and the
snippet has to be updated here.

``tests`` are the pytest paths or node ids that should catch the mutant, cheapest killer first
(pytest runs with ``-x``, so a killed mutant costs only the tests up to the first failure); empty
means the module's default selection in :data:`MODULE_TESTS`. ``equivalent`` explains why a mutant
kept for the record cannot change behaviour (it is then not counted against the score when it
survives).

List the mutants, or check that each still applies, without running anything::

    .venv/bin/python scripts/mutation/mutants.py
    .venv/bin/python scripts/mutation/run.py --check
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass

#: the bug classes of issue 17 ("What it must show"); every one needs a killed mutant.
BUG_CLASSES = (
    "projection convention",      # u = cx + f X / d, v = cy - f Y / d, d = -Z; camera tuple layout
    "rotation convention",        # R = Rz @ Ry @ Rx, matrix signs, transposes, OpenCV's frame
    "half-pixel offset",          # pixel centres at j + 0.5 vs OpenCV's j; texel centres
    "one-pixel offset",           # bounding boxes, fill (tie) rule, pixel lookups
    "perspective interpolation",  # barycentrics and depth linear in 1/z, not in screen space
    "SH constants",               # the Lambertian SH constants, basis order and the light layout
    "optimiser",                  # Adam's moments, bias correction, eps, rates; frozen parameters
    "UV orientation",             # v up in OBJ vs row 0 at the top of a texture image
    "normals",                    # winding (cross-product order), area weighting, facing sign
    "detector back-projection",   # anchors, box decoding, letterbox removal, crop geometry
    "refiner back-projection",    # the refiner's crop <-> image mapping, and its result reaching the fit
    "fit input: weights",         # landmark weights and loss weights the fit takes
    "fit input: offsets",         # the landmarks' depth offsets and their scale
    "fit input: masks",           # the face-outline mask and the valid (inside the photo) mask
    "fit input: camera",          # focal length, principal point, the crop's camera
    "fit input: photo",           # channel order, bit depth, alpha, orientation of the pixels
    "stage definition",           # gradient-graph stages: differentiated parameters, outputs
    "other",
)

C = "runtime/fv_runtime/"
E = "export/fv_export/"
CAMERA, RASTER, RENDER, SH, ADAM = C + "camera.py", C + "raster.py", C + "render.py", C + "sh.py", C + "adam.py"
DETECT, REFINE, FITTING, CROP = C + "detect.py", C + "refine.py", C + "fitting.py", C + "crop.py"
OUTPUTS, IMAGE_IO = C + "fit_outputs.py", C + "image_io.py"
LOSSES, GRAPHS = E + "fit_losses.py", E + "grad_graphs.py"

# node ids used by several selections
_TORCH_VS_NUMPY = "tests/export/test_grad_graphs.py::test_torch_losses_agree_with_the_runtime_numpy_shading"
_DEFAULT_BUNDLE_GRAPHS = "tests/export/test_fit_bundle.py::test_bundle_graphs_match_autograd_on_fresh_inputs"
_REFINER_USE = "tests/training/test_landmark_refiner.py::test_refiner_graph_matches_torch_and_the_runtime_uses_it"

#: the default test selection per module: the tests that exercise it, cheapest first. The
#: default bundle's gradient graphs were traced from the unmutated losses, so
#: ``test_bundle_graphs_match_autograd_on_fresh_inputs[*-default]`` catches any change of the torch
#: losses' values (the tiny bundle, traced from the mutated code, agrees with itself).
MODULE_TESTS: dict[str, tuple[str, ...]] = {
    CAMERA: ("tests/runtime/test_camera.py", "tests/export/test_fit_losses.py", "tests/runtime/test_fitting.py"),
    RASTER: ("tests/runtime/test_raster.py", "tests/runtime/test_render.py", "tests/export/test_fit_losses.py"),
    RENDER: ("tests/runtime/test_render.py", _TORCH_VS_NUMPY, "tests/export/test_fit_losses.py",
             "tests/runtime/test_fit_outputs.py"),
    SH: ("tests/runtime/test_sh.py", _TORCH_VS_NUMPY, "tests/export/test_fit_losses.py",
         "tests/runtime/test_fit_outputs.py"),
    ADAM: ("tests/runtime/test_adam.py", "tests/runtime/test_fitting.py", "tests/runtime/test_fit_exact.py"),
    DETECT: ("tests/runtime/test_detect.py",),
    REFINE: ("tests/training/test_landmark_refiner.py::test_crop_points_round_trip", _REFINER_USE,
             "tests/runtime/test_fitting.py"),
    FITTING: ("tests/runtime/test_fit_feeds.py", "tests/runtime/test_fit_exact.py", "tests/runtime/test_fitting.py"),
    CROP: ("tests/runtime/test_crop.py", "tests/runtime/test_fit_feeds.py", "tests/runtime/test_fit_exact.py",
           "tests/runtime/test_fitting.py", "tests/runtime/test_fit_outputs.py"),
    OUTPUTS: ("tests/runtime/test_fit_outputs.py",),
    IMAGE_IO: ("tests/runtime/test_image_io.py",),
    LOSSES: ("tests/export/test_fit_losses.py", "tests/runtime/test_camera.py", _TORCH_VS_NUMPY,
             _DEFAULT_BUNDLE_GRAPHS),
    GRAPHS: (_DEFAULT_BUNDLE_GRAPHS, "tests/export/test_grad_graphs.py"),
}


@dataclass(frozen=True)
class Mutant:
    """One scripted mutant: replace the single occurrence of ``find`` in ``module``.

    Attributes:
        id: short unique slug (``camera-euler-order``).
        module: the mutated file, relative to the repository root.
        find, replace: the exact source snippet and what it becomes.
        bug_class: one of :data:`BUG_CLASSES`.
        description: the plausible bug, in words.
        tests: pytest paths / node ids that should catch it (empty: :data:`MODULE_TESTS`).
        equivalent: why the mutant cannot change behaviour, for one kept for the record.
    """

    id: str
    module: str
    find: str
    replace: str
    bug_class: str
    description: str
    tests: tuple[str, ...] = ()
    equivalent: str | None = None

    def selection(self) -> tuple[str, ...]:
        """The tests to run: :attr:`tests`, else the module's default."""
        return self.tests or MODULE_TESTS.get(self.module, ())


def M(id, module, find, replace, bug_class, description, tests=(), equivalent=None) -> Mutant:  # noqa: N802
    return Mutant(id, module, find, replace, bug_class, description, tuple(tests), equivalent)


MUTANTS: list[Mutant] = [
    # ------------------------------------------------------------------ camera.py
    M("camera-euler-order", CAMERA, "return mz @ my @ mx", "return mx @ my @ mz", "rotation convention",
      "Euler angles composed as Rx @ Ry @ Rz instead of Rz @ Ry @ Rx."),
    M("camera-rx-sign", CAMERA, "[0, cx, -sx], [0, sx, cx]", "[0, cx, sx], [0, -sx, cx]", "rotation convention",
      "The x rotation matrix transposed (pitch turns the other way)."),
    M("camera-ry-sign", CAMERA, "[[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]", "[[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]]",
      "rotation convention", "The y rotation matrix transposed (yaw turns the other way)."),
    M("camera-rotation-transposed", CAMERA, "np.float64) @ r.T +", "np.float64) @ r +", "rotation convention",
      "Row-vector points multiplied by R instead of R.T (applies the inverse rotation)."),
    M("camera-translation-sign", CAMERA, "+ np.asarray(pose[3:], np.float64)", "- np.asarray(pose[3:], np.float64)",
      "projection convention", "The pose translation subtracted (x_cam = R x - t)."),
    M("camera-v-sign", CAMERA, "cy - f * p[:, 1] / depth", "cy + f * p[:, 1] / depth", "projection convention",
      "v = cy + f Y / d: y up in camera space not flipped to y down in the image."),
    M("camera-u-sign", CAMERA, "cx + f * p[:, 0] / depth", "cx - f * p[:, 0] / depth", "projection convention",
      "u = cx - f X / d: the image mirrored left-right."),
    M("camera-depth-sign", CAMERA, "depth = -p[:, 2]", "depth = p[:, 2]", "projection convention",
      "Depth d = Z instead of -Z (the camera looks down -z)."),
    M("camera-principal-swap", CAMERA, "f, cx, cy = (float(c) for c in camera)",
      "f, cy, cx = (float(c) for c in camera)",
      "projection convention", "The camera tuple read as (f, cy, cx): principal point swapped on non-square images."),
    M("camera-euler-inverse-ry", CAMERA, "np.clip(-r[2, 0],", "np.clip(r[2, 0],", "rotation convention",
      "matrix_to_euler's ry from +r[2, 0]: the inverse of Rz Ry Rx gets the wrong yaw sign (initial pose)."),
    M("camera-euler-inverse-rz", CAMERA, "np.arctan2(r[1, 0], r[0, 0])", "np.arctan2(r[0, 1], r[0, 0])",
      "rotation convention", "matrix_to_euler's rz from r[0, 1] (the transpose's element)."),

    # ------------------------------------------------------------------ raster.py
    M("raster-pixel-centre", RASTER, "px, py = jj + 0.5, ii + 0.5", "px, py = jj, ii", "half-pixel offset",
      "Coverage tested at pixel corners (j, i) instead of centres (j + 0.5, i + 0.5)."),
    M("raster-bary-pixel-centre", RASTER, "np.stack([jj + 0.5, ii + 0.5], 1)", "np.stack([jj, ii], 1)",
      "half-pixel offset", "barycentrics() evaluated at pixel corners while the rasterizer tests centres."),
    M("raster-bbox-last-column", RASTER, "np.floor(xy[..., 0].max(1) - 0.5), width - 1)",
      "np.floor(xy[..., 0].max(1) - 1.5), width - 1)", "one-pixel offset",
      "The candidate box drops each triangle's last pixel column."),
    M("raster-bbox-first-column-wider", RASTER, "np.ceil(xy[..., 0].min(1) - 0.5), 0)",
      "np.ceil(xy[..., 0].min(1) - 1.5), 0)", "one-pixel offset",
      "The candidate box starts a column early.",
      equivalent="The box only bounds the candidates; the edge functions decide coverage, so an extra column "
                 "(clamped at 0, masked by jj < width) changes the work, not the result."),
    M("raster-tie-none", RASTER, "inside &= (w > 0) | ((w == 0) & top_left)", "inside &= w > 0", "one-pixel offset",
      "Pixel centres exactly on an edge belong to neither triangle (holes along shared edges)."),
    M("raster-tie-both", RASTER, "inside &= (w > 0) | ((w == 0) & top_left)", "inside &= w >= 0", "one-pixel offset",
      "Pixel centres exactly on an edge belong to both triangles (drawn twice; unshared edges grow by a pixel "
      "row, unlike GL's top-left rule)."),
    M("raster-depth-affine", RASTER, "depth = 1.0 / iz",
      "depth = l0 / inv_z[k, 0] + l1 / inv_z[k, 1] + l2 / inv_z[k, 2]", "perspective interpolation",
      "Depth interpolated linearly in screen space instead of 1/z (wrong depth order inside tilted triangles)."),
    M("raster-bary-affine", RASTER, "w = lam / v[:, :, 2]", "w = lam", "perspective interpolation",
      "barycentrics() returns the screen-space (affine) weights, not the perspective-correct ones."),
    M("raster-bary-abs-area", RASTER, "lam = lam / area[:, None]", "lam = lam / np.abs(area)[:, None]",
      "other", "Edge weights divided by |area| (clockwise triangles get negative weights).",
      equivalent="b = w / w.sum() is unchanged when every weight of a triangle changes sign, and a zero area "
                 "gives non-finite values either way (then 0)."),
    M("raster-front-any", RASTER, "np.all(screen[triangles, 2] > 0, axis=1)",
      "np.any(screen[triangles, 2] > 0, axis=1)", "projection convention",
      "A triangle with a vertex behind the camera is drawn when any vertex is in front."),
    M("raster-keeps-farthest", RASTER, "o = np.lexsort((t, depth, pix))", "o = np.lexsort((t, -depth, pix))",
      "other", "Within a chunk the farthest fragment per pixel is kept (broken depth test)."),
    M("raster-gl-ndc-y", RASTER, "(2.0 * p.y / size.y - 1.0) * p.z", "(1.0 - 2.0 * p.y / size.y) * p.z",
      "projection convention", "The EGL clip transform flips y: GL rows read back bottom-first (EGL impl only)."),
    M("raster-gl-depth", RASTER, "out_depth = 1.0 / gl_FragCoord.w;", "out_depth = gl_FragCoord.z;",
      "perspective interpolation", "The EGL depth image is the window-space z, not the camera depth (EGL impl only)."),

    # ------------------------------------------------------------------ render.py
    M("render-normals-cross-order", RENDER, "np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])",
      "np.cross(v[:, 2] - v[:, 0], v[:, 1] - v[:, 0])", "normals",
      "Face normals from the clockwise cross product: every normal points inwards."),
    M("render-normals-unweighted", RENDER, "idx = triangles.reshape(-1)",
      "face = face / np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-30)\n    idx = triangles.reshape(-1)",
      "normals", "Vertex normals average unit face normals instead of area-weighted ones."),
    M("render-uv-row-flip", RENDER, "y = (1.0 - uv[:, 1]) * ht - 0.5", "y = uv[:, 1] * ht - 0.5", "UV orientation",
      "sample_bilinear reads v = 0 at the texture's top row (v down instead of OBJ's v up)."),
    M("render-half-texel-x", RENDER, "x = uv[:, 0] * wt - 0.5", "x = uv[:, 0] * wt", "half-pixel offset",
      "sample_bilinear without the half-texel shift in u (texel centres at (j + 0.5) / W)."),
    M("render-half-texel-y", RENDER, "* ht - 0.5  #", "* ht + 0.5  #", "half-pixel offset",
      "sample_bilinear's half-texel shift in v with the wrong sign."),
    M("render-clamp-edge", RENDER, "np.clip(x0 + d, 0, wt - 1)", "np.clip(x0 + d, 0, wt)", "one-pixel offset",
      "Clamp-to-edge clamps to W instead of W - 1 (reads past the last column)."),
    M("render-lambert-sign", RENDER, "np.maximum(n @ light, 0.0)", "np.maximum(-(n @ light), 0.0)", "normals",
      "Lambert term of the direction away from the light (light_dir taken as the direction it travels)."),
    M("render-gl-uv-flip", RENDER, "vec2(v_uv.x, 1.0 - v_uv.y)", "vec2(v_uv.x, v_uv.y)", "UV orientation",
      "The EGL fragment shader samples the texture without flipping v (EGL impl only)."),
    M("render-background-swap", RENDER, "np.where(rgba[..., 3:] > 0, rgba[..., :3], bg)",
      "np.where(rgba[..., 3:] > 0, bg, rgba[..., :3])", "other",
      "The background composited over the surface instead of under it."),
    M("render-no-renormalise", RENDER, "n = np.divide(n, length,", "n = np.divide(n, 1.0,", "normals",
      "Interpolated normals not renormalised (shorter inside triangles: darker shading)."),

    # ------------------------------------------------------------------ sh.py
    M("sh-a1", SH, "_A1, _A2 = math.pi, 2 * math.pi / 3,", "_A1, _A2 = math.pi, math.pi / 3,", "SH constants",
      "Band-1 Lambertian factor pi / 3 instead of 2 pi / 3."),
    M("sh-c0", SH, "_C0 = 1 / math.sqrt(4 * math.pi)", "_C0 = 1 / math.sqrt(2 * math.pi)", "SH constants",
      "Band-0 normalisation 1 / sqrt(2 pi) instead of 1 / sqrt(4 pi)."),
    M("sh-c1", SH, "_C1 = math.sqrt(3 / (4 * math.pi))", "_C1 = math.sqrt(3 / (2 * math.pi))", "SH constants",
      "Band-1 normalisation sqrt(3 / 2 pi) instead of sqrt(3 / 4 pi)."),
    M("sh-c2", SH, "_C2 = 3 * math.sqrt(5 / (12 * math.pi))", "_C2 = math.sqrt(5 / (12 * math.pi))", "SH constants",
      "Band-2 normalisation without its factor 3."),
    M("sh-basis-order", SH, "_A1 * _C1 * z, -_A1 * _C1 * x,", "-_A1 * _C1 * x, _A1 * _C1 * z,", "SH constants",
      "Band-1 basis in the order (y, x, z) instead of (y, z, x)."),
    M("sh-y-sign", SH, "-_A1 * _C1 * y,", "_A1 * _C1 * y,", "SH constants",
      "The y term of band 1 without its minus sign (Condon-Shortley phase)."),
    M("sh-yz-sign", SH, "-_A2 * _C2 * y * z", "_A2 * _C2 * y * z", "SH constants",
      "The yz term without its minus sign."),
    M("sh-z2-offset", SH, "(3 * z * z - 1)", "(3 * z * z)", "SH constants", "The 3 z^2 - 1 term without its -1."),
    M("sh-x2-y2", SH, "(x * x - y * y)", "(x * x + y * y)", "SH constants", "x^2 + y^2 instead of x^2 - y^2."),
    M("sh-ambient-level", SH, "= level / (_A0 * _C0)", "= level * (_A0 * _C0)", "SH constants",
      "ambient_light multiplies by the band-0 constant instead of dividing (irradiance pi c0^2 level, not level).",
      tests=MODULE_TESTS[SH] + ("tests/runtime/test_fit_exact.py", "tests/runtime/test_fitting.py")),
    M("sh-light-layout", SH, "np.float64).reshape(3, 9)", "np.float64).reshape(9, 3).T", "SH constants",
      "The 27 light coefficients read coefficient-major instead of channel-major (light.reshape(3, 9))."),

    # ------------------------------------------------------------------ adam.py
    M("adam-no-bias-correction-m", ADAM, "(self.m[name] / c1)", "self.m[name]", "optimiser",
      "The first moment used without bias correction (tiny first steps)."),
    M("adam-no-bias-correction-v", ADAM, "np.sqrt(self.v[name] / c2)", "np.sqrt(self.v[name])", "optimiser",
      "The second moment used without bias correction (huge first steps)."),
    M("adam-eps-inside-sqrt", ADAM, "(np.sqrt(self.v[name] / c2) + self.eps)", "np.sqrt(self.v[name] / c2 + self.eps)",
      "optimiser", "eps added under the square root (as some variants do), not to it: steps shrink for "
                   "gradients below ~1e-4."),
    M("adam-betas-swapped", ADAM, "self.b1, self.b2 = betas", "self.b2, self.b1 = betas", "optimiser",
      "beta1 and beta2 swapped."),
    M("adam-bias-step", ADAM, "1.0 - self.b1 ** self.t", "1.0 - self.b1 ** (self.t + 1)", "optimiser",
      "Bias correction of the first moment one step ahead (off-by-one in t)."),
    M("adam-ascent", ADAM, "p -= update.astype(p.dtype)", "p += update.astype(p.dtype)", "optimiser",
      "The update added: gradient ascent."),
    M("adam-v-abs", ADAM, "(1 - self.b2) * g * g", "(1 - self.b2) * np.abs(g)", "optimiser",
      "The second moment accumulates |g| instead of g^2."),
    M("adam-m-undamped", ADAM, "self.b1 * self.m[name] + (1 - self.b1) * g", "self.b1 * self.m[name] + g", "optimiser",
      "The first moment accumulates g without the (1 - beta1) factor."),
    M("adam-step-count", ADAM, "self.t += 1", "self.t = 1", "optimiser",
      "The step counter never advances: every step is bias-corrected as the first."),
    M("adam-lr-collapsed", ADAM, "{k: np.asarray(v, np.float64) for k, v in lr.items()}",
      "{k: np.asarray(v, np.float64).mean() for k, v in lr.items()}", "optimiser",
      "Per-element learning rates collapsed to their mean (the pose's angle and translation rates mixed)."),

    # ------------------------------------------------------------------ detect.py
    M("detect-anchor-offset", DETECT, "(np.arange(cells, dtype=np.float64) + ANCHOR_OFFSET) / cells",
      "np.arange(cells, dtype=np.float64) / cells", "half-pixel offset",
      "SSD anchors at cell corners instead of cell centres (anchor offset 0.5 dropped)."),
    M("detect-anchor-xy-order", DETECT, "np.stack([xx.ravel(), yy.ravel()], -1)",
      "np.stack([yy.ravel(), xx.ravel()], -1)",
      "detector back-projection", "Anchor centres stored (y, x) instead of (x, y)."),
    M("detect-box-half-size", DETECT, "half = raw[:, 2:4] / scale / 2.0", "half = raw[:, 2:4] / scale",
      "detector back-projection", "Box half-size taken as the full width/height (boxes twice as large)."),
    M("detect-keypoints-no-anchor", DETECT, "/ scale + anchors[:, None, :]", "/ scale", "detector back-projection",
      "Keypoints decoded without adding their anchor centre."),
    M("detect-letterbox-half-pixel", DETECT, "box_px = box * side - 0.5 - np.tile(pad, 2)",
      "box_px = box * side - np.tile(pad, 2)", "half-pixel offset",
      "Detector boxes mapped to image pixels without the continuous -> OpenCV half-pixel shift."),
    M("detect-letterbox-pad-sign", DETECT, "kps_px = kps * side - 0.5 - pad", "kps_px = kps * side - 0.5 + pad",
      "detector back-projection", "The letterbox padding added instead of removed from the keypoints."),
    M("detect-letterbox-axes", DETECT, "pad_x, pad_y = (side - w) // 2, (side - h) // 2",
      "pad_x, pad_y = (side - h) // 2, (side - w) // 2", "detector back-projection",
      "Letterbox padding of x and y swapped."),
    M("detect-model-half-pixel", DETECT, "pts[:, :2] -= 0.5", "pts[:, :2] += 0.5", "half-pixel offset",
      "The landmark model's continuous outputs shifted the wrong way into OpenCV indices."),
    M("detect-crop-rotation-sign", DETECT, "np.array([[c, s], [-s, c]])", "np.array([[c, -s], [s, c]])",
      "rotation convention", "The crop affine rotates by -rotation (y-down image: clockwise vs counter-clockwise)."),
    M("detect-crop-mid", DETECT, "mid = (size - 1) / 2.0", "mid = size / 2.0", "half-pixel offset",
      "The ROI centre mapped to crop pixel size / 2 instead of the centre (size - 1) / 2 in OpenCV indices."),
    M("detect-depth-unscaled", DETECT, "out[:, 2:] = pts[:, 2:] / crop.scale", "out[:, 2:] = pts[:, 2:]",
      "detector back-projection", "Landmark z left in crop pixels when the points go back to the image."),
    M("detect-eye-line-reversed", DETECT, "_eye_rotation(kps[0], kps[1])", "_eye_rotation(kps[1], kps[0])",
      "rotation convention", "The crop rotation from the left-eye -> right-eye line (the crop upside down)."),
    M("detect-reduce-offset", DETECT, "[[1 / ax, 0.0, 0.5 / ax - 0.5], [0.0, 1 / ay, 0.5 / ay - 0.5]]",
      "[[1 / ax, 0.0, 0.0], [0.0, 1 / ay, 0.0]]", "half-pixel offset",
      "The area-reduced image's pixel grid taken as the original's scaled about the corner pixel's centre."),

    # ------------------------------------------------------------------ refine.py
    M("refine-back-projection-inverse", REFINE,
      "landmarks = crop_to_image_points(", "landmarks = image_to_crop_points(",
      "refiner back-projection",
      "The refined crop points mapped with the image -> crop affine instead of its inverse."),
    M("refine-input-frame", REFINE, "points = image_to_crop_points(face.landmarks,",
      "points = crop_to_image_points(face.landmarks,", "refiner back-projection",
      "MediaPipe's image points fed to the refiner through the crop -> image affine."),
    M("refine-half-pixel", REFINE, ".reshape(points.shape), face.crop)",
      ".reshape(points.shape) + [0.5, 0.5, 0.0], face.crop)",
      "refiner back-projection", "The refiner's output treated as continuous pixels (half a crop pixel off)."),
    M("refine-drops-depth", REFINE, ".reshape(points.shape), face.crop)",
      ".reshape(points.shape) * [1.0, 1.0, 0.0], face.crop)",
      "refiner back-projection", "The refined points lose their relative depth (z = 0)."),
    M("refine-patch-range", REFINE, "* np.float32(1.0 / 255.0)", "* np.float32(2.0 / 255.0) - np.float32(1.0)",
      "fit input: photo", "The refiner's crop scaled to [-1, 1] (the detector's range) instead of [0, 1]."),
    M("refine-patch-bgr", REFINE, "warp_crop(image_rgb, face.crop)", "warp_crop(image_rgb[..., ::-1], face.crop)",
      "fit input: photo", "The refiner sees the crop in BGR order."),

    # ------------------------------------------------------------------ fitting.py
    M("fit-opencv-shift", FITTING, "points[:, :2].astype(np.float64) + 0.5", "points[:, :2].astype(np.float64)",
      "half-pixel offset", "The landmarks' OpenCV indices used as continuous pixels (no + 0.5)."),
    M("fit-depth-offset-sign", FITTING, "(points[:, 2] - self.lm_depth_offset * iod)",
      "(points[:, 2] + self.lm_depth_offset * iod)", "fit input: offsets",
      "The embedding's per-landmark depth bias added to MediaPipe's z instead of removed."),
    M("fit-depth-offset-unscaled", FITTING, "- self.lm_depth_offset * iod)", "- self.lm_depth_offset)",
      "fit input: offsets", "The depth offsets (in inter-ocular distances) subtracted as pixels."),
    M("fit-pnp-principal-point", FITTING, "[[f, 0, cx - 0.5], [0, f, cy - 0.5], [0, 0, 1]]",
      "[[f, 0, cx], [0, f, cy], [0, 0, 1]]", "half-pixel offset",
      "solvePnP's intrinsics keep the continuous principal point while the points are shifted to OpenCV's."),
    M("fit-pnp-flip", FITTING, "flip = np.diag([1.0, -1.0, -1.0])", "flip = np.diag([1.0, 1.0, -1.0])",
      "rotation convention", "OpenCV's camera frame (y down, z forward) converted by flipping z only."),
    M("fit-frontal-pose-y", FITTING, "-(c2[1] - cy) * depth / f", "(c2[1] - cy) * depth / f", "projection convention",
      "The fallback frontal pose puts the face's y on the wrong side (image y down vs camera y up)."),
    M("fit-no-rigid-phase", FITTING, 'lambda it: ("shape", "exp") if it < c.rigid_iterations else ()', "lambda it: ()",
      "optimiser", "Shape and expression not frozen during the first rigid_iterations (pose-only) steps."),
    M("fit-pose-lr-swapped", FITTING, "[c.lr_angle] * 3 + [c.lr_translation] * 3",
      "[c.lr_translation] * 3 + [c.lr_angle] * 3",
      "optimiser", "The pose's learning rates in the wrong order (angles get the translation's rate)."),
    M("fit-lm-weight-ignored", FITTING,
      'feeds = {"lm_target": target, "lm_weight": np.asarray(self.lm_weight, np.float32)',
      'feeds = {"lm_target": target, "lm_weight": np.ones_like(self.lm_weight, np.float32)', "fit input: weights",
      "The landmark stage ignores the bundle's per-landmark weights (all 1)."),
    M("fit-w-depth-photo", FITTING, '"w_depth": np.array(c.w_depth * c.w_lms_photo, np.float32)',
      '"w_depth": np.array(c.w_depth, np.float32)', "fit input: weights",
      "The photometric stage's depth weight not scaled by that stage's landmark weight."),
    M("fit-photo-mask-shift", FITTING, "(target[list(FACE_OVAL)] - 0.5)", "(target[list(FACE_OVAL)] + 0.5)",
      "fit input: masks", "The face-outline polygon drawn one pixel down-right (continuous vs OpenCV shift reversed)."),
    M("fit-photo-mask-invalid", FITTING, "return (mask > 0) & crop.valid", "return mask > 0", "fit input: masks",
      "Crop pixels outside the photo (edge padding) used by the photometric term."),
    M("fit-photo-mask-ignored", FITTING, "np.nonzero((tri_id >= 0) & face_mask)", "np.nonzero(tri_id >= 0)",
      "fit input: masks", "The photometric term samples every covered pixel, not only those inside the face outline."),
    M("fit-pixel-centre", FITTING, "np.stack([jj + 0.5, ii + 0.5], 1)", "np.stack([jj, ii], 1)", "half-pixel offset",
      "Photometric samples at pixel corners while the raster's triangle ids are for pixel centres."),
    M("fit-focal-from-bundle", FITTING, 'float(m.model.get("camera", {}).get("focal_factor", 2.0))', "2.0",
      "fit input: camera", "The bundle's focal factor ignored (the default 2.0 always; the default bundle's is 2.0 "
                           "too, so only a bundle with another factor shows it)."),
    M("fit-focal-min-side", FITTING, "self.focal_factor * max(width, height)", "self.focal_factor * min(width, height)",
      "fit input: camera", "The focal length from the photo's shorter side."),
    M("fit-principal-point-swap", FITTING, "width / 2, height / 2], np.float32)", "height / 2, width / 2], np.float32)",
      "fit input: camera", "The principal point (h / 2, w / 2) on non-square photos."),
    M("fit-target-mediapipe", FITTING, "points = face.target", "points = face.landmarks", "refiner back-projection",
      "The fit matches MediaPipe's landmarks even when the refiner ran."),
    M("fit-light-init-channel", FITTING, "/ albedo)[:9]", "/ albedo)[9 * ch:9 * ch + 9]", "SH constants",
      "The initial light takes channel ch's coefficients of a white ambient light instead of the first channel's.",
      equivalent="ambient_light gives every channel the same 9 coefficients, so any channel's slice is the same."),

    # ------------------------------------------------------------ crop.py (the fit's crop, moved out of fitting.py)
    M("crop-camera-shift", CROP, "(cx - self.x0) * self.scale", "cx * self.scale - self.x0", "fit input: camera",
      "The crop camera's principal point shifted after scaling instead of before."),
    M("crop-camera-focal", CROP, "np.array([f * self.scale,", "np.array([f,", "fit input: camera",
      "The crop camera keeps the photo's focal length (not scaled to crop pixels)."),
    M("crop-image-to-crop", CROP, "return (np.asarray(xy, np.float64) - (self.x0, self.y0)) * self.scale",
      "return np.asarray(xy, np.float64) * self.scale - (self.x0, self.y0)", "fit input: camera",
      "Landmarks mapped into the crop by scaling before removing its corner."),
    M("crop-valid-partial", CROP, "interpolation=cv2.INTER_AREA) == 255", "interpolation=cv2.INTER_AREA) > 0",
      "fit input: masks", "Crop pixels partly outside the photo counted as valid."),

    # ------------------------------------------------------------------ fit_outputs.py
    M("out-uv-not-flipped", OUTPUTS, "* [size, -size] + [0.0, size]", "* [size, size]", "UV orientation",
      "The texture written with v down: row 0 at v = 0 instead of v = 1."),
    M("out-remap-half-pixel", OUTPUTS, "np.where(inside, sx - 0.5, -1.0)", "np.where(inside, sx, -1.0)",
      "half-pixel offset",
      "The photo sampled at continuous x through cv2.remap (OpenCV's centres are at integers)."),
    M("out-facing-sign", OUTPUTS, "facing = -(normals * cam).sum(1)", "facing = (normals * cam).sum(1)", "normals",
      "Facing cosine with the wrong sign: surfaces facing away get the photo."),
    M("out-normals-rotation", OUTPUTS, "(vertex_normals(result.vertices, triangles) @ r.T)",
      "(vertex_normals(result.vertices, triangles) @ r)", "rotation convention",
      "Model normals rotated into camera space by R.T (the inverse rotation)."),
    M("out-visibility-round", OUTPUTS, "np.floor(sx * s), np.floor(sy * s)", "np.round(sx * s), np.round(sy * s)",
      "one-pixel offset",
      "Visibility looked up in the pixel nearest to the continuous position, not the one containing it."),
    M("out-texel-centre", OUTPUTS, "_affine_barycentrics(corner_xy, t, jj + 0.5, ii + 0.5)",
      "_affine_barycentrics(corner_xy, t, jj, ii)", "half-pixel offset",
      "Texel attributes interpolated at texel corners while the raster covers texel centres."),
    M("out-png-rgb", OUTPUTS, 'cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),',
      'cv2.imencode(".png", image_rgb,', "other",
      "PNGs written in RGB order (OpenCV expects BGR): red and blue swapped."),
    M("out-preview-uv-row", OUTPUTS, "((1.0 - corner_uv[:, 1]) * vis.shape[0])", "(corner_uv[:, 1] * vis.shape[0])",
      "UV orientation", "The preview reads the visibility texture with v down."),
    M("out-preview-camera", OUTPUTS, "np.array([f * s, (cx - x0) * s, (cy - y0) * s])",
      "np.array([f * s, cx * s - x0, cy * s - y0])",
      "fit input: camera", "The preview crop's camera shifted after scaling instead of before."),
    M("out-dots-half-pixel", OUTPUTS, "* s - 0.5, colour, radius)", "* s, colour, radius)", "half-pixel offset",
      "Landmark dots drawn at continuous positions in OpenCV's integer-centred drawing grid."),

    # ------------------------------------------------------------------ image_io.py
    M("io-bgr-not-swapped", IMAGE_IO, "x[..., ::-1] if bgr else x", "x", "fit input: photo",
      "Files read as BGR are not converted to RGB."),
    M("io-rgb-swapped", IMAGE_IO, "x[..., ::-1] if bgr else x", "x[..., ::-1]", "fit input: photo",
      "In-memory RGB arrays are swapped as if they were BGR."),
    M("io-16-bit-shift", IMAGE_IO, "top = 65535.0", "top = 65280.0", "fit input: photo",
      "16-bit samples scaled by >> 8 (/ 256) instead of / 257."),
    M("io-alpha-over-black", IMAGE_IO, "* k + np.float32(top) * (1.0 - k)", "* k", "fit input: photo",
      "Transparent pixels composited over black instead of white."),
    M("io-alpha-8-bit", IMAGE_IO, "k = alpha.astype(np.float32) / np.float32(top)",
      "k = alpha.astype(np.float32) / np.float32(255.0)", "fit input: photo",
      "Alpha normalised by 255 whatever the bit depth (16-bit alpha saturates)."),
    M("io-float-range", IMAGE_IO, "top = 1.0", "top = 255.0", "fit input: photo",
      "Float images taken as [0, 255] instead of [0, 1]."),
    M("io-exif-ignored", IMAGE_IO, "cv2.IMREAD_ANYCOLOR if is_jpeg else cv2.IMREAD_UNCHANGED", "cv2.IMREAD_UNCHANGED",
      "fit input: photo", "JPEGs decoded unchanged: their EXIF orientation is not applied."),
    M("io-alpha-first", IMAGE_IO, "alpha, x = a[..., -1:], a[..., :-1]", "alpha, x = a[..., :1], a[..., 1:]",
      "fit input: photo", "The alpha channel taken as the first channel (ARGB) instead of the last."),
    M("io-truncate", IMAGE_IO, "np.rint(x.astype(np.float32)", "np.floor(x.astype(np.float32)", "fit input: photo",
      "Conversion to 8 bits truncates instead of rounding."),

    # ------------------------------------------------------------------ fit_losses.py
    M("fl-euler-order", LOSSES, "return rz @ ry @ rx", "return rx @ ry @ rz", "rotation convention",
      "The torch rotation composed as Rx @ Ry @ Rz."),
    M("fl-rx-sign", LOSSES, "zero, cx, -sx, zero, sx, cx", "zero, cx, sx, zero, -sx, cx", "rotation convention",
      "The torch x rotation transposed."),
    M("fl-v-sign", LOSSES, "rows(points, (0, 1), (1.0, -1.0))", "rows(points, (0, 1), (1.0, 1.0))",
      "projection convention",
      "The torch projection does not flip y (v = cy + f Y / d)."),
    M("fl-depth-sign", LOSSES, "rows(points, (2,), (-1.0,))", "rows(points, (2,), (1.0,))", "projection convention",
      "The torch depth d = Z instead of -Z."),
    M("fl-affine-barycentrics", LOSSES, "w0, w1, w2 = l0 / rows(t0, (2,)), l1 / rows(t1, (2,)), l2 / rows(t2, (2,))",
      "w0, w1, w2 = l0, l1, l2", "perspective interpolation",
      "The shading interpolates with screen-space (affine) barycentrics instead of perspective-correct ones."),
    M("fl-sh-k1", LOSSES, "k1, k2, k3 = a1 * c1,", "k1, k2, k3 = a0 * c1,", "SH constants",
      "Band-1 constant with the band-0 Lambertian factor (pi instead of 2 pi / 3)."),
    M("fl-sh-k3", LOSSES, "a2 * 0.5 * c2 / math.sqrt(3)", "a2 * c2 / math.sqrt(3)", "SH constants",
      "The 3 z^2 - 1 constant without its factor 1/2."),
    M("fl-sh-a0c0", LOSSES, "torch.full_like(linear[:1], a0 * c0)", "torch.full_like(linear[:1], c0)", "SH constants",
      "The constant term without the Lambertian factor pi."),
    M("fl-sh-order", LOSSES, "rows(normals, (1, 2, 0), (-k1, k1, -k1))", "rows(normals, (0, 1, 2), (-k1, k1, -k1))",
      "SH constants", "Band-1 basis in the order (x, y, z) instead of (y, z, x)."),
    M("fl-light-layout", LOSSES, "light.reshape(3, 9) @", "light.reshape(9, 3).T @", "SH constants",
      "The light read coefficient-major instead of channel-major."),
    M("fl-cross-order", LOSSES, "(b - a, c - a).T", "(c - a, b - a).T", "normals",
      "Torch face normals from the clockwise cross product (inward normals)."),
    M("fl-landmark-mean", LOSSES, "* lm_weight).sum() / total\n    mean_depth", "* lm_weight).mean()\n    mean_depth",
      "fit input: weights", "The 2-D landmark term divided by the landmark count instead of the weight sum."),
    M("fl-relative-depth-units", LOSSES, "rel = camera[0] * (depth - mean_depth) / mean_depth",
      "rel = depth - mean_depth",
      "projection convention", "The relative depth left in model units instead of pixels (f (d - mean) / mean)."),
    M("fl-depth-target-uncentred", LOSSES, "target = lm_depth - (lm_depth * lm_weight).sum() / total",
      "target = lm_depth",
      "fit input: offsets", "MediaPipe's z not centred on its weighted mean before comparing relative depths."),
    M("fl-photo-mean", LOSSES, "(err * pixel_weight).sum() / (pixel_weight.sum() + EPS)", "(err * pixel_weight).mean()",
      "fit input: weights", "The photometric term divided by the pixel count instead of the weight sum."),

    # ------------------------------------------------------------------ grad_graphs.py
    M("gg-light-not-differentiated", GRAPHS,
      'params=("shape", "exp", "tex", "pose", "light"),\n        data=("pixel_xy",',
      'params=("shape", "exp", "tex", "pose"),\n        data=("light", "pixel_xy",', "stage definition",
      "fit_photo differentiates no light: grad_light is missing from the graph's outputs (the loss is unchanged)."),
    M("gg-landmark-params-order", GRAPHS, 'params=("shape", "exp", "pose"),', 'params=("shape", "pose", "exp"),',
      "stage definition", "fit_landmarks' parameters (and so its gradient outputs) in another order than the loss's."),
    M("gg-aux-order", GRAPHS, 'aux=("rendered", "landmarks_2d"),', 'aux=("landmarks_2d", "rendered"),',
      "stage definition",
      "fit_photo's auxiliary outputs named in the wrong order."),
    M("gg-rendered-layout", GRAPHS, "return loss, (rendered.T, uv)", "return loss, (rendered, uv)", "stage definition",
      "fit_photo returns the shading coordinate-major [3, p] instead of [p, 3]."),
    M("gg-argnums", GRAPHS, "argnums=tuple(range(n_params))", "argnums=tuple(range(n_params - 1))", "stage definition",
      "The last parameter left out of the differentiated arguments."),
    M("gg-static-pixels", GRAPHS, 'dynamic={"pixel_xy": {0: "n_pixels"}, ', "dynamic={", "stage definition",
      "pixel_xy traced with a fixed length (the example's), so other pixel counts fail."),
    M("gg-no-tex-regulariser", GRAPHS, "+ w_tex * fl.l2(tex))", ")", "fit input: weights",
      "fit_photo's loss lacks the texture regulariser w_tex |tex|^2."),
    M("gg-depth-weight", GRAPHS, "return w_lms * l_2d + w_depth * l_depth", "return w_lms * l_2d + w_lms * l_depth",
      "fit input: weights", "fit_landmarks weights the relative depth with w_lms instead of w_depth."),
    M("gg-landmark-bary-order", GRAPHS, "(verts, lm_vertices.long(), lm_bary)",
      "(verts, lm_vertices.long(), lm_bary.flip(1))", "other",
      "fit_photo's landmarks use the embedding's barycentrics in reverse corner order."),
]

_SLUG = re.compile(r"^[a-z0-9]+(-[a-z0-9]+)*$")


def check_mutants(mutants: list[Mutant]) -> list[str]:
    """Problems of a mutant list (duplicate or malformed ids, unknown bug classes, no-op edits,
    no tests); empty when it is sound. Whether each ``find`` applies is the runner's check."""
    problems = [f"duplicate id {i}" for i, n in Counter(m.id for m in mutants).items() if n > 1]
    for m in mutants:
        if not _SLUG.match(m.id):
            problems.append(f"{m.id}: id is not a lower-case slug")
        if m.bug_class not in BUG_CLASSES:
            problems.append(f"{m.id}: unknown bug class {m.bug_class!r}")
        if not m.find or m.find == m.replace:
            problems.append(f"{m.id}: find is empty or equals replace")
        if not m.selection():
            problems.append(f"{m.id}: no tests (and no default for {m.module})")
        if not m.description:
            problems.append(f"{m.id}: no description")
    return problems


def _print_list() -> None:
    """The mutants per module and per bug class."""
    for problem in check_mutants(MUTANTS):
        print("PROBLEM:", problem)
    for m in MUTANTS:
        print(f"{m.id:34s} {m.module:34s} {m.bug_class:26s}{' (equivalent)' if m.equivalent else ''}")
    print(f"\n{len(MUTANTS)} mutants")
    for title, key in (("per module", lambda m: m.module), ("per bug class", lambda m: m.bug_class)):
        print(f"\n{title}:")
        for name, n in sorted(Counter(map(key, MUTANTS)).items()):
            print(f"  {n:3d}  {name}")
    missing = [c for c in BUG_CLASSES if c not in {m.bug_class for m in MUTANTS}]
    if missing:
        print("\nbug classes without a mutant:", ", ".join(missing))


if __name__ == "__main__":
    _print_list()
