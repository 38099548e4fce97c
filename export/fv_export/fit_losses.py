"""The fitting losses of the base model (paper §4.3, L = L_lms + L_photo + L_reg), in torch.

One place for the losses: :mod:`fv_export.grad_graphs` traces them (with their gradients)
into ONNX, and the torch reference fitter runs them through autograd.

Conventions (also recorded in the bundle manifest):
- model frame: x to the subject's left, y up, z out of the face; centimetres;
- pose ``[6]``: Euler angles ``(rx, ry, rz)`` in radians, ``R = Rz @ Ry @ Rx``, then the
  translation ``(tx, ty, tz)``: ``X_cam = R @ v + t``;
- camera: a pinhole at the origin looking down -z (y up); ``camera [3] = (f, cx, cy)`` in
  pixels; a point projects to ``u = cx + f * X / d``, ``v = cy - f * Y / d`` with depth
  ``d = -Z`` (image pixels, origin at the top-left corner, v down);
- light ``[27]``: 9 second-order spherical-harmonics coefficients per RGB channel
  (``light.reshape(3, 9)``), applied to camera-space normals.
"""

from __future__ import annotations

import math

import torch

EPS = 1e-8


def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """``[3]`` Euler angles (rx, ry, rz) -> ``[3, 3]`` rotation ``Rz @ Ry @ Rx``."""
    cx, cy, cz = torch.cos(angles[0]), torch.cos(angles[1]), torch.cos(angles[2])
    sx, sy, sz = torch.sin(angles[0]), torch.sin(angles[1]), torch.sin(angles[2])
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx]).reshape(3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy]).reshape(3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one]).reshape(3, 3)
    return rz @ ry @ rx


