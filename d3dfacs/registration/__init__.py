"""Non-rigid registration of UV sequences (the paper's Section 4.2, Steps 2-3).

Plain functions over numpy arrays:

- :mod:`.warp` -- warp fields: ``resample``, ``compose``, ``identity_warp``,
  ``invert_warp``, ``fold_mask``, ``count_folds``.
- :mod:`.tps` -- thin-plate splines: ``fit_tps``, ``evaluate_tps``,
  ``dense_tps_warp``.
- :mod:`.flow` -- dense pyramidal Lucas-Kanade (``dense_lk``) and the
  paper's concatenated flow (``concatenated_flow``).
- :mod:`.aam` -- Active Appearance Model (eqs. 1-2): ``build_aam``,
  ``fit_aam``, ``is_diverged``.
- :mod:`.track` -- per-sequence drivers returning a ``TrackResult``:
  ``track_lk``, ``track_lk_tps``, ``track_aam_tps``, ``track_aam_flow``,
  plus ``select_neutral`` and ``register_to_template``.
- :mod:`.dense_flow` -- ``track_aam_dense`` (the AAM landmarks constraining
  an occlusion-aware, fold-free dense flow to the neutral frame) and
  ``refine_warp``, which Step 3 also uses.
- :mod:`.rigid` -- rigid alignment of 3D meshes not in correspondence:
  ``kabsch`` (on the one similarity fit), ``icp_point_to_plane`` (robust,
  hole-aware) and ``rigid_align`` (landmarks, then ICP), returning a
  ``RigidResult``.
- :mod:`.nicp` -- ``nicp``, optimal-step non-rigid ICP (Amberg et al. 2007)
  of one mesh onto another, with landmarks and holes on both sides,
  returning a ``NicpResult``.

Warp convention: a warp from frame t to the neutral frame is a
``(rows, cols, 2)`` float32 field over the neutral frame's pixels giving the
``(x, y)`` position in frame t of the same skin point. Approximations and
measured error bounds are in ``schemas/registration.md``.
"""
from __future__ import annotations

from .aam import AAM, FitResult, build_aam, fit_aam, is_diverged
from .dense_flow import refine_warp, track_aam_dense
from .flow import concatenated_flow, dense_lk, pairwise_flows, track_points
from .nicp import NicpResult, nicp
from .rigid import RigidResult, icp_point_to_plane, kabsch, rigid_align
from .tps import TpsModel, dense_tps_warp, evaluate_tps, fit_tps
from .track import (TrackResult, chain_to_template, register_to_template, select_neutral,
                    track_aam_flow, track_aam_tps, track_lk, track_lk_tps)
from .warp import (compose, count_folds, fold_mask, identity_warp, invert_warp,
                   jacobian_determinant, resample, resample_masked)

__all__ = ["AAM", "FitResult", "NicpResult", "RigidResult", "TpsModel", "TrackResult",
           "build_aam", "chain_to_template", "compose", "concatenated_flow", "count_folds",
           "dense_lk", "dense_tps_warp", "evaluate_tps", "fit_aam", "fit_tps", "fold_mask",
           "icp_point_to_plane", "identity_warp", "invert_warp", "is_diverged",
           "jacobian_determinant", "kabsch", "nicp", "pairwise_flows", "refine_warp",
           "rigid_align",
           "register_to_template", "resample", "resample_masked", "select_neutral", "track_aam_flow",
           "track_aam_dense", "track_aam_tps", "track_lk", "track_lk_tps", "track_points"]
