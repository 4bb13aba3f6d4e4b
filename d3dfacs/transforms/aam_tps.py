"""Step 2, ``aam_tps``: the paper's method. An AAM per sequence, trained on
its annotated frames, tracks the 47 landmarks; a TPS from each frame's
landmarks to the neutral frame's gives the dense correspondence."""
from __future__ import annotations

from ..registration.track import track_aam_tps
from ._register import (CACHE_VIEWS, NEUTRAL_PARAMS, RASTERISE_STEP, annotated_frames,
                        choose_neutral, load_sequence, registration_outputs, rendering_outputs,
                        write_registration)
from .base import RAW_STEP, Param, Transform

AAM_PARAMS = (
    Param("reference_scale", float, 64.0, minimum=16.0, maximum=512.0,
          help="size of the AAM's shape-normalised reference frame, px"),
    Param("shape_variance", float, 0.98, minimum=0.5, maximum=1.0),
    Param("appearance_variance", float, 0.98, minimum=0.5, maximum=1.0),
    Param("max_nfev", int, 40, minimum=1, maximum=1000, help="LM evaluations per frame"),
    Param("grid_step", int, 0, minimum=0, maximum=64,
          help="TPS evaluation grid, px (0: chosen by image size)"),
)


def aam_arguments(inputs, params) -> dict:
    return dict(annotated=annotated_frames(inputs), reference_scale=params["reference_scale"],
                shape_variance=params["shape_variance"],
                appearance_variance=params["appearance_variance"],
                max_nfev=params["max_nfev"], grid_step=params["grid_step"] or None)


class AamTps(Transform):
    def compute(self, inputs, outputs, params):
        textures, image3d, masks = load_sequence(inputs)
        neutral = choose_neutral(textures, masks, params)
        result = track_aam_tps(list(textures), neutral, fold_region=masks[neutral],
                               **aam_arguments(inputs, params))
        return write_registration(inputs, outputs, result, textures, image3d, masks)


TRANSFORM = AamTps(
    name="aam_tps", version="4",  # 4: the AAM's PCA and similarity fit are geometry's (issue 24)
    description="Track 47 landmarks with a per-sequence AAM, warp densely by TPS.",
    params=NEUTRAL_PARAMS + AAM_PARAMS + (CACHE_VIEWS,), reads=(RAW_STEP, RASTERISE_STEP),
    writes=registration_outputs(),
    optional_writes=rendering_outputs(), extra={"order": 4})
