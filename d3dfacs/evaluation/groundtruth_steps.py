"""Steps 3-6 against ground truth: what the registered model is worth.

Step 2's dense error scores each frame against its own neutral frame. The
later steps need their own truth, all from the synthetic corpus's
per-vertex ground truth (``groundtruth/canonical_mm``: the subject's neutral
surface point each raw vertex shows; ``groundtruth/anatomical_mm``: the same
point on the shared reference face, :mod:`d3dfacs.synth.correspondence`):

- **Step 3** (global registration into the template's UV frame). For a
  template pixel ``p`` and frame t of sequence s, with ``W`` the stored
  global warp (template pixels -> frame-t pixels)::

      e(p) = || C_t(W(p)) - C_T(p) ||      (mm)

  with ``C`` the *canonical* images when s is the template's subject
  (within subject: the same face, exact) and the *anatomical* images
  otherwise (cross subject: distance on the reference face). Reported
  inside and outside the template's landmark hull, and per feature region
  (:func:`feature_regions`), at neutral frames and at all (sampled) frames;
  the template's own sequence is left out. Outside the hull the
  cross-subject truth is the proportional-grid *convention* of
  :mod:`d3dfacs.synth.correspondence`, not anatomy: errors there measure
  agreement with that convention.
- **Step 4** (sampled meshes). Vertex k of the template grid shows the
  template point ``C_T(g_k)``; in frame t the true position of that point
  is where the frame's raw mesh shows it: the point is located on the raw
  mesh laid out in canonical / anatomical coordinates (the closest point on
  its triangles, :func:`locate_on_mesh`) and its barycentric weights in that
  triangle are applied to the triangle's posed corners. This is exact for
  the piecewise-linear raw surface (an identity registration scores float
  rounding). (It used to be the inverse-distance weighting of the 4
  nearest raw vertices: a floor of about 0.5 mm under any registration.)
  The vertex error is the distance of the sampled vertex to it.
- **Step 5** (Procrustes pose). The pose removed from frame t relative to
  the sequence's neutral frame, ``P_t P_n^-1``, against the same relative
  ground-truth head pose (``groundtruth/head_pose``): the rotation angle
  between them (degrees) and the mean displacement they disagree by over
  the neutral mesh (mm).
- **Step 6** (model). Leave one subject out: a shape PCA of the other
  subjects' aligned meshes reconstructs the held-out subject's registered
  meshes from k parameters, scored against the held-out *ground-truth*
  meshes (the true positions of Step 4, with the same pose removed).
  Specificity: mean distance of random model instances (all subjects,
  ``b_i ~ N(0, lambda_i)``) to the nearest ground-truth mesh.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.spatial import Delaunay, cKDTree

from ..errors import ParameterError
from ..geometry.pca import dense_pca
from ..geometry.procrustes import remove_pose
from ..names import DONE, global_step, meshes_step, procrustes_step
from ..registration.template import default_template
from ..transforms.views import open_output
from .dense import canonical_image, dense_error_map
from .sources import frame_canonical_mesh, step_outputs

ANATOMICAL = "groundtruth/anatomical_mm"
#: The two parts of the template's UV frame split by its landmark hull.
HULL_PARTS = ("inside", "outside")
#: Feature regions of the template's UV frame, in label order (:func:`feature_regions`).
REGIONS = ("brows", "eyes", "nose", "mouth", "cheeks", "jaw")
#: Dilation of each feature's landmark polygon, as a fraction of the
#: distance between the eye centres (about 6 mm on a 64 mm face).
REGION_DILATION = 0.1
#: Depth of the jaw band below the mouth-corner line, as a fraction of the
#: eye-line-to-mouth-line distance (about 42 mm: down to the chin).
JAW_DEPTH = 0.5


@dataclass
class GroundTruthSteps:
    """Tables (name -> DataFrame) and notes of :func:`groundtruth_steps`."""

    tables: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def summary(self) -> pd.DataFrame:
        """One row per measure: ``step, measure, relation, value`` (means)."""
        rows = []
        s3 = self.tables.get("step3")
        if s3 is not None and len(s3):
            hull = s3["region"].isin(HULL_PARTS)
            for (rel, neutral, region), part in s3[hull].groupby(
                    ["relation", "is_neutral", "region"]):
                rows.append({"step": 3, "measure": f"dense {region} hull, "
                             f"{'neutral' if neutral else 'all'} frames (mm)",
                             "relation": rel, "value": _weighted(part)})
            for (rel, neutral), group in s3[~hull].groupby(["relation", "is_neutral"]):
                for region in [r for r in REGIONS if r in set(group["region"])]:
                    rows.append({"step": 3, "measure": f"dense {region} region, "
                                 f"{'neutral' if neutral else 'all'} frames (mm)",
                                 "relation": rel,
                                 "value": _weighted(group[group["region"] == region])})
        s4 = self.tables.get("step4")
        if s4 is not None and len(s4):
            for rel, part in s4.groupby("relation"):
                rows.append({"step": 4, "measure": "sampled-mesh vertex error (mm)",
                             "relation": rel, "value": float(part["mean_mm"].mean())})
        s5 = self.tables.get("step5")
        if s5 is not None and len(s5):
            rows.append({"step": 5, "measure": "pose rotation error (deg)", "relation": "all",
                         "value": float(s5["rotation_deg"].mean())})
            rows.append({"step": 5, "measure": "pose error on the face (mm)", "relation": "all",
                         "value": float(s5["pose_mm"].mean())})
        s6 = self.tables.get("step6")
        if s6 is not None and len(s6):
            last = s6.iloc[-1]
            rows.append({"step": 6, "measure": f"LOSO generalisation vs GT, k={int(last['k'])} (mm)",
                         "relation": "held-out subject", "value": float(last["generalisation_mm"])})
            rows.append({"step": 6, "measure": f"specificity vs GT, k={int(last['k'])} (mm)",
                         "relation": "all", "value": float(last["specificity_mm"])})
        return pd.DataFrame(rows, columns=["step", "measure", "relation", "value"])


def _weighted(part: pd.DataFrame) -> float:
    n = part["n_pixels"].to_numpy(np.float64)
    return float(np.sum(part["mean_mm"] * n) / max(n.sum(), 1.0))


def _template_of(store, method: str) -> str:
    derived = store.table("derived")
    rows = derived[(derived["step"] == global_step(method)) & (derived["status"] == DONE)]
    for text in rows["params_json"]:
        template = json.loads(text or "{}").get("template")
        if template:
            return template
    return default_template(store.table("sequences"))


class _Truth:
    """Ground-truth images and meshes of one sequence, cached per frame."""

    def __init__(self, store, row: Mapping):
        self.row = row
        self.raw = store.zarr_root[row["array_prefix"]]
        self.shape = self.raw["texture"].shape[1:3]
        self.has_anatomy = ANATOMICAL in self.raw
        self._images = {}

    def _span(self, name: str, index: int) -> slice:
        a, b = self.raw[name][index:index + 2]
        return slice(int(a), int(b))

    def image(self, index: int, anatomical: bool):
        key = (index, anatomical)
        if key not in self._images:
            canonical, uvs, faces_v, faces_vt = frame_canonical_mesh(self.raw, index)
            if anatomical:
                canonical = self.raw[ANATOMICAL][self._span("vertex_offsets", index)]
            self._images[key] = canonical_image(canonical, uvs, faces_v, faces_vt, self.shape)
        return self._images[key]

    def true_positions(self, index: int, points_mm: np.ndarray, anatomical: bool) -> np.ndarray:
        """Posed raw position where frame ``index`` shows each truth point (barycentric)."""
        span = self._span("vertex_offsets", index)
        key = self.raw[ANATOMICAL if anatomical else "groundtruth/canonical_mm"][span]
        faces = self.raw["faces_v"][self._span("face_offsets", index)]
        vertices = self.raw["vertices_mm"][span]
        return barycentric_truth(key, faces, vertices, points_mm)


def locate_on_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                   k: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest point on a triangle mesh to each point, exactly.

    Candidates are the ``k`` triangles with the nearest centroids; a point
    whose ``k``-th centroid is not beyond ``d + r`` (``d`` its best distance
    so far, ``r`` the largest centroid-to-corner distance of any triangle, so
    that no unseen triangle can be nearer) is checked against every triangle
    with a centroid within ``d + r``.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    points : (m, 3) float

    Returns
    -------
    triangle : (m,) int64
        Index of the face holding the closest point.
    barycentric : (m, 3) float64
        Its weights on that face's corners (sum 1).
    distance : (m,) float64
    """
    from trimesh.triangles import closest_point, points_to_barycentric
    corners = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    points = np.asarray(points, np.float64).reshape(-1, 3)
    centroids = corners.mean(axis=1)
    reach = float(np.linalg.norm(corners - centroids[:, None], axis=2).max(initial=0.0))
    tree = cKDTree(centroids)
    k = min(k, len(corners))
    centroid_distance, candidates = tree.query(points, k=k)
    candidates = candidates.reshape(len(points), k)
    nearest = closest_point(corners[candidates.ravel()], np.repeat(points, k, axis=0))
    distance = np.linalg.norm(nearest.reshape(len(points), k, 3) - points[:, None], axis=2)
    best = distance.argmin(axis=1)
    rows = np.arange(len(points))
    triangle, closest = candidates[rows, best], nearest.reshape(-1, k, 3)[rows, best]
    d = distance[rows, best]
    unsure = np.flatnonzero(np.asarray(centroid_distance).reshape(len(points), k)[:, -1]
                            <= d + reach) if k < len(corners) else ()
    for i in unsure:
        ball = np.asarray(tree.query_ball_point(points[i], d[i] + reach), np.int64)
        near = closest_point(corners[ball], np.repeat(points[i:i + 1], len(ball), axis=0))
        j = int(np.linalg.norm(near - points[i], axis=1).argmin())
        triangle[i], closest[i] = ball[j], near[j]
    d = np.linalg.norm(closest - points, axis=1)
    weights = points_to_barycentric(corners[triangle], closest, method="cramer")
    return triangle.astype(np.int64), weights, d