def model_to_camera(vertices: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``[n, 3]`` model-frame points -> ``[n, 3]`` camera-frame points under ``pose [6]``."""
    return vertices @ euler_to_matrix(pose[:3]).T + pose[3:]


def camera_to_screen(points: torch.Tensor, camera: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[n, 3]`` camera-frame points -> (``[n, 2]`` image pixels, ``[n]`` positive depth)."""
    depth = -points[:, 2]
    f, cx, cy = camera[0], camera[1], camera[2]
    uv = torch.stack([cx + f * points[:, 0] / depth, cy - f * points[:, 1] / depth], dim=1)
    return uv, depth


def linear_offset(coeffs: torch.Tensor, std: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``(coeffs [k] * std [k]) @ basis [k, 3n]`` -> ``[3n]`` (a float16 basis is cast)."""
    return (coeffs * std) @ basis.float()


def face_vertices(shape, exp, mean_shape, shape_basis, shape_std, exp_basis, exp_std) -> torch.Tensor:
    """Base-model geometry: ``[n, 3]``."""
    flat = mean_shape.reshape(-1) + linear_offset(shape, shape_std, shape_basis) + linear_offset(exp, exp_std, exp_basis)
    return flat.reshape(-1, 3)


def landmark_corners(shape, exp, mean_shape, shape_basis, shape_std, exp_basis, exp_std,
                     lm_vertices) -> torch.Tensor:
    """The corners of each landmark's triangle, ``[L, 3, 3]``, computed from the basis columns
    of those vertices only (the landmark stage needs no other vertex)."""
    cols = (lm_vertices.reshape(-1, 1) * 3 + torch.arange(3)).reshape(-1)  # [9L]
    flat = (mean_shape.reshape(-1)[cols] + (shape * shape_std) @ shape_basis[:, cols].float()
            + (exp * exp_std) @ exp_basis[:, cols].float())
    return flat.reshape(-1, 3, 3)


def face_colours(tex, mean_tex, tex_basis, tex_std) -> torch.Tensor:
    """Base-model albedo: ``[n, 3]``."""
    return (mean_tex.reshape(-1) + linear_offset(tex, tex_std, tex_basis)).reshape(-1, 3)


def safe_normalize(v: torch.Tensor) -> torch.Tensor:
    """Rows of ``v [n, 3]`` scaled to unit length; zero rows stay zero with finite gradients."""
    return v * torch.rsqrt((v * v).sum(dim=1, keepdim=True) + EPS)


def vertex_normals(vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals ``[n, 3]`` of ``vertices [n, 3]``, ``triangles [t, 3]``."""
    a, b, c = vertices[triangles[:, 0]], vertices[triangles[:, 1]], vertices[triangles[:, 2]]
    face_n = torch.cross(b - a, c - a, dim=1)
    acc = torch.zeros_like(vertices)
    for k in range(3):
        acc = acc.index_add(0, triangles[:, k], face_n)
    return safe_normalize(acc)


def sh_basis(normals: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to band 2 (Lambertian-convolved, Ramamoorthi & Hanrahan
    2001 constants folded in) of unit normals ``[p, 3]`` -> ``[p, 9]``."""
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    a0, a1, a2 = math.pi, 2 * math.pi / 3, math.pi / 4
    c0 = 1 / math.sqrt(4 * math.pi)
    c1 = math.sqrt(3 / (4 * math.pi))
    c2 = 3 * math.sqrt(5 / (12 * math.pi))
    return torch.stack([
        torch.full_like(x, a0 * c0),
        -a1 * c1 * y, a1 * c1 * z, -a1 * c1 * x,
        a2 * c2 * x * y, -a2 * c2 * y * z, a2 * 0.5 * c2 / math.sqrt(3) * (3 * z * z - 1),
        -a2 * c2 * x * z, a2 * 0.5 * c2 * (x * x - y * y),
    ], dim=1)


def landmark_points(vertices: torch.Tensor, lm_vertices: torch.Tensor, lm_bary: torch.Tensor) -> torch.Tensor:
    """Landmarks on the surface: ``vertices [n,3]``, ``lm_vertices [L,3]`` int, ``lm_bary [L,3]`` -> ``[L,3]``."""
    return (vertices[lm_vertices] * lm_bary[..., None]).sum(dim=1)


def landmark_term(points: torch.Tensor, pose, camera, lm_target, lm_weight) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean squared pixel distance between projected ``points [L,3]`` and
    ``lm_target [L,2]`` (weights ``[L]``). Returns (loss scalar, projected ``[L,2]``)."""
    uv, _ = camera_to_screen(model_to_camera(points, pose), camera)
    err = ((uv - lm_target) ** 2).sum(dim=1)
    return (err * lm_weight).sum() / (lm_weight.sum() + EPS), uv


def shade_pixels(vertices, colours, pose, light, camera, triangles, pixel_xy, pixel_tri) -> torch.Tensor:
    """Render given pixels with SH lighting: the differentiable shading of DESIGN §5.

    Args:
        vertices: ``[n, 3]`` model frame; colours: ``[n, 3]`` albedo.
        pose ``[6]``, light ``[27]``, camera ``[3]``: see the module docstring.
        triangles: ``[t, 3]`` int.
        pixel_xy: ``[p, 2]`` pixel centres (image pixels) covered by the mesh.
        pixel_tri: ``[p]`` int, the visible triangle at each pixel (from a rasterizer).

    Returns ``[p, 3]`` shaded colour: albedo (perspective-correct barycentric interpolation)
    times the SH irradiance of the interpolated camera-space normal.
    """
    cam = model_to_camera(vertices, pose)
    screen, depth = camera_to_screen(cam, camera)
    normals = vertex_normals(cam, triangles)
    corners = triangles[pixel_tri]  # [p, 3]
    a, b, c = screen[corners[:, 0]], screen[corners[:, 1]], screen[corners[:, 2]]

    def cross2(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    area = cross2(b - a, c - a)
    area = torch.where(area.abs() > EPS, area, torch.full_like(area, EPS))
    l0 = cross2(b - pixel_xy, c - pixel_xy) / area
    l1 = cross2(c - pixel_xy, a - pixel_xy) / area
    l2 = 1.0 - l0 - l1
    inv_z = torch.stack([l0 / depth[corners[:, 0]], l1 / depth[corners[:, 1]], l2 / depth[corners[:, 2]]], dim=1)
    bary = inv_z / inv_z.sum(dim=1, keepdim=True)
    # weighted sums written out per corner: onnxruntime's ReduceSum over the middle axis of a
    # [p, 3, 3] gather was the slowest node of the graph
    w0, w1, w2 = bary[:, 0:1], bary[:, 1:2], bary[:, 2:3]
    i0, i1, i2 = corners[:, 0], corners[:, 1], corners[:, 2]
    albedo = colours[i0] * w0 + colours[i1] * w1 + colours[i2] * w2
    normal = safe_normalize(normals[i0] * w0 + normals[i1] * w1 + normals[i2] * w2)
    return albedo * (sh_basis(normal) @ light.reshape(3, 9).T)


def photometric_term(rendered, pixel_rgb, pixel_weight) -> torch.Tensor:
    """Weighted mean over pixels of the squared RGB error: ``[p,3]``, ``[p,3]``, ``[p]`` -> scalar."""
    err = ((rendered - pixel_rgb) ** 2).sum(dim=1)
    return (err * pixel_weight).sum() / (pixel_weight.sum() + EPS)


def l2(x: torch.Tensor) -> torch.Tensor:
    """Squared L2 norm (the regulariser of unit-variance coefficients)."""
    return (x * x).sum()
