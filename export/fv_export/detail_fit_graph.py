"""The gradient graph of fitting phases 2 and 3 (paper §4.3): the photometric and landmark loss
of a detailed face, the UV-grid mesh of a geometry map (docs/design.md §5), and its gradients
with respect to the mesh's vertex positions and albedo.

Graph ``fit_detail`` (role ``grad``): parameters ``texel_positions [n_texels, 3]`` (model frame,
cm) and ``texel_albedo [n_texels, 3]`` (sRGB); per call the fixed pose, light and crop camera of
phase 1, the UV-grid mesh's triangles, the pixels a rasterization of it covers (``n_pixels``
chosen per call), the landmark targets and the landmarks' places on the UV-grid mesh
(``lm_grid_vertices``, ``lm_grid_bary``), and the loss weights. Outputs ``loss``,
``grad_texel_positions``, ``grad_texel_albedo``, ``rendered``, ``landmarks_2d``. The runtime maps
the two gradients onto the generator's output maps (they are linear in them) and through the
generator's ``vjp`` graph onto ``z`` and the noise: the generator and the renderer stay separate
graphs (:mod:`fv_export.detail_graphs`).

The losses are the base fit's (:mod:`fv_export.fit_losses`): shading of given pixels with
perspective-correct barycentrics and SH light, the weighted photometric term, the 2-D and
relative-depth landmark terms.
"""

from __future__ import annotations

import numpy as np
import torch
from fv_runtime.uv_maps import UVLayout

from . import fit_losses as fl
from .grad_graphs import Stage

NAME = "fit_detail"


def detail_render_loss(texel_positions, texel_albedo, pose, light, camera, grid_triangles, pixel_xy, pixel_tri,
                       pixel_rgb, pixel_weight, lm_target, lm_weight, lm_depth, lm_grid_vertices, lm_grid_bary,
                       w_photo, w_lms, w_depth):
    """``w_photo L_photo + w_lms L_2d + w_depth L_depth`` of the UV-grid mesh; aux (rendered ``[p, 3]``,
    projected landmarks ``[L, 2]``)."""
    rendered = fl.shade_pixels_cols(texel_positions, texel_albedo, pose, light, camera, grid_triangles.long(),
                                    pixel_xy, pixel_tri.long())
    l_photo = fl.photometric_term(rendered, pixel_rgb, pixel_weight)
    points = fl.surface_points_cols(texel_positions, lm_grid_vertices.long(), lm_grid_bary)
    l_2d, l_depth, uv = fl.landmark_term(points, pose, camera, lm_target, lm_weight, lm_depth)
    return w_photo * l_photo + w_lms * l_2d + w_depth * l_depth, (rendered.T, uv)


STAGE = Stage(
    name=NAME, loss=detail_render_loss,
    params=("texel_positions", "texel_albedo"),
    data=("pose", "light", "camera", "grid_triangles", "pixel_xy", "pixel_tri", "pixel_rgb", "pixel_weight",
          "lm_target", "lm_weight", "lm_depth", "lm_grid_vertices", "lm_grid_bary", "w_photo", "w_lms", "w_depth"),
    arrays=(), aux=("rendered", "landmarks_2d"),
    dynamic={"pixel_xy": {0: "n_pixels"}, "pixel_tri": {0: "n_pixels"}, "pixel_rgb": {0: "n_pixels"},
             "pixel_weight": {0: "n_pixels"}},
)


def realistic_inputs(layout: UVLayout, mean_shape: np.ndarray, lm_vertices: np.ndarray, lm_bary: np.ndarray,
                     rng: np.random.Generator, n_pixels: int = 500) -> dict[str, np.ndarray]:
    """Fresh inputs of :data:`STAGE`: the mean face's UV-grid mesh, jittered by 0.05 cm, seen from
    about the front at 60 cm; pixels at random points of grid triangles that cover pixels; random
    targets; landmarks at random points of random grid triangles."""
    verts = layout.sample(mean_shape) + rng.normal(0, 0.05, (layout.n_texels, 3))
    centre = verts.mean(0)
    pose = np.array([*rng.normal(0, 0.1, 3), -centre[0], -centre[1], -centre[2] - 60.0])
    camera = np.array([1000.0, 256.0, 256.0])
    with torch.no_grad():
        screen, _ = fl.camera_to_screen(fl.model_to_camera(torch.from_numpy(verts), torch.from_numpy(pose)),
                                        torch.from_numpy(camera))
    tris = layout.triangles
    corners = screen.numpy()[tris]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    candidates = np.flatnonzero(area >= min(0.5, float(np.median(area))))
    tri = candidates[rng.integers(0, len(candidates), n_pixels)]
    xy = (corners[tri] * rng.dirichlet([3, 3, 3], n_pixels)[..., None]).sum(1)
    light = np.zeros(27)
    light[[0, 9, 18]] = 0.8
    light += rng.normal(0, 0.05, 27)
    n_lms = len(lm_vertices)
    values = {
        "texel_positions": verts, "texel_albedo": rng.uniform(0.2, 0.8, (layout.n_texels, 3)), "pose": pose,
        "light": light, "camera": camera, "grid_triangles": tris.astype(np.int32), "pixel_xy": xy,
        "pixel_tri": tri.astype(np.int32), "pixel_rgb": rng.uniform(0, 1, (n_pixels, 3)),
        "pixel_weight": rng.uniform(0.5, 1, n_pixels), "lm_target": rng.uniform(150, 350, (n_lms, 2)),
        "lm_weight": rng.uniform(0.2, 1, n_lms), "lm_depth": rng.normal(0, 20, n_lms),
        "lm_grid_vertices": tris[rng.integers(0, len(tris), n_lms)].astype(np.int32),
        "lm_grid_bary": rng.dirichlet([2, 2, 2], n_lms), "w_photo": 1.0, "w_lms": rng.uniform(0.5, 2),
        "w_depth": rng.uniform(0.1, 1),
    }
    out = {}
    for name in STAGE.params + STAGE.data:
        v = np.asarray(values[name])
        out[name] = v.astype(np.int32) if v.dtype.kind == "i" else v.astype(np.float32)
    return out
