"""The detail model of a bundle (paper §4.2; contract 1.2): ``G_detail`` and ``G_exp`` through
the bundle's ONNX graphs, their condition maps from base-model faces, and their output maps as
UV-grid meshes and textures.

Map units (``model["detail"]["map_units"]``): a geometry map is the offset from the mean face's
geometry map (``detail_mean_geometry``, cm) times ``geometry_scale``; a texture map is ``2 t - 1``
for sRGB ``t`` in [0, 1]; all maps are ``[1, C, R, R]`` (row 0 at v = 1) and zero outside the UV
mask. ``G_detail``: condition ``[S_base, T_base]`` -> ``[S_detail, T_detail]``; ``G_exp``:
condition ``[S_detail + E_base, E_base]`` -> ``S_refine`` (docs/design.md §2).

Latent inputs: ``z`` ``[1, z_dim]`` from N(0, I) and the noise maps ``[1, 1, r, r]`` from N(0, 1)
(:meth:`DetailModel.random_latent`). The UV-grid mesh (:class:`~fv_runtime.uv_maps.UVLayout`)
has one vertex per texel of the mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bundle import Bundle, load_bundle
from .contract import BundleError, DetailNames
from .uv_maps import UVLayout, bundle_layout, dilate_into

TEXTURE_DILATE = 8  # texels the texture's colours grow past the mask


@dataclass(frozen=True)
class Latent:
    """A generator's latent code: ``z [1, z_dim] float32`` and ``noise`` (``[1, 1, r, r] float32``
    each, in the graphs' order)."""

    z: np.ndarray
    noise: tuple[np.ndarray, ...]

    def to_dict(self) -> dict:
        return {"z": self.z.reshape(-1).tolist(), "noise": [n.reshape(n.shape[-2:]).tolist() for n in self.noise]}