def barycentric_truth(key_mm: np.ndarray, faces: np.ndarray, posed_mm: np.ndarray,
                      points_mm: np.ndarray) -> np.ndarray:
    """Where a posed mesh shows points given in its key coordinates.

    Parameters
    ----------
    key_mm : (n, 3) float
        Each vertex's key (canonical or anatomical) coordinates, mm.
    faces : (f, 3) int
    posed_mm : (n, 3) float
        The same vertices as posed in the frame, mm.
    points_mm : (m, 3) float
        Points in key coordinates (on or near the key surface).

    Returns
    -------
    (m, 3) float64
        The closest key-surface point's barycentric weights applied to its
        triangle's posed corners: exact for the piecewise-linear surface.
    """
    faces = np.asarray(faces, np.int64)
    triangle, weights, _ = locate_on_mesh(key_mm, faces, points_mm)
    posed = np.asarray(posed_mm, np.float64)[faces[triangle]]
    return np.einsum("nk,nkd->nd", weights, posed)


def _hull_mask(points: np.ndarray, shape) -> np.ndarray:
    rows, cols = shape
    y, x = np.mgrid[0:rows, 0:cols]
    return Delaunay(points).find_simplex(np.column_stack([x.ravel(), y.ravel()])).reshape(shape) >= 0


