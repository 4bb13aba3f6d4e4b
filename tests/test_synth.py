"""The synthetic corpus generator: layout, realism checks, determinism, design."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.facs import parse_facs
from d3dfacs.synth import (LANDMARK_NAMES, PRESETS, TABLE2_COMBOS, canonical_coordinates,
                           generate_corpus, load_groundtruth, make_subject)

LM = {name: i for i, name in enumerate(LANDMARK_NAMES)}


def _read_obj(path):
    """Minimal independent OBJ parse: v, vt and the two face index arrays (0-based)."""
    v, vt, f = [], [], []
    for line in Path(path).read_text().splitlines():
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("vt "):
            vt.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("f "):
            f.append([int(i) for corner in line.split()[1:] for i in corner.split("/")])
    f = np.asarray(f) - 1
    return np.asarray(v), np.asarray(vt), f[:, 0::2], f[:, 1::2]


def _read_bmp(path):
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB"))


def _frames(corpus, subject, folder):
    return sorted((corpus / subject / folder).glob("*.obj"))


def _gt(corpus, obj_path):
    rel = obj_path.relative_to(corpus).with_suffix(".npz")
    return load_groundtruth(corpus / "groundtruth" / rel)


def _unpose(points, pose):
    return (np.asarray(points, float) - pose[:3, 3]) @ pose[:3, :3]


def _peak_path(corpus, subject, folder):
    coding = pd.read_csv(corpus / "facs_coding.csv", dtype={"sequence": str})
    row = coding[(coding.subject == subject) & (coding.sequence == folder)].iloc[0]
    return corpus / subject / folder / f"{folder}_{int(row.peak_frame):03d}.obj"


def _landmark_motion(corpus, subject, folder):
    """Landmarks (head frame, mm) at the first (neutral) frame and at the peak."""
    first = _gt(corpus, _frames(corpus, subject, folder)[0])
    peak = _gt(corpus, _peak_path(corpus, subject, folder))
    return (_unpose(first["landmarks_mm"], first["head_pose"]),
            _unpose(peak["landmarks_mm"], peak["head_pose"]))


# -- layout and formats ------------------------------------------------------

def test_layout_tables_and_frame_numbers(tiny_corpus):
    coding = pd.read_csv(tiny_corpus / "facs_coding.csv", dtype={"sequence": str})
    assert list(coding.columns) == ["subject", "sequence", "peak_frame", "codes"]
    expected = {(s, f) for s, f, _ in PRESETS["tiny"].sequences}
    assert set(zip(coding.subject, coding.sequence)) == expected
    assert "16+10+25" in set(coding.sequence)            # unsorted, as D3DFACS writes them
    assert any(c.laterality for text in coding.codes for c in parse_facs(text))
    starts = []
    for row in coding.itertuples():
        objs = _frames(tiny_corpus, row.subject, row.sequence)
        numbers = [int(p.stem.rsplit("_", 1)[1]) for p in objs]
        assert len(objs) == 10
        assert all(len(p.stem.rsplit("_", 1)[1]) == 3 for p in objs)
        assert numbers == list(range(numbers[0], numbers[0] + 10))
        assert numbers[0] <= row.peak_frame <= numbers[-1]
        assert all(p.with_suffix(".bmp").exists() for p in objs)
        combo = parse_facs(row.codes)
        assert sorted(int(n) for n in row.sequence.split("+")) == list(combo.numbers)
        starts.append(numbers[0])
    assert any(s > 0 for s in starts)
    subjects = pd.read_csv(tiny_corpus / "subjects.csv")
    assert list(subjects.columns) == ["subject", "facs_expert", "sex", "age"]
    assert set(subjects.subject) == {"Joe", "Eva"}


def test_obj_loads_in_trimesh_with_cylindrical_uvs(tiny_corpus):
    trimesh = pytest.importorskip("trimesh")
    for obj in _frames(tiny_corpus, "Joe", "12")[::4]:
        mesh = trimesh.load(obj, process=False)
        uv = mesh.visual.uv
        assert uv.shape == (len(mesh.vertices), 2)
        assert 0.0 < uv.min() and uv.max() < 1.0
        v, vt, faces_v, faces_vt = _read_obj(obj)
        assert 1500 < len(v) < 2500                      # ~2K vertices
        assert len(vt) > len(v)                          # seam vertices have 2 vt entries
        assert (faces_v != faces_vt).any()
        assert faces_v.max() == len(v) - 1 and faces_vt.max() == len(vt) - 1
        # human scale: ~150+ mm wide, ~200 mm tall
        extent = v.max(axis=0) - v.min(axis=0)
        assert 140 < extent[0] < 200 and 190 < extent[1] < 250
        # the seam: shared v used with two different vt indices
        pairs = np.unique(np.stack([faces_v.ravel(), faces_vt.ravel()], 1), axis=0)
        assert (np.bincount(pairs[:, 0]) == 2).sum() > 20


def test_texture_maps_are_rgb_and_black_outside_the_face(tiny_corpus):
    bmp = _read_bmp(_frames(tiny_corpus, "Eva", "1")[0].with_suffix(".bmp"))
    assert bmp.shape == (128, 160, 3)
    assert (bmp[:3, :3] == 0).all() and (bmp[-3:, -3:] == 0).all()
    centre = bmp[40:90, 50:110].reshape(-1, 3).astype(float)
    assert (centre.sum(axis=1) > 60).mean() > 0.95     # the face covers the middle
    assert centre.std(axis=0).min() > 5                # and is textured


@pytest.mark.slow
def test_every_frame_is_its_own_scan(tiny_corpus):
    previous = None
    for obj in _frames(tiny_corpus, "Joe", "26+25"):
        v, vt, faces_v, _ = _read_obj(obj)
        if previous is not None:
            same_count = len(v) == len(previous[0])
            same_faces = faces_v.shape == previous[1].shape and (faces_v == previous[1]).all()
            assert not (same_count and same_faces)
            assert not (same_count and np.allclose(v, previous[0]))
        previous = (v, faces_v)


def test_annotations_are_three_noisy_frames(tiny_corpus):
    folder = tiny_corpus / "annotations" / "Eva" / "20"
    pts = sorted(folder.glob("*.pts"))
    objs = _frames(tiny_corpus, "Eva", "20")
    assert [p.stem for p in pts] == [objs[0].stem, objs[5].stem, objs[-1].stem]
    lines = pts[0].read_text().splitlines()
    assert lines[:3] == ["version: 1", "n_points: 47", "{"] and lines[-1] == "}"
    annotated = np.loadtxt(lines[3:-1]) - 1  # IBUG 1-based file, 0-based truth
    truth = _gt(tiny_corpus, objs[0])["landmarks_px"]
    error = np.linalg.norm(annotated - truth, axis=1)
    # ~1 px at 1280 columns, scaled to 160 columns
    assert 0.02 < error.mean() < 0.5


# -- the AUs move the right features -------------------------------------------

def test_au12_raises_lip_corners_and_au20_stretches_them(tiny_corpus):
    neutral, peak = _landmark_motion(tiny_corpus, "Joe", "12")
    for name in ("mouth_corner_left", "mouth_corner_right"):
        assert peak[LM[name], 1] - neutral[LM[name], 1] > 3.0
    neutral, peak = _landmark_motion(tiny_corpus, "Eva", "20")
    width = lambda p: p[LM["mouth_corner_left"], 0] - p[LM["mouth_corner_right"], 0]  # noqa: E731
    assert width(peak) - width(neutral) > 5.0
    assert abs(peak[LM["mouth_corner_left"], 1] - neutral[LM["mouth_corner_left"], 1]) < 2.0


def test_au26_drops_the_chin(tiny_corpus):
    obj = _peak_path(tiny_corpus, "Joe", "26+25")
    v, _, _, _ = _read_obj(obj)
    gt = _gt(tiny_corpus, obj)
    shape = make_subject("Joe", 0)
    head = _unpose(v, gt["head_pose"])
    param = gt["canonical_param"]
    chin = (np.abs(param[:, 0]) < 8) & (np.abs(param[:, 1] - shape.chin_h) < 6)
    forehead = param[:, 1] > 70
    assert chin.sum() > 3
    drop = head[chin] - gt["canonical_mm"][chin]
    assert drop[:, 1].mean() < -6.0                      # ~10 mm at 26D
    still = np.linalg.norm(head[forehead] - gt["canonical_mm"][forehead], axis=1)
    assert still.mean() < 0.5                             # the skull does not move


def test_au1_raises_inner_brows_and_au4_lowers_and_draws_them_together(tiny_corpus):
    neutral, peak = _landmark_motion(tiny_corpus, "Eva", "1")
    for side in ("left", "right"):
        inner = peak[LM[f"{side}_brow_inner"], 1] - neutral[LM[f"{side}_brow_inner"], 1]
        outer = peak[LM[f"{side}_brow_outer"], 1] - neutral[LM[f"{side}_brow_outer"], 1]
        assert inner > 2.5 and inner > outer + 1.0
    neutral, peak = _landmark_motion(tiny_corpus, "Joe", "4")
    gap = lambda p: p[LM["left_brow_inner"], 0] - p[LM["right_brow_inner"], 0]  # noqa: E731
    assert gap(neutral) - gap(peak) > 2.0
    for side in ("left", "right"):
        assert peak[LM[f"{side}_brow_inner"], 1] - neutral[LM[f"{side}_brow_inner"], 1] < -1.0


def test_uv_landmarks_sit_on_their_texture_features(tiny_corpus_factory):
    corpus = tiny_corpus_factory(subjects=["Joe"], sequences=["12D"], n_frames=3,
                                 resolution=(256, 320))
    obj = _frames(corpus, "Joe", "12")[0]
    image = _read_bmp(obj.with_suffix(".bmp")).astype(float)
    lm = _gt(corpus, obj)["landmarks_px"]

    def sample(names):
        idx = [LM[n] for n in names]
        xy = np.round(lm[idx]).astype(int)
        return image[xy[:, 1], xy[:, 0]]

    lips = sample(["upper_lip_centre", "upper_lip_left_peak", "upper_lip_right_peak",
                   "lower_lip_centre", "lower_lip_left", "lower_lip_right",
                   "inner_upper_lip_centre", "inner_lower_lip_centre"])
    shape = make_subject("Joe", 0)
    # skin on the cheeks, between the nose and the mouth corner's vertical
    cheek_px = lm[LM["right_ala"]] + np.array([-25.0, 10.0])
    cheek = image[int(cheek_px[1]) - 2:int(cheek_px[1]) + 3, int(cheek_px[0]) - 2:int(cheek_px[0]) + 3]
    redness = lambda rgb: rgb[..., 0] / np.maximum(rgb[..., 1], 1)  # noqa: E731
    assert redness(lips).min() > redness(cheek.reshape(-1, 3)).mean() + 0.25
    nostrils = sample(["left_nostril", "right_nostril"]).sum(axis=1)
    assert (nostrils < 0.6 * cheek.reshape(-1, 3).sum(axis=1).mean()).all()
    assert shape.mouth_half_width > 0


def test_skin_moves_in_uv_space_but_canonical_coordinates_track_it(tiny_corpus):
    first = _frames(tiny_corpus, "Joe", "26+25")[0]
    peak = _peak_path(tiny_corpus, "Joe", "26+25")
    gt0, gt1 = _gt(tiny_corpus, first), _gt(tiny_corpus, peak)
    moved = np.linalg.norm(gt1["landmarks_px"] - gt0["landmarks_px"], axis=1)
    assert moved[LM["lower_lip_centre"]] > 4.0           # px at 160 columns (~30 at 1280)
    # the same skin point, found through the canonical parameters of two different scans
    v0, vt0, fv0, fvt0 = _read_obj(first)
    v1, vt1, fv1, fvt1 = _read_obj(peak)
    from scipy.interpolate import LinearNDInterpolator
    uv0 = np.zeros((len(v0), 2))
    uv0[fv0.ravel()] = vt0[fvt0.ravel()]
    uv1 = np.zeros((len(v1), 2))
    uv1[fv1.ravel()] = vt1[fvt1.ravel()]
    shape = make_subject("Joe", 0)
    p0, p1 = canonical_coordinates(tiny_corpus / "groundtruth" / first.relative_to(
        tiny_corpus).with_suffix(".npz"))[1], gt1["canonical_param"]
    lip = (np.abs(p1[:, 0]) < 10) & (p1[:, 1] < shape.mouth_h - 3) & (p1[:, 1] > shape.mouth_h - 9)
    # where the neutral scan had these skin points (interpolated through its own mesh)
    before = LinearNDInterpolator(p0, uv0)(p1[lip])
    assert lip.sum() >= 3 and np.isfinite(before).all()
    shift_px = np.abs(uv1[lip] - before) * np.array([160, 128])
    assert shift_px[:, 1].mean() > 4.0
    # at the neutral first frame every vertex is its canonical point (up to pose and noise)
    head0 = _unpose(v0, gt0["head_pose"])
    err = np.linalg.norm(head0 - gt0["canonical_mm"], axis=1)
    assert err.mean() < 0.3 and err.max() < 1.0


def test_non_additive_pairs_differ_from_the_sum():
    from d3dfacs.synth import displacement, landmark_params
    shape = make_subject("Eva", 0)
    points = landmark_params(shape)
    for pair in ((1, 4), (12, 15), (25, 26), (10, 17)):
        both = displacement(shape, points, {pair[0]: 1.0, pair[1]: 1.0})
        summed = (displacement(shape, points, {pair[0]: 1.0})
                  + displacement(shape, points, {pair[1]: 1.0}))
        assert np.linalg.norm(both - summed, axis=1).max() > 1.0, pair


# -- determinism, FLAME, CLI, errors ----------------------------------------------

def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_generation_is_byte_identical(tmp_path):
    options = dict(preset="tiny", seed=3, subjects=["Eva"], sequences=["16+10+25", "1"],
                   n_frames=3, progress=False)
    generate_corpus(tmp_path / "a", **options)
    generate_corpus(tmp_path / "b", **options, workers=2)   # processes write the same bytes
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert len(a) > 15 and a == b
    generate_corpus(tmp_path / "c", **{**options, "seed": 4})
    c = _digest(tmp_path / "c")
    objs = lambda d: sorted(v for k, v in d.items() if k.endswith(".obj"))  # noqa: E731
    assert not set(objs(a)) & set(objs(c))              # another seed, other scans


def test_flame_ply_release_layout(tmp_path):
    generate_corpus(tmp_path, preset="tiny", subjects=["Joe"], sequences=["12", "26+25"],
                    n_frames=3, progress=False, format="flame-ply")
    plys = sorted(tmp_path.glob("Joe/*/*.ply"))
    assert len(plys) == 6 and not list(tmp_path.glob("Joe/*/*.bmp"))
    faces_seen, first_vertices = None, None
    for path in plys:
        data = path.read_bytes()
        end = data.index(b"end_header\n") + len(b"end_header\n")
        header = data[:end].decode()
        assert "binary_little_endian" in header
        assert "element vertex 5023" in header and "element face 9976" in header
        vertices = np.frombuffer(data, "<f4", 5023 * 3, end).reshape(-1, 3)
        faces = np.frombuffer(data, np.dtype([("n", "u1"), ("i", "<i4", 3)]), 9976,
                              end + vertices.nbytes)
        assert (faces["n"] == 3).all()
        assert 0.12 < np.ptp(vertices[:, 0]) < 0.25        # metres: ~15-20 cm wide
        if faces_seen is None:
            faces_seen, first_vertices = faces["i"].copy(), vertices.copy()
        assert (faces["i"] == faces_seen).all()
    # in correspondence: the same vertex stays near the same place (residual motion)
    assert np.median(np.linalg.norm(vertices - first_vertices, axis=1)) < 0.005


def test_cli_synth_writes_and_summarises(tmp_path, capsys):
    from d3dfacs.cli import main
    code = main(["synth", str(tmp_path), "--preset", "tiny", "--n-subjects", "1",
                 "--max-sequences", "1", "--frames", "3", "--vertices", "800",
                 "--resolution", "64x80", "--quiet", "--no-groundtruth"])
    assert code == 0
    out = capsys.readouterr().out
    assert "vertices/frame" in out and "MB on disk" in out
    assert not (tmp_path / "groundtruth").exists()
    bmps = list(tmp_path.glob("Joe/*/*.bmp"))
    assert len(bmps) == 3 and _read_bmp(bmps[0]).shape == (64, 80, 3)


@pytest.mark.parametrize("kwargs, message", [
    (dict(preset="huge"), "unknown preset"),
    (dict(sequences=["12+45"]), "no displacement field"),
    (dict(sequences=["12+x"]), "not a FACS code"),
    (dict(resolution=(4, 4)), "resolution"),
    (dict(format="vrml"), "format"),
])
def test_bad_parameters_raise_parameter_error(tmp_path, kwargs, message):
    with pytest.raises(ParameterError, match=message):
        generate_corpus(tmp_path, **{"progress": False, "n_frames": 3, **kwargs})


# -- the paper design -----------------------------------------------------------

def _table1():
    """The paper's Table 1 (AU totals), as the repository carries it (catalog/)."""
    local = Path(__file__).resolve().parents[1] / "catalog" / "table1_au_frequencies.csv"
    return pd.read_csv(local).set_index("au")["total"]


