"""Step 3, ``register_global``: every sequence into one template's UV frame.

One neutral pose is the global template (by default the neutral frame of
the first sequence of the first subject); each subject's first sequence is
that subject's own template (:func:`subject_template`). How a sequence's
neutral frame is put into correspondence with it (``refine``):

- ``rigid3d`` (the default): in 3D. Within a subject the two neutral
  surfaces are one face in two head poses, so the rigid motion between
  them (landmarks lifted to 3D through Step 1's image, Kabsch, then robust
  point-to-plane ICP between the surfaces) gives the warp to the subject's
  template, whatever the poses (:mod:`d3dfacs.registration.surface_map`).
  Across subjects the subject template's surface is mapped onto the global
  template's by optimal-step non-rigid ICP with the lifted landmarks
  (:func:`d3dfacs.registration.nicp.nicp`). Where a surface has no match
  (a hole, the edge of the scan) the 47-landmark TPS fills in.
- ``dense``: in UV, one dense TPS warp from the 47 landmarks refined by the
  landmark-constrained dense flow between the two neutral textures
  (:func:`d3dfacs.registration.dense_flow.refine_warp`); across subjects
  via the subject's template and the landmark TPS between the templates.
- ``none``: the paper's Step 3, the landmark TPS alone.

The per-frame warps of a Step 2 method are composed with it, giving every
frame of every sequence in one common UV frame.

What is stored is the registration, not its renderings: the template warp
(compact, ``template_warp_field``; its ``sources`` attribute names the
Step 2 output, ``frame_warps``), the folds of each composed frame warp, and the neutral
index. A frame's global warp, texture, 3D image and mask are computed on
read (:class:`d3dfacs.transforms.views.ComposedRenderings`), or stored too
with ``cache_views=true``.
"""
from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from ..names import DEFAULT_METHOD, DONE, STEP2_METHODS as METHODS, global_step
from ..registration.dense_flow import refine_warp
from ..registration.surface_map import nonrigid_warp, rigid_warp, surface_rigid
from ..registration.track import register_to_template
from ..registration.warp import compose, compose_planes, count_folds, warp_planes
from ._register import (CACHE_VIEWS, RASTERISE_STEP, field_outputs, load_sequence,
                        rendering_outputs, view_sources, write_resampled, write_warp_field)
from ..registration.template import default_template, subject_template  # noqa: F401
from .base import RAW_STEP, OutputSpec, Param, Transform, whole_array_chunks
from .views import displacement_planes, open_output



def bind_template(store, params) -> dict:
    """``params`` with ``template`` filled in (the default when empty)."""
    return {**params, "template": params["template"] or default_template(store.table("sequences"))}


def template_input(store, params, derived, step: str) -> dict:
    """The ``extra_inputs`` entry of the template's done ``step`` output, or raise."""
    template = bind_template(store, params)["template"]
    key = (template, step)
    if key not in derived.index or derived.loc[key, "status"] != DONE:
        raise ParameterError(f"template {template!r} has no {step!r} output")
    row = derived.loc[key]
    return {"template": (str(row["array_path"]), str(row["fingerprint"]))}


def _neutral_landmarks(store, prefix: str) -> np.ndarray:
    index = int(store.open_array(f"{prefix}/neutral_index")[0])
    landmarks = open_output(store, prefix, "landmarks")[index]
    if not np.all(np.isfinite(landmarks)):
        raise ParameterError(f"{prefix}: the neutral frame has no tracked landmarks")
    return np.asarray(landmarks, np.float64)


def _neutral_image(store, prefix: str):
    index = int(store.open_array(f"{prefix}/neutral_index")[0])
    return open_output(store, prefix, "texture")[index], open_output(store, prefix, "mask")[index]


def _neutral_surface(store, prefix: str):
    """The neutral frame's 3D image (mm, float64), mask and landmarks (px)."""
    index = int(store.open_array(f"{prefix}/neutral_index")[0])
    image3d = np.asarray(open_output(store, prefix, "image3d")[index], np.float64)
    return image3d, np.asarray(open_output(store, prefix, "mask")[index], bool), \
        _neutral_landmarks(store, prefix)


#: Non-rigid ICP across subjects: stiffer than nicp's default and with the
#: landmarks kept to the last stage. Between two people, the skin far from
#: the landmarks has little to pin it along the surface, so a soft last stage
#: lets it slide; the landmarks and a firmer membrane keep it proportional.
ACROSS_NICP = {"stiffness": (10.0, 5.0, 3.0, 2.0), "landmark_weights": (10.0, 5.0, 5.0, 5.0)}