def _group(name: str) -> str | None:
    """The feature group of a landmark name (:data:`d3dfacs.synth.face.LANDMARK_NAMES`)."""
    if "brow" in name:
        return "brows"
    if "_eye_" in name:
        return "eyes"
    if name.startswith("nose_") or name.endswith(("_ala", "_nostril")) or name == "subnasale":
        return "nose"
    if "lip" in name or name.startswith("mouth_"):
        return "mouth"
    return None


def _landmark_groups() -> dict[str, list[np.ndarray]]:
    """Landmark indices of each feature polygon: brows and eyes one per side."""
    from ..synth.face import LANDMARK_NAMES
    out: dict[str, list[np.ndarray]] = {}
    for region in REGIONS[:4]:
        names = [n for n in LANDMARK_NAMES if _group(n) == region]
        sides = ([[n for n in names if n.startswith(side)] for side in ("right_", "left_")]
                 if region in ("brows", "eyes") else [names])
        out[region] = [np.array([LANDMARK_NAMES.index(n) for n in side]) for side in sides]
    return out


def _polygon_mask(points: np.ndarray, shape) -> np.ndarray:
    """Pixels of the convex polygon of ``points`` (x=col, y=row), degenerate ones included."""
    from skimage.morphology import convex_hull_image
    seeds = np.zeros(shape, bool)
    cols = np.clip(np.round(points[:, 0]).astype(int), 0, shape[1] - 1)
    rows = np.clip(np.round(points[:, 1]).astype(int), 0, shape[0] - 1)
    seeds[rows, cols] = True
    return convex_hull_image(seeds) | seeds