def test_paper_design_reproduces_table1():
    from d3dfacs.synth import paper_design
    design = paper_design(0)
    assert len(design) == 519
    per_subject = design.groupby("subject").size()
    experts = {"Gwenda", "Helen", "Kornelia", "Michaela"}
    assert len(per_subject) == 10
    for subject, n in per_subject.items():
        assert (80 <= n <= 97) if subject in experts else (19 <= n <= 38), (subject, n)
    counts: dict[int, int] = {}
    for folder in design.sequence:
        numbers = [int(x) for x in folder.split("+")]
        assert len(set(numbers)) == len(numbers)
        for n in numbers:
            counts[n] = counts.get(n, 0) + 1
    table1 = _table1()
    assert counts == {int(k): int(v) for k, v in table1.items()}
    assert sum(counts.values()) == 1184
    as_sets = design.assign(key=design.sequence.map(lambda f: tuple(sorted(f.split("+")))))
    assert not as_sets.duplicated(["subject", "key"]).any()
    assert set(TABLE2_COMBOS) <= set(design.sequence)
    unsorted = [f for f in design.sequence if f.split("+") != sorted(f.split("+"), key=int)]
    assert len(unsorted) >= 5
    for folder, codes in zip(design.sequence, design.codes):
        assert sorted(int(x) for x in folder.split("+")) == list(parse_facs(codes).numbers)


