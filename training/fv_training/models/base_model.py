"""Building the PCA base model (paper §4.1) from meshes sampled from the ICT prior.

shape = mean + sum s_i alpha_i (m components), texture = mean + sum t_i beta_i (k components,
per-vertex RGB from the procedural albedo generator), expression = sum e_i gamma_i (l
components of identity-aware expression offsets). Every basis is stored with its standard
deviations so that coefficients are unit-variance.
"""

from __future__ import annotations

import logging
import platform
from dataclasses import asdict, dataclass

import numpy as np

from fv_export.base_model_file import BaseModelArrays

from ..synth.albedo import generate_vertex_albedo
from .ict_prior import FacePrior
from .pca import PCABasis, fit_pca
from .sampling import sample_expression_offsets, sample_identities

log = logging.getLogger(__name__)

ICT_SOURCE = "ICT FaceKit Light (USC Institute for Creative Technologies), face area, MIT licence"
ICT_LICENCE_FILE = "LICENSE.ict-facekit.txt"


class BuildConfigError(ValueError):
    """A base-model build option is out of range."""


@dataclass(frozen=True)
class BaseBuildConfig:
    """Options of ``fv-train base``; defaults are those of the embedded default bundle.

    Attributes:
        seed: master seed; every random stream derives from it.
        n_identities: neutral identities for the shape PCA.
        n_expressions: expression samples for the expression PCA.
        n_expression_identities: identities the expressions are transferred to.
        n_textures: procedural albedos for the texture PCA.
        n_shape, n_exp, n_tex: components asked for (paper: 120, 64, 200); fewer are kept
            when the data span fewer dimensions, and the build says so.
        tex_resolution: UV resolution of the procedural albedo before baking to vertices.
    """

    seed: int = 0
    n_identities: int = 1000
    n_expressions: int = 2000
    n_expression_identities: int = 200
    n_textures: int = 1000
    n_shape: int = 120
    n_exp: int = 64
    n_tex: int = 200
    tex_resolution: int = 256

    def __post_init__(self) -> None:
        for name in ("n_identities", "n_expressions", "n_expression_identities", "n_textures",
                     "n_shape", "n_exp", "n_tex"):
            if getattr(self, name) < 1:
                raise BuildConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        for count in ("n_identities", "n_expressions", "n_textures"):
            if getattr(self, count) < 2:
                raise BuildConfigError(f"{count} must be at least 2 for a PCA")
        if self.n_expression_identities > self.n_identities:
            raise BuildConfigError("n_expression_identities cannot exceed n_identities")
        if self.seed < 0:
            raise BuildConfigError(f"seed must be non-negative, got {self.seed}")
        if self.tex_resolution < 16:
            raise BuildConfigError(f"tex_resolution must be at least 16, got {self.tex_resolution}")

    @staticmethod
    def from_options(**options: int | None) -> BaseBuildConfig:
        """Build from CLI options, where ``None`` means "not given" (keeps the default)."""
        return BaseBuildConfig(**{k: v for k, v in options.items() if v is not None})


def _basis_record(pca: PCABasis) -> dict:
    return {"kept": len(pca.std), "requested": pca.requested, "samples": pca.n_samples}


def build_base_model(prior: FacePrior, config: BaseBuildConfig) -> BaseModelArrays:
    """Sample the training meshes, fit the three PCAs, and return the model arrays."""
    seeds = np.random.SeedSequence(config.seed).spawn(3)
    rng_id, rng_exp = np.random.default_rng(seeds[0]), np.random.default_rng(seeds[1])
    tex_seed = int(seeds[2].generate_state(1)[0])
    n = prior.n_vertices

    log.info("shape: %d identities", config.n_identities)
    identities = sample_identities(prior, config.n_identities, rng_id)
    shape_pca = fit_pca(identities.reshape(config.n_identities, -1), config.n_shape)

    log.info("expression: %d samples on %d identities", config.n_expressions, config.n_expression_identities)
    offsets = sample_expression_offsets(prior, identities[: config.n_expression_identities], config.n_expressions, rng_exp)
    del identities
    exp_pca = fit_pca(offsets.reshape(config.n_expressions, -1), config.n_exp, center=False)
    del offsets

    log.info("texture: %d procedural albedos at %d^2", config.n_textures, config.tex_resolution)
    vertex_uv = prior.vertex_uv()
    albedo = generate_vertex_albedo(vertex_uv, vertex_uv[prior.landmarks], config.n_textures, tex_seed,
                                    resolution=config.tex_resolution)
    tex_pca = fit_pca(albedo.reshape(config.n_textures, -1), config.n_tex)
    del albedo

    meta = {
        "name": "fv-base-ict",
        "units": "cm",
        "build_config": asdict(config),
        "data_source": ICT_SOURCE,
        "albedo": "procedural UV-space generator (fv_training.synth.albedo), baked to vertices",
        "bases": {"shape": _basis_record(shape_pca), "exp": _basis_record(exp_pca), "tex": _basis_record(tex_pca)},
        "explained_variance": {
            "shape": shape_pca.explained_table(),
            "exp": exp_pca.explained_table(),
            "tex": tex_pca.explained_table(),
        },
        "built_with": {"python": platform.python_version(), "numpy": np.__version__},
        "licence_files": {ICT_LICENCE_FILE: prior.licence},
    }
    f32 = np.float32
    return BaseModelArrays(
        mean_shape=shape_pca.mean.reshape(n, 3).astype(f32),
        shape_basis=shape_pca.components.astype(f32),
        shape_std=shape_pca.std.astype(f32),
        exp_basis=exp_pca.components.astype(f32),
        exp_std=exp_pca.std.astype(f32),
        mean_tex=tex_pca.mean.reshape(n, 3).astype(f32),
        tex_basis=tex_pca.components.astype(f32),
        tex_std=tex_pca.std.astype(f32),
        triangles=prior.triangles,
        uv=prior.uv,
        tri_uv=prior.tri_uv,
        landmarks_68=prior.landmarks,
        meta=meta,
    )