def feature_regions(landmarks_px: np.ndarray, shape) -> dict[str, np.ndarray]:
    """Disjoint feature regions of a UV frame from its 47 landmarks.

    Rule:

    1. **brows, eyes, nose, mouth**: the convex polygon of the group's
       landmarks (each brow and each eye its own polygon; nose: bridge,
       tip, alae, nostrils, subnasale; mouth: the 16 lip points), dilated
       by :data:`REGION_DILATION` times the distance ``d`` between the eye
       centres. A pixel within reach of several features goes to the
       nearest (Euclidean distance to the polygons; ties in
       :data:`REGIONS` order).
    2. **jaw**: the remaining pixels below the line through the two mouth
       corners ("below" is from the brows toward the mouth), down to
       :data:`JAW_DEPTH` times the eye-line-to-mouth-line distance below
       it, and laterally between the two outer eye corners.
    3. the remaining pixels inside the landmark hull: **brows** above the
       line through the eye centres (the glabella, where AU 4 draws the
       brows together), **cheeks** below it (beside the nose, down to the
       mouth corners).

    So the regions are disjoint and together cover the hull; features and
    jaw reach outside it (a brow's dilation, the chin), cheeks do not.

    Parameters
    ----------
    landmarks_px : (47, 2) float
        The template's landmarks at its neutral frame, x = column, y = row.
    shape : (rows, cols)

    Returns
    -------
    dict region -> (rows, cols) bool mask, in :data:`REGIONS` order.
    """
    from scipy.ndimage import distance_transform_edt
    from ..synth.face import LANDMARK_NAMES
    points = np.asarray(landmarks_px, np.float64)
    groups = _landmark_groups()
    eyes = [points[i].mean(axis=0) for i in groups["eyes"]]
    reach = REGION_DILATION * float(np.linalg.norm(eyes[0] - eyes[1]))
    distance = np.stack([np.min([distance_transform_edt(~_polygon_mask(points[i], shape))
                                 for i in groups[r]], axis=0) for r in REGIONS[:4]])
    nearest = distance.argmin(axis=0)
    labels = np.where(distance.min(axis=0) <= reach, nearest, -1)
    index = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    corners = points[[index["mouth_corner_right"], index["mouth_corner_left"]]]
    outer = points[[index["right_eye_outer_corner"], index["left_eye_outer_corner"]]]
    down = points[np.concatenate(groups["mouth"])].mean(0) - points[
        np.concatenate(groups["brows"])].mean(0)
    down /= np.linalg.norm(down)
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    pixels = np.stack([x, y], axis=-1).astype(np.float64)
    depth = (pixels - corners.mean(0)) @ down          # distance below the mouth line
    across = (pixels - corners.mean(0)) @ np.array([-down[1], down[0]])
    span = np.sort((outer - corners.mean(0)) @ np.array([-down[1], down[0]]))
    eye_to_mouth = float((corners.mean(0) - outer.mean(0)) @ down)
    jaw = (depth > 0) & (depth <= JAW_DEPTH * eye_to_mouth) & (across >= span[0]) & (
        across <= span[1])
    labels = np.where((labels < 0) & jaw, REGIONS.index("jaw"), labels)
    hull = _hull_mask(points, shape)
    above_eyes = (pixels - np.mean(eyes, axis=0)) @ down < 0
    rest = (labels < 0) & hull
    labels = np.where(rest & above_eyes, REGIONS.index("brows"), labels)
    labels = np.where(rest & ~above_eyes, REGIONS.index("cheeks"), labels)
    return {name: labels == k for k, name in enumerate(REGIONS)}


def region_rows(error: np.ndarray, parts: Mapping[str, np.ndarray]) -> list[dict]:
    """``region, n_pixels, mean_mm`` of an error map over each named mask (finite pixels)."""
    rows = []
    for region, where in parts.items():
        values = error[where & np.isfinite(error)]
        rows.append({"region": region, "n_pixels": int(values.size),
                     "mean_mm": float(values.mean()) if values.size else np.nan})
    return rows


def _frames(n: int, neutral: int, frame_step: int) -> list[int]:
    return sorted(set(range(0, n, frame_step)) | {neutral})