@pytest.mark.slow
def test_every_table1_code_animates_without_folding_the_uv_map():
    from d3dfacs.synth import INTERACTIONS, SUPPORTED_CODES
    from d3dfacs.synth.face import in_domain
    from d3dfacs.synth.scan import cylinder_uv, posed_surface
    assert set(SUPPORTED_CODES) == {int(c) for c in _table1().index}
    shape = make_subject("Joe", 0)
    a, h = np.meshgrid(np.arange(-128, 128, 1.0), np.arange(-120, 100, 1.0))
    grid = np.stack([a, h], -1)
    inside = in_domain(grid[:-1, :-1])
    neutral = posed_surface(shape, grid.reshape(-1, 2), {}, {}, np.eye(4))
    cases = [{c: 1.0} for c in SUPPORTED_CODES] + [{i: 1.0, j: 1.0} for i, j in INTERACTIONS]
    for weights in cases:
        points = posed_surface(shape, grid.reshape(-1, 2), weights, {}, np.eye(4))
        uv = cylinder_uv(shape, points).reshape(grid.shape)
        du, dv = uv[:-1, 1:] - uv[:-1, :-1], uv[1:, :-1] - uv[:-1, :-1]
        jacobian = du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0]
        assert (jacobian[inside] > 0).all(), weights
        moved = np.linalg.norm(points - neutral, axis=1).max()
        if weights.keys() - {61, 62}:                  # 61/62 move only the irises
            assert 1.0 < moved < 25.0, (weights, moved)


