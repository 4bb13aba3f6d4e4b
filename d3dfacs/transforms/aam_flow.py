"""Step 2, ``aam_flow`` (beyond the paper, its future work): AAM landmarks
anchor a TPS warp, refined by a smoothed residual flow computed only between
each registered frame and the neutral frame, so it cannot drift."""
from __future__ import annotations

from ..registration.track import track_aam_flow
from ._register import (CACHE_VIEWS, NEUTRAL_PARAMS, RASTERISE_STEP, choose_neutral, load_sequence,
                        registration_outputs, rendering_outputs, write_registration)
from .aam_tps import AAM_PARAMS, aam_arguments
from .base import RAW_STEP, Param, Transform


class AamFlow(Transform):
    def compute(self, inputs, outputs, params):
        textures, image3d, masks = load_sequence(inputs)
        neutral = choose_neutral(textures, masks, params)
        result = track_aam_flow(list(textures), neutral, mask=masks[neutral],
                                fold_region=masks[neutral],
                                flow_smooth_px=params["flow_smooth_px"],
                                max_flow_px=params["max_flow_px"],
                                **aam_arguments(inputs, params))
        return write_registration(inputs, outputs, result, textures, image3d, masks)


TRANSFORM = AamFlow(
    name="aam_flow", version="5",  # 5: the AAM's PCA and similarity fit are geometry's (issue 24)
    description="AAM+TPS refined by a non-drifting residual flow to the neutral frame.",
    params=NEUTRAL_PARAMS + AAM_PARAMS + (
        Param("flow_smooth_px", float, 6.0, minimum=0.0, help="smoothing of the residual flow, px"),
        Param("max_flow_px", float, 3.0, minimum=0.0, help="clamp of the residual flow, px"),
        CACHE_VIEWS,
    ),
    reads=(RAW_STEP, RASTERISE_STEP), writes=registration_outputs(),
    optional_writes=rendering_outputs(), extra={"order": 5})