def step3_table(store, sequences: pd.DataFrame, method: str, template: str,
                truths: Mapping[str, _Truth], *, frame_step: int = 4) -> pd.DataFrame:
    """Step 3 dense error per (sequence, frame, region); see the module docstring.

    ``region`` is ``inside`` / ``outside`` the template's landmark hull (a
    partition of the frame) or one of :data:`REGIONS` (a partition of the
    hull, reaching outside it; :func:`feature_regions`).
    """
    prefixes = step_outputs(store, global_step(method))
    tpl = truths[template]
    t_neutral = int(store.open_array(f"{prefixes[template]}/neutral_index")[0])
    landmarks = tpl.raw["groundtruth/landmarks_px"][t_neutral]
    hull = _hull_mask(landmarks, tpl.shape)
    parts = {"inside": hull, "outside": ~hull, **feature_regions(landmarks, tpl.shape)}
    rows = []
    for row in sequences.to_dict("records"):
        sid = row["sequence_id"]
        if sid == template or sid not in prefixes:
            continue
        truth = truths[sid]
        within = row["subject"] == tpl.row["subject"]
        if not within and not (truth.has_anatomy and tpl.has_anatomy):
            continue
        ref_mm, ref_mask = tpl.image(t_neutral, not within)
        warps = open_output(store, prefixes[sid], "warp")
        neutral = int(store.open_array(f"{prefixes[sid]}/neutral_index")[0])
        for index in _frames(warps.shape[0], neutral, frame_step):
            frame_mm, frame_mask = truth.image(index, not within)
            error = dense_error_map(ref_mm, ref_mask, frame_mm, frame_mask, warps[index])
            for part in region_rows(error, parts):
                rows.append({"sequence_id": sid, "subject": row["subject"],
                             "relation": "within" if within else "cross",
                             "frame_index": index, "is_neutral": index == neutral, **part})
    return pd.DataFrame(rows, columns=["sequence_id", "subject", "relation", "frame_index",
                                       "is_neutral", "region", "n_pixels", "mean_mm"])


def step4_meshes(store, sequences: pd.DataFrame, method: str, template: str,
                 truths: Mapping[str, _Truth], keep: np.ndarray, *, frame_step: int = 4):
    """Sampled-mesh vertex error per frame, and the true meshes (for Steps 5-6).

    Returns
    -------
    table : DataFrame ``sequence_id, subject, relation, frame_index, mean_mm``
    true_meshes : dict sequence_id -> (frame_indices, (f, v, 3) true posed vertices)
    """
    prefixes = step_outputs(store, meshes_step(method))
    grid = np.asarray(store.open_array(f"{prefixes[template]}/grid_px")[...])[keep]
    tpl = truths[template]
    t_neutral = int(store.open_array(f"{prefixes[template]}/neutral_index")[0])
    rows, true_meshes = [], {}
    for row in sequences.to_dict("records"):
        sid = row["sequence_id"]
        if sid not in prefixes:
            continue
        within = row["subject"] == tpl.row["subject"]
        if not within and not (truths[sid].has_anatomy and tpl.has_anatomy):
            continue
        image, mask = tpl.image(t_neutral, not within)
        points = image[grid[:, 1], grid[:, 0]].astype(np.float64)
        ok = mask[grid[:, 1], grid[:, 0]]
        vertices = store.open_array(f"{prefixes[sid]}/vertices_mm")
        neutral = int(store.open_array(f"{prefixes[sid]}/neutral_index")[0])
        indices = _frames(vertices.shape[0], neutral, frame_step)
        truth = np.stack([truths[sid].true_positions(i, points, not within) for i in indices])
        sampled = np.asarray(vertices.get_orthogonal_selection((indices, keep)), np.float64)
        for j, index in enumerate(indices):
            error = np.linalg.norm(sampled[j] - truth[j], axis=1)[ok]
            rows.append({"sequence_id": sid, "subject": row["subject"],
                         "relation": "within" if within else "cross", "frame_index": index,
                         "mean_mm": float(error.mean())})
        true_meshes[sid] = (indices, truth, ok)
    table = pd.DataFrame(rows, columns=["sequence_id", "subject", "relation", "frame_index",
                                        "mean_mm"])
    return table, true_meshes