# -- difficulty: the physical mechanisms of real captures ----------------------

def _paper():
    from d3dfacs.synth.difficulty import DIFFICULTIES
    return DIFFICULTIES["paper"]


@pytest.mark.parametrize("level", ["paper", "hard"])
def test_cli_synth_difficulty_is_recorded_in_the_manifest(tmp_path, level):
    import json
    from d3dfacs.cli import main
    code = main(["synth", str(tmp_path), "--preset", "small", "--n-subjects", "1",
                 "--max-sequences", "1", "--frames", "6", "--vertices", "800",
                 "--resolution", "64x80", "--quiet", "--difficulty", level])
    assert code == 0
    manifest = json.loads((tmp_path / "groundtruth" / "manifest.json").read_text())
    assert manifest["difficulty"] == level and manifest["difficulty_params"]["occlusion"]
    assert len(list(tmp_path.glob("Gwenda/*/*.obj"))) == 6


def test_cli_synth_bad_difficulty_is_one_line_naming_the_choices(tmp_path, capsys):
    from d3dfacs.cli import main
    code = main(["synth", str(tmp_path / "x"), "--difficulty", "medium", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1
    assert "medium" in err and all(c in err for c in ("easy", "paper", "hard"))
    assert not (tmp_path / "x").exists()


def test_easy_is_the_default_and_writes_the_same_files(tmp_path):
    a = generate_corpus(tmp_path / "a", sequences=["12"], subjects=1, n_frames=3,
                        n_vertices=600, resolution=(48, 60), progress=False)
    b = generate_corpus(tmp_path / "b", sequences=["12"], subjects=1, n_frames=3,
                        n_vertices=600, resolution=(48, 60), progress=False, difficulty="easy")
    for path in sorted(a.root.rglob("*.obj")) + sorted(a.root.rglob("*.bmp")):
        assert path.read_bytes() == (b.root / path.relative_to(a.root)).read_bytes()


def test_paper_timing_gives_each_au_its_own_course_and_annotates_neutral_and_peak():
    from d3dfacs.synth.sequence import plan_performance
    rng = np.random.default_rng(3)
    plan = plan_performance(rng, (1, 2, 12), [0.6, 0.6, 0.8], 60, _paper())
    w = plan.weights
    assert np.allclose(w[0], 0.0, atol=1e-9)                 # the extract starts at neutral
    assert plan.peak_index == int(np.argmax(w.sum(axis=1)))
    active = w.min(axis=1) > 0.05
    ratio = w[active, 0] / w[active, 2]
    assert np.ptp(ratio) > 0.05                               # not one shared profile
    annotated = plan.annotated_frames()
    assert len(annotated) == 3 and annotated[0] == 0 and plan.peak_index in annotated
    assert plan.peak_index >= 0.7 * (len(w) - 1)               # "from onset to peak"


def test_paper_amplitudes_match_the_published_excursions():
    from d3dfacs.synth.actions import deform
    from d3dfacs.synth.difficulty import AMPLITUDE_MM
    shape = make_subject("Eva", 0)
    rng = np.random.default_rng(0)
    points = np.stack([rng.uniform(-120, 120, 40000), rng.uniform(-110, 90, 40000)], axis=1)
    for code in (12, 27):
        moved, _ = deform(shape, points, {code: 1.0}, difficulty=_paper())
        peak = np.linalg.norm(moved, axis=1).max()
        assert 0.95 * AMPLITUDE_MM[code] < peak <= AMPLITUDE_MM[code] * 1.001


def _render(weights, difficulty, **kwargs):
    from d3dfacs.synth import render_frame
    shape = make_subject("Joe", 0)
    frame = render_frame(shape, weights, n_vertices=20000, resolution=(128, 160),
                         rng=np.random.default_rng(1), n_holes=0, difficulty=difficulty,
                         **kwargs)
    return shape, frame


@pytest.mark.slow
def test_closed_lid_hides_the_eyeball_and_open_lips_leave_a_hole():
    for weights, region in (({43: 1.0}, "eye"), ({25: 1.0, 26: 1.0}, "mouth"),
                            ({28: 1.0}, "lip")):
        counts = {}
        for name, level in (("easy", None), ("paper", _paper())):
            shape, frame = _render(weights, level)
            a, h = frame.scan.params[:, 0], frame.scan.params[:, 1]
            if region == "eye":    # upper half of the open eye's aperture, central part
                da = (np.abs(a) - shape.eye_a) / shape.eye_half_width
                inside = (np.abs(da) < 0.6) & (h > shape.eye_h + 0.5) & (
                    h < shape.eye_h + 0.7 * shape.eye_upper * (1 - da ** 2))
                counts[name] = int(inside.sum())
            elif region == "lip":  # the inner half of the red lips
                inside = (np.abs(a) < 0.5 * shape.mouth_half_width) & (
                    np.abs(h - shape.mouth_h) > 1.2) & (np.abs(h - shape.mouth_h) < 2.5)
                counts[name] = int(inside.sum())
            else:                  # triangles joining upper and lower lip at the centre
                f = frame.scan.faces_v
                hf = h[f]
                across = (hf.max(axis=1) > shape.mouth_h) & (hf.min(axis=1) < shape.mouth_h)
                centre = np.abs(a[f].mean(axis=1)) < 0.5 * shape.mouth_half_width
                counts[name] = int((across & centre).sum())
        assert counts["easy"] > 5, (region, counts)
        assert counts["paper"] == 0, (region, counts)


def test_blinks_close_the_lid_and_speculars_and_pod_seam_change_the_texture():
    level = _paper()
    shape, open_eye = _render({}, level)
    _, blink = _render({}, level, blink=1.0)
    up = LM["left_eye_upper_inner"]
    lo = LM["left_eye_lower_inner"]
    gap_open = open_eye.landmarks_mm[up, 1] - open_eye.landmarks_mm[lo, 1]
    gap_blink = blink.landmarks_mm[up, 1] - blink.landmarks_mm[lo, 1]
    assert gap_blink < 0.3 * gap_open
    from dataclasses import replace
    _, plain = _render({}, replace(level, specular=0.0, pod_gain=0.0))
    diff = open_eye.texture.astype(int) - plain.texture.astype(int)
    cols = open_eye.texture.shape[1]
    left, right = diff[:, cols // 2 + 3:], diff[:, :cols // 2 - 3]
    # the left pod is redder and bluer-less than the right; speculars only brighten
    assert left[..., 0].mean() - left[..., 2].mean() > right[..., 0].mean() - right[..., 2].mean()
    assert (diff[..., 1] >= -3).all() and diff[..., 1].max() > 5
