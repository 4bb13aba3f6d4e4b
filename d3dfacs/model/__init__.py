"""The dynamic 3D morphable model (Step 6): linear shape and texture models,
AU displacements, synthesis, persistence, export, figures.

One concept a module: :mod:`.linear` (the PCA model of eqs. 3-4),
:mod:`.morphable` (shape + texture over one topology), :mod:`.au_basis`
(AU displacements for synthesis), :mod:`.build` (streaming-PCA build and
provenance), :mod:`.resynthesis` (Section 5), :mod:`.storage` (Zarr),
:mod:`.export` (textured OBJ), :mod:`.texture` (UV texture samples),
:mod:`.api` (store-level jobs) and :mod:`.figures`.
"""
from .au_basis import AUBasis, learn_au_displacements
from .build import build_model
from .export import checkerboard, export_textured_obj
from .linear import LinearModel
from .morphable import MorphableModel
from .resynthesis import parameterise_sequence, resynthesis_report, resynthesise
from .storage import MODEL_KIND, SCHEMA_VERSION, list_models, load_model, save_model
from .texture import model_texture_image, texture_region, texture_size, uv_texture_samples

__all__ = ["LinearModel", "MorphableModel", "AUBasis", "build_model", "save_model",
           "load_model", "list_models", "parameterise_sequence", "resynthesise",
           "resynthesis_report", "learn_au_displacements", "export_textured_obj",
           "checkerboard", "model_texture_image", "texture_region", "texture_size",
           "uv_texture_samples", "MODEL_KIND", "SCHEMA_VERSION"]