def _rotation_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def step5_table(store, sequences: pd.DataFrame, method: str, truths, true_meshes) -> pd.DataFrame:
    """Relative Procrustes pose vs relative ground-truth head pose, per frame."""
    prefixes = step_outputs(store, procrustes_step(method))
    rows = []
    for sid, (indices, truth, ok) in true_meshes.items():
        if sid not in prefixes:
            continue
        poses = np.asarray(store.open_array(f"{prefixes[sid]}/pose")[...], np.float64)
        gt = np.asarray(truths[sid].raw["groundtruth/head_pose"][...], np.float64)
        neutral = int(store.open_array(f"{prefixes[sid]}/neutral_index")[0])
        face = truth[indices.index(neutral)][ok]
        homogeneous = np.column_stack([face, np.ones(len(face))])
        for index in indices:
            estimated = poses[index] @ np.linalg.inv(poses[neutral])
            true = gt[index] @ np.linalg.inv(gt[neutral])
            difference = (homogeneous @ (estimated - true).T)[:, :3]
            rows.append({"sequence_id": sid, "frame_index": index,
                         "rotation_deg": _rotation_deg(estimated[:3, :3] @ true[:3, :3].T),
                         "pose_mm": float(np.linalg.norm(difference, axis=1).mean())})
    return pd.DataFrame(rows, columns=["sequence_id", "frame_index", "rotation_deg", "pose_mm"])


def _aligned(store, method: str, true_meshes, keep: np.ndarray):
    """Registered and true meshes of each sequence with the Procrustes pose removed."""
    prefixes = step_outputs(store, procrustes_step(method))
    registered, truth = {}, {}
    for sid, (indices, true, ok) in true_meshes.items():
        if sid not in prefixes:
            continue
        poses = np.asarray(store.open_array(f"{prefixes[sid]}/pose")[...], np.float64)[indices]
        aligned = store.open_array(f"{prefixes[sid]}/vertices_mm")
        registered[sid] = np.asarray(aligned.get_orthogonal_selection((indices, keep)),
                                     np.float64)[:, ok]
        truth[sid] = remove_pose(true, poses)[:, ok]
    return registered, truth


def step6_table(registered: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray],
                subjects: Mapping[str, str], ks: Sequence[int], *, n_samples: int = 50,
                seed: int = 0) -> pd.DataFrame:
    """LOSO generalisation and specificity of a shape PCA, both against true meshes.

    Parameters
    ----------
    registered, truth : dict sequence_id -> (frames, vertices, 3) aligned meshes, mm
    subjects : dict sequence_id -> subject
    ks : component counts

    Returns
    -------
    DataFrame ``k, generalisation_mm, specificity_mm``
    """
    by_subject = {}
    for sid in registered:
        by_subject.setdefault(subjects[sid], []).append(sid)
    if len(by_subject) < 2:
        raise ParameterError("model generalisation needs sequences of at least 2 subjects")
    stack = lambda ids, d: np.concatenate([d[s] for s in ids])  # noqa: E731
    errors = {k: [] for k in ks}
    for subject, held in by_subject.items():
        train = stack([s for s in registered if subjects[s] != subject], registered)
        pca = dense_pca(train)
        y = stack(held, registered).reshape(-1, train[0].size) - pca.mean
        g = stack(held, truth).reshape(len(y), -1)
        b = y @ pca.components.T
        for k in ks:
            k_ = min(k, pca.n_components)
            rec = pca.mean + b[:, :k_] @ pca.components[:k_]
            errors[k].append(np.linalg.norm((rec - g).reshape(len(y), -1, 3), axis=-1).mean())
    everything = stack(list(registered), registered)
    pca = dense_pca(everything)
    targets = stack(list(truth), truth).reshape(len(everything), -1)
    tree_rows = targets
    rng = np.random.default_rng(seed)
    rows = []
    for k in ks:
        k_ = min(k, pca.n_components)
        b = rng.standard_normal((n_samples, k_)) * np.sqrt(pca.eigenvalues[:k_])
        samples = pca.mean + b @ pca.components[:k_]
        distance = np.linalg.norm((samples[:, None, :] - tree_rows[None]).reshape(
            n_samples, len(tree_rows), -1, 3), axis=-1).mean(axis=-1)
        rows.append({"k": int(k), "generalisation_mm": float(np.mean(errors[k])),
                     "specificity_mm": float(distance.min(axis=1).mean())})
    return pd.DataFrame(rows)