#: The last subject template -> template map, by (store, the two prefixes,
#: lattice, shape): every sequence of a subject shares it, and the prefixes
#: name their content, so a worker computes it once per subject, not per sequence.
_ACROSS: dict = {}


def _rigid3d_template_warp(inputs, params, neutral, image3d, mask, shape):
    """Step 3 with ``refine="rigid3d"``: correspondence found in 3D.

    Within a subject, the neutral surfaces of two sessions are one face in
    two head poses: the rigid motion between them (landmark Kabsch) gives
    the warp to the subject's template, whatever the poses (lifted landmarks,
    Kabsch, then point-to-plane ICP between the surfaces). Across subjects,
    the subject template's surface is mapped to the global template's by
    non-rigid ICP (:func:`d3dfacs.registration.nicp.nicp`) with the lifted
    landmarks. Where a surface has no match (holes, the edge of a scan) the
    47-landmark TPS fills in.
    """
    store = inputs._store
    prefixes = inputs.spec.input_prefixes
    anchor_prefix = prefixes.get("subject_template", prefixes["template"])
    anchor_image3d, anchor_mask, anchor = _neutral_surface(store, anchor_prefix)
    step_px = params["nicp_step_px"] or max(2, shape[0] // 64)
    motion = surface_rigid(anchor_image3d, anchor_mask, anchor, image3d, mask, neutral,
                           step_px=step_px)
    to_anchor = rigid_warp(anchor_image3d, anchor_mask, image3d, mask, motion.R, motion.t,
                           register_to_template(neutral, anchor, shape))
    if "subject_template" not in prefixes:
        return to_anchor
    key = (str(store.url), anchor_prefix, prefixes["template"], step_px, tuple(shape))
    if key not in _ACROSS:
        tpl_image3d, tpl_mask, template = _neutral_surface(store, prefixes["template"])
        _ACROSS.clear()   # one subject's map at a time: sequences come subject by subject
        _ACROSS[key] = nonrigid_warp(tpl_image3d, tpl_mask, template, anchor_image3d, anchor_mask,
                                     anchor, register_to_template(anchor, template, shape),
                                     step_px=step_px, **ACROSS_NICP)
    return compose(to_anchor, _ACROSS[key])


def _dense_template_warp(inputs, params, neutral, template, texture, mask, tps_warp):
    """Step 3 with ``refine="dense"``.

    Within the template's subject, the landmark TPS is refined by the dense
    flow between the template's and this neutral frame's textures (the same
    skin, so the flow finds the same points). Another subject's skin differs,
    so there the flow would follow texture rather than anatomy (measured:
    worse than the TPS). Such a sequence is registered densely to its own
    subject's template (:func:`subject_template`), which is mapped to the
    template by the 47-landmark TPS: every sequence of a subject then shares
    one cross-subject map.
    """
    store = inputs._store
    shape = tps_warp.shape[:2]
    anchor_prefix = inputs.spec.input_prefixes.get("subject_template",
                                                   inputs.spec.input_prefixes["template"])
    anchor = _neutral_landmarks(store, anchor_prefix)
    anchor_texture, anchor_mask = _neutral_image(store, anchor_prefix)
    to_anchor = tps_warp if "subject_template" not in inputs.spec.input_prefixes \
        else register_to_template(neutral, anchor, shape)
    to_anchor, _ = refine_warp(anchor_texture, anchor_mask, texture, mask,
                               to_anchor, anchor, landmark_weight=params["landmark_weight"],
                               fold_region=anchor_mask)
    if "subject_template" not in inputs.spec.input_prefixes:
        return to_anchor
    return compose(to_anchor, register_to_template(anchor, template, shape))


class RegisterGlobal(Transform):
    def step_name(self, params):
        return global_step(params["method"])

    def input_steps(self, params):
        return (RAW_STEP, RASTERISE_STEP, params["method"])

    def bind_params(self, store, params):
        return bind_template(store, params)

    def extra_inputs(self, store, sequence, params, derived):
        extra = template_input(store, params, derived, params["method"])
        own = subject_template(store.table("sequences"), sequence["subject"])
        if params["refine"] != "none" and own != params["template"]:
            key = (own, params["method"])
            if key not in derived.index or derived.loc[key, "status"] != DONE:
                raise ParameterError(f"subject template {own!r} has no {params['method']!r} "
                                     "output")
            row = derived.loc[key]
            extra["subject_template"] = (str(row["array_path"]), str(row["fingerprint"]))
        return extra

    def compute(self, inputs, outputs, params):
        store = inputs._store
        method = params["method"]
        frame_warps = inputs.array(method, "warp")
        neutral = _neutral_landmarks(store, inputs.spec.input_prefixes[method])
        template = _neutral_landmarks(store, inputs.spec.input_prefixes["template"])
        n, shape = frame_warps.shape[0], frame_warps.shape[1:3]
        template_warp = register_to_template(neutral, template, shape)
        prefix = inputs.spec.input_prefixes["template"]
        template_index = int(store.open_array(f"{prefix}/neutral_index")[0])
        template_mask = open_output(store, prefix, "mask")[template_index]
        own = int(inputs.array(method, "neutral_index")[0])
        if params["refine"] == "rigid3d":
            template_warp = _rigid3d_template_warp(
                inputs, params, neutral,
                np.asarray(inputs.array(RASTERISE_STEP, "image3d")[own], np.float64),
                np.asarray(inputs.array(RASTERISE_STEP, "mask")[own], bool), shape)
        elif params["refine"] == "dense":
            # Only the neutral frame's texture and mask: the renderings are views.
            template_warp = _dense_template_warp(
                inputs, params, neutral, template, inputs.array(RAW_STEP, "texture")[own],
                inputs.array(RASTERISE_STEP, "mask")[own], template_warp)
        folds = np.zeros(n, np.int32)
        step2 = inputs.spec.input_prefixes[method]
        template_planes = warp_planes(template_warp)
        kept = []  # the composed warps, only to store them with cache_views
        for i, moved in enumerate(displacement_planes(store, step2, range(n))):
            planes = compose_planes(moved, template_planes)
            folds[i] = count_folds(planes, mask=template_mask)
            if params["cache_views"]:
                kept.append(np.stack(planes, axis=-1))
        if params["cache_views"]:
            write_resampled(outputs, np.stack(kept), *load_sequence(inputs),
                            sources=view_sources(inputs), cache=True)
            outputs.create("template_warp", template_warp.shape)[...] = template_warp
            sources = {}
        else:  # the frames' global warps: views.ComposedRenderings recomputes them
            sources = {**view_sources(inputs), "frame_warps": step2}
        write_warp_field(outputs, template_warp[None], sources, name="template_warp_field")
        outputs.create("neutral_index", (1,))[...] = inputs.array(method, "neutral_index")[...]
        outputs.create("folds", folds.shape)[...] = folds
        return {"n_frames": int(n), "folds": int(folds.sum()),
                "template_folds": int(count_folds(template_warp))}


TRANSFORM = RegisterGlobal(
    # 7: refine=rigid3d, correspondence in 3D (the default).
    # 6: the template warp's leading axis is "template_frame" (1 long), not
    # "frame", so that plain xarray opens a global_ prefix as one Dataset.
    name="register_global", version="7",
    description="Warp every frame of every sequence into the template's UV frame.",
    params=(
        Param("method", str, DEFAULT_METHOD, choices=METHODS,
              help="the Step 2 registration to chain"),
        Param("template", str, "", help="template sequence id (default: the first sequence "
                                        "of the first subject)"),
        Param("refine", str, "rigid3d", choices=("rigid3d", "dense", "none"),
              help="how neutral frames are put into correspondence: in 3D (rigid3d: the rigid "
                   "motion within a subject, non-rigid ICP across subjects), or in UV by the "
                   "47-landmark TPS refined by the dense flow between the neutral textures "
                   "(dense) or alone (none, the paper's Step 3)"),
        Param("nicp_step_px", int, 0, minimum=0, maximum=64,
              help="with refine=rigid3d: lattice spacing (px) of the surface meshes that ICP "
                   "and non-rigid ICP align (0: rows / 64)"),
        Param("landmark_weight", float, 100.0, minimum=0.0, maximum=1e6,
              help="with refine=dense: weight of each landmark against the flow"),
        CACHE_VIEWS,
    ),
    reads=(RAW_STEP, RASTERISE_STEP),
    writes=(
        *field_outputs("template_warp_field", frame_dim="template_frame"),
        OutputSpec("folds", "int32", ("frame",), "pixels", whole_array_chunks),
        OutputSpec("neutral_index", "int32", ("one",), "", whole_array_chunks),
    ),
    optional_writes=field_outputs() + rendering_outputs() + (
        OutputSpec("template_warp", "float32", ("v", "u", "xy"), "px", whole_array_chunks),),
    extra={"order": 6, "step_prefix": "global_"})
