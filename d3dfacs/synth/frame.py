"""Synthesise one frame (mesh, texture, landmarks) and write its files."""
from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..io.bmp import write_bmp
from ..io.obj import write_obj
from ..geometry.raster import uv_to_px
from .actions import gaze_offset_mm
from .face import FaceShape, landmark_params
from .scan import Scan, cylinder_uv, posed_surface, scan_frame
from .texture import Albedo, albedo_resolution_mm, make_albedo, render_texture


@dataclass
class Frame:
    """One synthetic frame.

    Attributes
    ----------
    scan : Scan
        The mesh (vertices, UVs, faces, per-vertex canonical truth).
    texture : (rows, cols, 3) uint8
    landmarks_mm : (47, 3) float64, this frame's 3D landmark positions
    landmarks_px : (47, 2) float64, the same in this frame's UV pixels
    head_pose : (4, 4) float64
    weights : dict code -> activation
    """

    scan: Scan
    texture: np.ndarray
    landmarks_mm: np.ndarray
    landmarks_px: np.ndarray
    head_pose: np.ndarray
    weights: dict


def render_frame(shape: FaceShape, weights: Mapping[int, float], *,
                 laterality: Mapping[int, str] | None = None,
                 head_pose: np.ndarray | None = None, n_vertices: int = 30000,
                 resolution: tuple[int, int] = (1024, 1280),
                 light_dir=(0.2, 0.4, 1.0), gain: float = 1.0,
                 rng: np.random.Generator | None = None, albedo: Albedo | None = None,
                 seed: int = 0, difficulty=None, blink: float = 0.0,
                 n_holes: int | None = None) -> Frame:
    """Synthesise one frame without writing it.

    Parameters
    ----------
    shape : FaceShape
        From :func:`d3dfacs.synth.face.make_subject`.
    weights : mapping code -> float
        AU activations (0..1).
    laterality : mapping code -> str, optional
    head_pose : (4, 4) array, optional
        Identity if not given.
    n_vertices : int
        Approximate vertex count.
    resolution : (rows, cols)
        UV map size.
    light_dir : (3,) array
        Light direction (normalised here).
    gain : float
        Exposure.
    rng : numpy Generator, optional
        The frame's random generator (sampling, noise); seeded from ``seed``
        if not given.
    albedo : Albedo, optional
        Defaults to the subject's albedo at a resolution suited to the map.
    seed : int
        Corpus seed, for the default albedo and generator.
    difficulty : Difficulty, optional
        The corpus difficulty (:mod:`d3dfacs.synth.difficulty`); ``None`` is
        ``easy``.
    blink : float
        Spontaneous-blink lid closure at this frame (0..1).
    n_holes : int, optional
        Scan holes (1-4 drawn if not given; 0 for none).

    Returns
    -------
    Frame
    """
    weights = dict(weights)
    laterality = dict(laterality or {})
    pose = np.eye(4) if head_pose is None else np.asarray(head_pose, dtype=np.float64)
    rng = rng if rng is not None else np.random.default_rng(seed)
    if albedo is None:
        albedo = make_albedo(shape, albedo_resolution_mm(resolution), seed)
    scan = scan_frame(shape, weights, laterality, pose, n_vertices, rng, n_holes=n_holes,
                      difficulty=difficulty, blink=blink)
    light = np.asarray(light_dir, dtype=np.float64)
    light = light / np.linalg.norm(light)
    look = {} if difficulty is None else dict(specular=difficulty.specular,
                                              pod_gain=difficulty.pod_gain,
                                              left_pod=scan.left_pod)
    texture = render_texture(shape, albedo, scan.uvs, scan.faces_vt, scan.faces_v, scan.params,
                             scan.normals, resolution, weights=weights, light_dir=light,
                             gain=gain, gaze_mm=gaze_offset_mm(weights), rng=rng, **look)
    lm_mm = posed_surface(shape, landmark_params(shape), weights, laterality, pose,
                          difficulty=difficulty, blink=blink)
    lm_px = uv_to_px(cylinder_uv(shape, lm_mm), resolution)
    return Frame(scan, texture, lm_mm, lm_px, pose, weights)


def _write_npz(path, arrays: Mapping[str, np.ndarray]) -> None:
    """An ``.npz`` archive with fixed timestamps, so reruns are byte-identical."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, value in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue())


def write_frame_files(frame: Frame, obj_path, bmp_path=None, groundtruth_path=None, *,
                      frame_number: int = 0, header: str = "", extra=None) -> None:
    """Write a frame's OBJ, BMP and ground-truth ``.npz``.

    Parameters
    ----------
    frame : Frame
    obj_path : path-like
    bmp_path, groundtruth_path : path-like, optional
        Skipped when ``None``.
    frame_number : int
        Capture frame number, stored in the ground truth.
    header : str
        Comment lines at the top of the OBJ.
    extra : mapping name -> array, optional
        More ground-truth arrays for the ``.npz`` (e.g. ``anatomical_mm``).
    """
    scan = frame.scan
    write_obj(obj_path, scan.vertices_mm, scan.uvs, scan.faces_v, scan.faces_vt, header=header)
    if bmp_path is not None:
        write_bmp(bmp_path, frame.texture)
    if groundtruth_path is not None:
        codes = np.array(sorted(frame.weights), dtype=np.int16)
        _write_npz(groundtruth_path, {
            "canonical_mm": scan.canonical_mm.astype(np.float32),
            "canonical_param": scan.params.astype(np.float32),
            "landmarks_px": frame.landmarks_px.astype(np.float32),
            "landmarks_mm": frame.landmarks_mm.astype(np.float32),
            "head_pose": frame.head_pose.astype(np.float64),
            "au_codes": codes,
            "au_activation": np.array([frame.weights[int(c)] for c in codes], dtype=np.float32),
            "frame": np.int32(frame_number), **(extra or {}),
        })


def load_groundtruth(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ground-truth ``.npz`` into a dict of arrays.

    ``au_activation`` comes back as a dict ``{code: weight}`` under the key
    ``"au"`` as well as the raw ``au_codes`` / ``au_activation`` arrays.
    """
    with np.load(path, allow_pickle=False) as data:
        out = {k: data[k] for k in data.files}
    out["au"] = {int(c): float(w) for c, w in zip(out["au_codes"], out["au_activation"])}
    return out


def canonical_coordinates(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The dense correspondence of one frame, from its ground-truth file.

    Parameters
    ----------
    path : path-like
        ``OUT/groundtruth/<Subject>/<combo>/<combo>_<NNN>.npz``.

    Returns
    -------
    canonical_mm : (n_vertices, 3) float32
        Where each OBJ vertex lies on the subject's neutral, unposed face.
    canonical_param : (n_vertices, 2) float32
        The same point as canonical parameters ``(a_mm, h_mm)``.
    """
    with np.load(path, allow_pickle=False) as data:
        return data["canonical_mm"], data["canonical_param"]