def groundtruth_steps(store, sequences: pd.DataFrame, method: str, *, frame_step: int = 4,
                      max_vertices: int = 1500, ks: Sequence[int] = (1, 2, 4, 8, 16),
                      seed: int = 0) -> GroundTruthSteps:
    """Score Steps 3-6 of ``method``'s chain against ground truth (module docstring).

    Parameters
    ----------
    store : d3dfacs.store.Store
    sequences : DataFrame
        ``sequences`` rows with ground truth.
    method : str
        The Step-2 method whose ``global_``, ``meshes_`` and ``procrustes_``
        outputs are scored (each part is skipped, with a note, when missing).
    frame_step : int
        Every ``frame_step``-th frame (plus the neutral).
    max_vertices : int
        Template-grid vertices scored (evenly subsampled).
    ks : component counts for Step 6.
    """
    result = GroundTruthSteps()
    template = _template_of(store, method)
    everything = store.table("sequences")
    rows = pd.concat([sequences, everything[everything["sequence_id"] == template]]
                     ).drop_duplicates("sequence_id")
    truths = {r["sequence_id"]: _Truth(store, r) for r in rows.to_dict("records")}
    if not truths[template].has_anatomy:
        result.notes.append("The corpus has no groundtruth/anatomical_mm (generated before the "
                            "cross-subject correspondence): cross-subject rows are left out.")
    if template in step_outputs(store, global_step(method)):
        result.tables["step3"] = step3_table(store, rows, method, template, truths,
                                             frame_step=frame_step)
    else:
        result.notes.append(f"No {global_step(method)} output for the template: Step 3 not scored.")
        return result
    meshes = step_outputs(store, meshes_step(method))
    if template not in meshes:
        result.notes.append(f"No {meshes_step(method)} output: Steps 4-6 not scored.")
        return result
    n = store.open_array(f"{meshes[template]}/grid_px").shape[0]
    keep = np.unique(np.linspace(0, n - 1, min(n, max_vertices)).round().astype(int))
    result.tables["step4"], true_meshes = step4_meshes(store, rows, method, template, truths,
                                                      keep, frame_step=frame_step)
    if not step_outputs(store, procrustes_step(method)):
        result.notes.append(f"No {procrustes_step(method)} output: Steps 5-6 not scored.")
        return result
    result.tables["step5"] = step5_table(store, rows, method, truths, true_meshes)
    registered, truth = _aligned(store, method, true_meshes, keep)
    subjects = dict(zip(rows["sequence_id"], rows["subject"]))
    if len({subjects[s] for s in registered}) >= 2:
        result.tables["step6"] = step6_table(registered, truth, subjects, ks, seed=seed)
    else:
        result.notes.append("Fewer than 2 subjects: no leave-one-subject-out model scores.")
    return result


