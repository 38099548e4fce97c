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


def columns(x: torch.Tensor, idx: tuple[int, ...], scale: tuple[float, ...] | None = None) -> torch.Tensor:
    """``x[:, idx] * scale`` as a matmul with a constant selection matrix: ``[m, k]`` -> ``[m, len(idx)]``.

    Traced graphs use this instead of column indexing: the gradient of an index is a scatter
    into a zero tensor (one ScatterND per column in ONNX), the gradient of a matmul a matmul."""
    sel = torch.zeros(x.shape[1], len(idx), dtype=x.dtype)
    for j, i in enumerate(idx):
        sel[i, j] = 1.0 if scale is None else scale[j]
    return x @ sel


def camera_to_screen(points: torch.Tensor, camera: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[n, 3]`` camera-frame points -> (``[n, 2]`` image pixels, ``[n]`` positive depth)."""
    depth = columns(points, (2,), (-1.0,))  # [n, 1]
    uv = camera[1:3] + camera[0] * columns(points, (0, 1), (1.0, -1.0)) / depth
    return uv, depth.reshape(-1)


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


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise cross product of ``[m, 3]`` tensors (written with :func:`columns`)."""
    return columns(a, (1, 2, 0)) * columns(b, (2, 0, 1)) - columns(a, (2, 0, 1)) * columns(b, (1, 2, 0))


def vertex_normals(vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals ``[n, 3]`` of ``vertices [n, 3]``, ``triangles [t, 3]``."""
    a, b, c = vertices[triangles[:, 0]], vertices[triangles[:, 1]], vertices[triangles[:, 2]]
    face_n = cross(b - a, c - a)
    acc = torch.zeros_like(vertices)
    for k in range(3):
        acc = acc.index_add(0, triangles[:, k], face_n)
    return safe_normalize(acc)


def sh_basis(normals: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to band 2 (Lambertian-convolved, Ramamoorthi & Hanrahan
    2001 constants folded in) of unit normals ``[p, 3]`` -> ``[p, 9]``:
    ``[1, y, z, x, xy, yz, 3z^2 - 1, xz, x^2 - y^2]`` times their constants."""
    a0, a1, a2 = math.pi, 2 * math.pi / 3, math.pi / 4
    c0 = 1 / math.sqrt(4 * math.pi)
    c1 = math.sqrt(3 / (4 * math.pi))
    c2 = 3 * math.sqrt(5 / (12 * math.pi))
    k1, k2, k3 = a1 * c1, a2 * c2, a2 * 0.5 * c2 / math.sqrt(3)
    linear = columns(normals, (1, 2, 0), (-k1, k1, -k1))
    # products xy, yz, zz, xz, xx, yy, then the five band-2 terms as their combinations
    prod = columns(normals, (0, 1, 2, 0, 0, 1)) * columns(normals, (1, 2, 2, 2, 0, 1))
    mix = torch.zeros(6, 5, dtype=normals.dtype)
    mix[0, 0], mix[1, 1], mix[2, 2], mix[3, 3] = k2, -k2, 3 * k3, -k2
    mix[4, 4], mix[5, 4] = a2 * 0.5 * c2, -a2 * 0.5 * c2
    offset = torch.zeros(5, dtype=normals.dtype)
    offset[2] = -k3
    quadratic = prod @ mix + offset
    constant = torch.full_like(linear[:, :1], a0 * c0)
    return torch.cat([constant, linear, quadratic], dim=1)


def landmark_points(vertices: torch.Tensor, lm_vertices: torch.Tensor, lm_bary: torch.Tensor) -> torch.Tensor:
    """Landmarks on the surface: ``vertices [n,3]``, ``lm_vertices [L,3]`` int, ``lm_bary [L,3]`` -> ``[L,3]``."""
    return (vertices[lm_vertices] * lm_bary[..., None]).sum(dim=1)


def landmark_term(points: torch.Tensor, pose, camera, lm_target, lm_weight, lm_depth
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Landmark terms of the model's surface points ``points [L, 3]`` (model frame).

    Returns ``(l_2d, l_depth, uv [L, 2])``: ``l_2d`` the weighted mean squared pixel distance
    to ``lm_target [L, 2]``; ``l_depth`` the weighted mean squared difference between the
    points' relative depth in pixels, ``f (d - d_mean) / d_mean`` (negative towards the
    camera), and ``lm_depth [L]`` minus its weighted mean (the MediaPipe landmarks' z, which
    uses the scale of x); weights ``lm_weight [L]``.
    """
    cam = model_to_camera(points, pose)
    uv, depth = camera_to_screen(cam, camera)
    total = lm_weight.sum() + EPS
    l_2d = (((uv - lm_target) ** 2).sum(dim=1) * lm_weight).sum() / total
    mean_depth = (depth * lm_weight).sum() / total
    rel = camera[0] * (depth - mean_depth) / mean_depth
    target = lm_depth - (lm_depth * lm_weight).sum() / total
    l_depth = ((rel - target) ** 2 * lm_weight).sum() / total
    return l_2d, l_depth, uv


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
    i0, i1, i2 = corners[:, 0], corners[:, 1], corners[:, 2]
    # one table of per-vertex attributes, gathered once per corner; columns split by matmuls
    table = torch.cat([screen, depth[:, None], normals, colours], dim=1)  # [n, 9]
    t0, t1, t2 = table[i0], table[i1], table[i2]  # [p, 9]
    xy = (0, 1)
    a, b, c = columns(t0, xy), columns(t1, xy), columns(t2, xy)
    ones = torch.ones(2, 1, dtype=a.dtype)

    def cross2(u, v):  # u0 v1 - u1 v0, [p, 1]
        return (u * columns(v, (1, 0), (1.0, -1.0))) @ ones

    area = cross2(b - a, c - a)
    area = torch.where(area.abs() > EPS, area, torch.full_like(area, EPS))
    l0 = cross2(b - pixel_xy, c - pixel_xy) / area
    l1 = cross2(c - pixel_xy, a - pixel_xy) / area
    l2 = 1.0 - l0 - l1
    w0, w1, w2 = l0 / columns(t0, (2,)), l1 / columns(t1, (2,)), l2 / columns(t2, (2,))
    total = w0 + w1 + w2
    w0, w1, w2 = w0 / total, w1 / total, w2 / total  # perspective-correct barycentrics, [p, 1] each
    attrs = (3, 4, 5, 6, 7, 8)  # normal, albedo
    mixed = columns(t0, attrs) * w0 + columns(t1, attrs) * w1 + columns(t2, attrs) * w2  # [p, 6]
    normal = safe_normalize(columns(mixed, (0, 1, 2)))
    albedo = columns(mixed, (3, 4, 5))
    return albedo * (sh_basis(normal) @ light.reshape(3, 9).T)


def photometric_term(rendered, pixel_rgb, pixel_weight) -> torch.Tensor:
    """Weighted mean over pixels of the squared RGB error: ``[p,3]``, ``[p,3]``, ``[p]`` -> scalar."""
    err = ((rendered - pixel_rgb) ** 2).sum(dim=1)
    return (err * pixel_weight).sum() / (pixel_weight.sum() + EPS)


def l2(x: torch.Tensor) -> torch.Tensor:
    """Squared L2 norm (the regulariser of unit-variance coefficients)."""
    return (x * x).sum()