class DetailModel:
    """The generators of a bundle that has a detail model.

    Args:
        bundle: the bundle.
        engine: ``engine(graph_name, feeds) -> outputs`` runs the generators' graphs (default:
            the bundle's onnxruntime sessions; the torch reference of ``fv_training`` swaps in
            autograd).

    Raises:
        BundleError: the bundle has no detail model, or its UV mask is not its topology's.
    """

    def __init__(self, bundle: Bundle, engine=None):
        m = bundle.manifest
        detail = m.model.get("detail")
        if not detail or not detail.get("generators"):
            raise BundleError(f"bundle {bundle.root} has no detail model (export one with fv-export detail)")
        self.bundle = bundle
        self.engine = engine or (lambda name, feeds: bundle.session(name).run(None, feeds))
        self.resolution = int(detail["resolution"])
        self.generators = detail["generators"]
        self.geometry_scale = float(detail["map_units"]["geometry_scale"])
        self.layout = bundle_layout(bundle, self.resolution)
        if not np.array_equal(self.layout.mask, bundle.array(DetailNames.MASK).astype(bool)):
            raise BundleError(f"bundle {bundle.root}: its detail mask is not the UV layout of its topology")
        self.mask = self.layout.mask.astype(np.float32)[None, None]
        self.mean_geometry = np.asarray(bundle.array(DetailNames.MEAN_GEOMETRY), np.float32)[None]

    @staticmethod
    def available(bundle: Bundle) -> bool:
        """Whether ``bundle`` has a detail model."""
        return bool(bundle.manifest.model.get("detail", {}).get("generators"))

    @classmethod
    def load(cls, path=None) -> DetailModel:
        return cls(load_bundle(path))

    @property
    def kinds(self) -> tuple[str, ...]:
        """The generators the bundle has (``"detail"``, ``"exp"``)."""
        return tuple(k for k in DetailNames.KINDS if k in self.generators)

    def has(self, kind: str) -> bool:
        return kind in self.generators

    # ------------------------------------------------------------------ maps
    def geometry_map(self, vertices: np.ndarray) -> np.ndarray:
        """``[1, 3, R, R] float32`` network-unit geometry map of a mesh ``[n, 3]`` of the topology."""
        g = np.moveaxis(self.layout.unwrap(vertices), -1, 0)[None]
        return ((g - self.mean_geometry) * self.geometry_scale * self.mask).astype(np.float32)

    def offset_map(self, offsets: np.ndarray) -> np.ndarray:
        """``[1, 3, R, R] float32`` network-unit map of per-vertex offsets ``[n, 3]`` (cm), e.g. an
        expression offset."""
        return (np.moveaxis(self.layout.unwrap(offsets), -1, 0)[None] * self.geometry_scale * self.mask).astype(np.float32)

    def texture_map(self, colours: np.ndarray) -> np.ndarray:
        """``[1, 3, R, R] float32`` network-unit texture map of per-vertex sRGB colours ``[n, 3]``."""
        t = np.moveaxis(self.layout.unwrap(np.clip(colours, 0.0, 1.0)), -1, 0)[None]
        return ((t * 2.0 - 1.0) * self.mask).astype(np.float32)

    def detail_condition(self, vertices: np.ndarray, colours: np.ndarray) -> np.ndarray:
        """``G_detail``'s condition ``[1, 6, R, R]`` of a base face (its neutral geometry and albedo)."""
        return np.concatenate([self.geometry_map(vertices), self.texture_map(colours)], axis=1)

    def exp_condition(self, detail_geometry: np.ndarray, exp_offset: np.ndarray) -> np.ndarray:
        """``G_exp``'s condition ``[1, 6, R, R]``: ``[S_detail + E_base, E_base]`` from a detailed
        geometry map ``[1, 3, R, R]`` (network units) and the base expression's per-vertex offset
        ``[n, 3]`` (cm)."""
        e = self.offset_map(exp_offset)
        return np.concatenate([detail_geometry[:, :3] + e, e], axis=1).astype(np.float32)

    def texel_positions(self, maps: np.ndarray) -> np.ndarray:
        """``[m, 3] float32`` model-frame positions (cm) of the texels of a geometry map ``[1, >=3,
        R, R]`` (network units): the UV-grid mesh's vertices."""
        g = maps[0, :3] / self.geometry_scale + self.mean_geometry[0]
        return self.layout.from_map(np.moveaxis(g, 0, -1)).astype(np.float32)

    def texture_image(self, maps: np.ndarray, channels: slice = slice(3, 6)) -> np.ndarray:
        """``[R, R, 3] uint8`` sRGB texture of a map's texture channels (row 0 at v = 1), the
        mask's colours grown a few texels outwards (:func:`~fv_runtime.uv_maps.dilate_into`) so that
        bilinear lookups at the mask's border do not bleed black."""
        t = np.clip((np.moveaxis(maps[0, channels], 0, -1) + 1.0) * 0.5, 0.0, 1.0).astype(np.float32)
        t = dilate_into(t, self.layout.mask, TEXTURE_DILATE)
        return np.round(t * 255.0).astype(np.uint8)

    # ------------------------------------------------------------------ graphs
    def random_latent(self, kind: str, rng: np.random.Generator) -> Latent:
        """Fresh ``z`` and noise maps from N(0, 1) for generator ``kind``."""
        spec = self._spec(kind)
        z = rng.standard_normal((1, int(spec["z_dim"]))).astype(np.float32)
        noise = tuple(rng.standard_normal((1, *s)).astype(np.float32) for s in spec["noise_shapes"])
        return Latent(z, noise)

    def encode(self, kind: str, condition: np.ndarray) -> list[np.ndarray]:
        """The encoder's features of ``condition`` (``g_<kind>_encoder``), run once per fit."""
        self._spec(kind)
        return list(self.engine(DetailNames.graph(kind, "encoder"), {"condition": condition}))

    def generate(self, kind: str, condition: np.ndarray, latent: Latent) -> np.ndarray:
        """``[1, C, R, R]`` maps of generator ``kind`` (``g_<kind>_forward``)."""
        self._spec(kind)
        feeds = {DetailNames.z(kind): latent.z, "condition": condition,
                 **{DetailNames.noise(i): n for i, n in enumerate(latent.noise)}}
        return self.engine(DetailNames.graph(kind, "forward"), feeds)[0]

    def vjp(self, kind: str, condition: np.ndarray, features: list[np.ndarray], latent: Latent,
            grad_maps: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
        """``(maps, grad_z, grad_noise)``: the maps and ``grad_maps^T d maps / d (z, noise)``
        (``g_<kind>_vjp``)."""
        spec = self._spec(kind)
        feeds = {DetailNames.z(kind): latent.z, "condition": condition, "grad_maps": grad_maps.astype(np.float32),
                 **{DetailNames.noise(i): n for i, n in enumerate(latent.noise)},
                 **{DetailNames.feature(s[1]): f for s, f in zip(spec["feature_shapes"], features)}}
        out = self.engine(DetailNames.graph(kind, "vjp"), feeds)
        return out[0], out[1], tuple(out[2:])

    def has_step(self, kind: str) -> bool:
        """Whether the bundle has the fused step graph ``g_<kind>_step`` (contract 1.5)."""
        return kind in self.generators and DetailNames.graph(kind, "step") in self.bundle.manifest.graphs

    def step(self, kind: str, condition: np.ndarray, features: list[np.ndarray], latent: Latent, extra: np.ndarray,
             data: dict[str, np.ndarray]) -> tuple[float, np.ndarray, tuple[np.ndarray, ...], np.ndarray]:
        """``(loss, grad_z, grad_noise, maps)`` of one fused fitting step (``g_<kind>_step``):
        the render loss of the UV-grid mesh of the generator's maps at ``latent`` and its
        gradients; ``extra`` is the ``offset_map [1, 3, R, R]`` (``detail``) or the
        ``texel_albedo [n_texels, 3]`` (``exp``), ``data`` the ``fit_detail`` graph's per-call
        inputs (pose, light, camera, triangles, pixels, landmarks, weights)."""
        spec = self._spec(kind)
        feeds = {DetailNames.z(kind): latent.z, "condition": condition,
                 **{DetailNames.noise(i): n for i, n in enumerate(latent.noise)},
                 **{DetailNames.feature(s[1]): f for s, f in zip(spec["feature_shapes"], features)},
                 ("offset_map" if kind == "detail" else "texel_albedo"): extra.astype(np.float32), **data}
        out = self.engine(DetailNames.graph(kind, "step"), feeds)
        return float(out[0]), out[1], tuple(out[2:-1]), out[-1]

    def _spec(self, kind: str) -> dict:
        if kind not in self.generators:
            raise BundleError(f"bundle {self.bundle.root} has no {kind} generator (it has {', '.join(self.kinds)})")
        return self.generators[kind]


__all__ = ["DetailModel", "Latent", "UVLayout"]