def figure(result: GroundTruthSteps, path: "str | Path", title: str = "") -> str:
    """One figure: Step 3 bars, Step 4 per relation, Step 5 pose, Step 6 curves."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 3.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 4)
    s3 = result.tables.get("step3")
    if s3 is not None and len(s3):
        labels, values = [], []
        for (rel, neutral, region), part in s3[s3["region"].isin(HULL_PARTS)].groupby(
                ["relation", "is_neutral", "region"]):
            labels.append(f"{rel}\n{'neutral' if neutral else 'all'}\n{region}")
            values.append(_weighted(part))
        axes[0].bar(range(len(values)), values, color="tab:blue")
        axes[0].set_xticks(range(len(values)), labels, fontsize=6)
        axes[0].axhline(1.0, color="k", lw=0.6, ls="--")
    axes[0].set_title("Step 3 dense error (mm)", fontsize=9)
    s4 = result.tables.get("step4")
    if s4 is not None and len(s4):
        groups = list(s4.groupby("relation"))
        axes[1].boxplot([g["mean_mm"].to_numpy() for _, g in groups],
                        tick_labels=[k for k, _ in groups])
    axes[1].set_title("Step 4 vertex error vs GT (mm)", fontsize=9)
    s5 = result.tables.get("step5")
    if s5 is not None and len(s5):
        axes[2].hist(s5["pose_mm"], bins=20, color="tab:orange")
        axes[2].set_xlabel("pose error on the face (mm)")
    axes[2].set_title("Step 5 Procrustes pose vs GT", fontsize=9)
    s6 = result.tables.get("step6")
    if s6 is not None and len(s6):
        axes[3].plot(s6["k"], s6["generalisation_mm"], "o-", label="LOSO generalisation")
        axes[3].plot(s6["k"], s6["specificity_mm"], "s-", label="specificity")
        axes[3].set_xscale("log", base=2)
        axes[3].set_xlabel("components k")
        axes[3].legend(fontsize=7)
    axes[3].set_title("Step 6 model vs GT meshes (mm)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    return str(path)


def best_method(head: pd.DataFrame, methods: Sequence[str]) -> tuple[str | None, str]:
    """The Step-2 method the measures favour, and why, from the headline table.

    A method lowest on both landmark error (px@1024) and dense error (mm)
    wins outright; otherwise the lowest mean rank over the two (ties to the
    lower dense error), and the reason says it is a compromise.

    Returns
    -------
    method or None (no method with both measures), one-line reason
    """
    rows = head[head["method"].isin(methods)].dropna(
        subset=["landmark_error_px_1024", "dense_mean_mm"])
    if rows.empty:
        return None, "no method has both a landmark and a dense error"
    lm = rows.set_index("method")["landmark_error_px_1024"]
    dense = rows.set_index("method")["dense_mean_mm"]
    rank = (lm.rank() + dense.rank()) / 2
    best = min(rank.index, key=lambda m: (rank[m], dense[m]))

    def runner_up(series):
        others = series.drop(best)
        return "" if others.empty else f"; next {others.idxmin()} {others.min():.3g}"
    outright = lm.idxmin() == best and dense.idxmin() == best
    reason = (f"{best} is {'lowest on both measures' if outright else 'the best compromise'}: "
              f"landmark {lm[best]:.3g} px@1024{runner_up(lm)}, dense {dense[best]:.3g} mm"
              f"{runner_up(dense)} (over {int(rows['n_sequences'].max())} sequences)")
    return best, reason


def report_section(results: Mapping[str, GroundTruthSteps], figure_file: str | None) -> str:
    """The report's "Steps 3-6 against ground truth" section (markdown)."""
    lines = ["", "## Steps 3-6 against ground truth", "",
             "Scored by `d3dfacs.evaluation.groundtruth_steps` (definitions in its docstring): "
             "Step 3's dense error in the template's UV frame (within the template's subject "
             "on the canonical surface; across subjects on the anatomical correspondence of "
             "`d3dfacs.synth.correspondence`, a stated modelling choice), Step 4's vertex "
             "error against where the raw scan shows the same point, Step 5's pose against "
             "`groundtruth/head_pose`, Step 6's leave-one-subject-out generalisation and "
             "specificity against ground-truth meshes.", ""]
    if not results:
        return "\n".join(lines + ["No Step 3 output to score.", ""])
    for method, result in results.items():
        lines += [f"### {method}", "", "| step | measure | relation | value |", "|---|---|---|---|"]
        lines += [f"| {r.step} | {r.measure} | {r.relation} | {r.value:.3f} |"
                  for r in result.summary().itertuples()]
        lines += [f"- {n}" for n in result.notes] + [""]
    if figure_file:
        lines += [f"![Steps 3-6 vs ground truth]({figure_file})", ""]
    return "\n".join(lines)


def evaluate_chains(store, sequences: pd.DataFrame, methods: Sequence[str], out: Path, *,
                    frame_step: int = 4):
    """:func:`groundtruth_steps` for every method with a Step 3 output; the tables,
    one figure (the first chain scored to Step 6, else the first) and the section.

    Returns
    -------
    tables : dict name -> DataFrame (``groundtruth_<method>_<step>``)
    figure_file : str or None
    section : str (markdown)
    """
    results = {}
    for method in methods:
        if step_outputs(store, global_step(method)):
            results[method] = groundtruth_steps(store, sequences, method,
                                                frame_step=max(frame_step, 1))
    tables = {f"groundtruth_{m}_{name}": t for m, r in results.items()
              for name, t in r.tables.items()}
    figure_file = None
    if results:
        chosen = next((m for m, r in results.items() if "step6" in r.tables), next(iter(results)))
        figure_file = "groundtruth_steps.png"
        figure(results[chosen], out / figure_file, f"Steps 3-6 of {chosen} vs ground truth")
    return tables, figure_file, report_section(results, figure_file)
