"""Step 2, ``aam_dense`` (beyond the paper): the AAM's 47 landmarks as
constraints of a dense flow to the neutral frame, on covered pixels only,
with occlusion (forward-backward) rejection, extrapolation beyond the
landmarks' hull from the flow, and fold-free warps
(:mod:`d3dfacs.registration.dense_flow`)."""
from __future__ import annotations

from ..registration.dense_flow import track_aam_dense
from ._register import (CACHE_VIEWS, NEUTRAL_PARAMS, RASTERISE_STEP, choose_neutral, load_sequence,
                        registration_outputs, rendering_outputs, write_registration)
from .aam_tps import AAM_PARAMS, aam_arguments
from .base import RAW_STEP, Param, Transform


class AamDense(Transform):
    def compute(self, inputs, outputs, params):
        textures, image3d, masks = load_sequence(inputs)
        neutral = choose_neutral(textures, masks, params)
        result = track_aam_dense(list(textures), neutral, masks=masks,
                                 landmark_weight=params["landmark_weight"],
                                 fb_max_px=params["fb_max_px"],
                                 iterations=params["flow_iterations"],
                                 **aam_arguments(inputs, params))
        return write_registration(inputs, outputs, result, textures, image3d, masks)


TRANSFORM = AamDense(
    name="aam_dense", version="3",  # 3: the AAM's PCA and similarity fit are geometry's (issue 24)
    description="AAM landmarks constraining a dense, occlusion-aware, fold-free flow "
                "to the neutral frame.",
    params=NEUTRAL_PARAMS + AAM_PARAMS + (
        Param("landmark_weight", float, 100.0, minimum=0.0, maximum=1e6,
              help="weight of each AAM landmark against the flow, in pixels of flow evidence"),
        Param("fb_max_px", float, 1.0, minimum=0.05, maximum=20.0,
              help="forward-backward consistency threshold of the flow, px (at <= 512 rows)"),
        Param("flow_iterations", int, 1, minimum=1, maximum=5, help="dense flow passes"),
        CACHE_VIEWS,
    ),
    reads=(RAW_STEP, RASTERISE_STEP), writes=registration_outputs(),
    optional_writes=rendering_outputs(), extra={"order": 5})
