"""The FLAME-registered release layout: fixed-topology PLY meshes in metres.

The public D3DFACS alignments are FLAME fits: every frame has the same
5023 vertices and 9976 triangles, in correspondence, in metres, with only
a small residual rigid motion. We imitate that by sampling the synthetic
face at one fixed set of 5023 canonical parameter points: 68 on a closed
boundary curve and 4955 inside it, whose Delaunay triangulation of a
convex disc has exactly ``2 * 5023 - 68 - 2 = 9976`` triangles.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from ..errors import ParameterError
from ..io.ply import write_ply
from .face import domain_boundary, in_domain
from .scan import posed_surface
from .sequence import SequencePlan

FLAME_N_VERTICES = 5023
FLAME_N_FACES = 9976
_N_BOUNDARY = 2 * FLAME_N_VERTICES - 2 - FLAME_N_FACES   # 68
#: Fraction of the per-sequence head motion left after FLAME's rigid fit.
RESIDUAL_MOTION = 0.1


@functools.lru_cache(maxsize=1)
def flame_topology() -> tuple[np.ndarray, np.ndarray]:
    """The fixed FLAME-like template.

    Returns
    -------
    params : (5023, 2) float64
        Canonical ``(a_mm, h_mm)`` of each template vertex.
    faces : (9976, 3) int64
        Counter-clockwise (outward) triangles.
    """
    rng = np.random.default_rng(FLAME_N_VERTICES)   # the template never changes
    boundary = domain_boundary(_N_BOUNDARY, scale=0.95)
    n_inner = FLAME_N_VERTICES - _N_BOUNDARY
    spacing = 3.2
    while True:
        a = np.arange(-140.0, 140.0, spacing)
        h = np.arange(-130.0, 110.0, spacing)
        grid = np.stack(np.meshgrid(a, h), axis=-1).reshape(-1, 2)
        grid = grid + rng.uniform(-0.3 * spacing, 0.3 * spacing, grid.shape)
        scaled = grid.copy()
        scaled[:, 0] /= 0.9
        scaled[:, 1] = -10.0 + (grid[:, 1] + 10.0) / 0.9
        inner = grid[in_domain(scaled)]
        if len(inner) >= n_inner:
            break
        spacing *= 0.98
    inner = inner[np.sort(rng.choice(len(inner), n_inner, replace=False))]
    params = np.concatenate([boundary, inner])
    faces = Delaunay(params).simplices.astype(np.int64)
    p = params[faces]
    area = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
            - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    faces[area < 0] = faces[area < 0][:, [0, 2, 1]]
    if faces.shape != (FLAME_N_FACES, 3):
        raise ParameterError(f"synth: FLAME template has {len(faces)} faces, not {FLAME_N_FACES}")
    return params, faces


def residual_pose(head_pose: np.ndarray, fraction: float = RESIDUAL_MOTION) -> np.ndarray:
    """Scale a rigid motion down to what a registration leaves behind."""
    pose = np.eye(4)
    rotvec = Rotation.from_matrix(head_pose[:3, :3]).as_rotvec() * fraction
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = head_pose[:3, 3] * fraction
    return pose


def write_flame_sequence(root: Path, shape, seed: int, subject: str, folder: str,
                         plan: SequencePlan, laterality, with_groundtruth: bool) -> float:
    """Write ``<Subject>/<combo>/<combo>_<NNN>.ply`` for every frame (metres).

    Returns the vertex count per frame (always 5023).
    """
    from .face import landmark_params, neutral_surface
    from .frame import _write_npz
    from .naming import frame_stem
    params, faces = flame_topology()
    seq_dir = Path(root) / subject / folder
    seq_dir.mkdir(parents=True, exist_ok=True)
    gt_dir = Path(root) / "groundtruth" / subject / folder
    if with_groundtruth:
        gt_dir.mkdir(parents=True, exist_ok=True)
        canonical = neutral_surface(shape, params).astype(np.float32)
        lm_params = landmark_params(shape)
    for i, number in enumerate(plan.frames):
        weights = plan.weights_at(i)
        pose = residual_pose(plan.head_pose[i])
        points_mm = posed_surface(shape, params, weights, laterality, pose)
        stem = frame_stem(folder, number)
        write_ply(seq_dir / f"{stem}.ply", points_mm / 1000.0, faces)
        if with_groundtruth:
            codes = np.array(sorted(weights), dtype=np.int16)
            _write_npz(gt_dir / f"{stem}.npz", {
                "canonical_mm": canonical,
                "canonical_param": params.astype(np.float32),
                # no UV maps in this layout: the key exists so readers see one schema
                "landmarks_px": np.full((len(lm_params), 2), np.nan, dtype=np.float32),
                "landmarks_mm": posed_surface(shape, lm_params, weights, laterality,
                                              pose).astype(np.float32),
                "head_pose": pose,
                "au_codes": codes,
                "au_activation": np.array([weights[int(c)] for c in codes], dtype=np.float32),
                "frame": np.int32(number),
            })
    return float(FLAME_N_VERTICES)
