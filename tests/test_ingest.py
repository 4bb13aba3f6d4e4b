"""Ingest: exact round trips, idempotence, new versions, patterns, FLAME PLY, queries,
the CLI, and the paper's Table 1 from an ingested paper-preset catalogue."""
import csv
import io
import shutil
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from d3dfacs.cli import main
from d3dfacs.facs import parse_facs
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.io.bmp import read_bmp
from d3dfacs.io.landmarks import read_pts
from d3dfacs.io.obj import read_obj
from d3dfacs.io.ply import read_ply
from d3dfacs.store import Store


def coding_sheet(raw: Path) -> dict:
    """``{sequence_id: (codes, peak)}`` read with the csv module, independently of ingest."""
    with open(raw / "facs_coding.csv", newline="") as f:
        return {f"{r['subject']}/{r['sequence']}": (r["codes"], int(r["peak_frame"]))
                for r in csv.DictReader(f)}


def assert_round_trip(raw: Path, store: Store, with_groundtruth: bool = False) -> int:
    """Every vertex, uv, face index, pixel, landmark and code equals the raw files'."""
    sequences = store.table("sequences").set_index("sequence_id")
    frames = store.table("frames")
    sheet = coding_sheet(raw)
    assert sorted(sequences.index) == sorted(sheet)
    checked = 0
    for sequence_id, rows in frames.groupby("sequence_id"):
        prefix = sequences.at[sequence_id, "array_prefix"]
        arrays = {name: store.open_array(f"{prefix}/{name}")[:] for name in (
            "vertices_mm", "uvs", "faces_v", "faces_vt", "vertex_offsets", "uv_offsets",
            "face_offsets", "texture", "frames")}
        rows = rows.sort_values("frame_index")
        assert arrays["frames"].tolist() == rows["frame"].tolist()
        assert arrays["texture"].shape[0] == len(rows)
        for row in rows.itertuples():
            mesh = read_obj(raw / row.obj_path)
            i = row.frame_index
            v0, v1 = arrays["vertex_offsets"][i:i + 2]
            t0, t1 = arrays["uv_offsets"][i:i + 2]
            f0, f1 = arrays["face_offsets"][i:i + 2]
            assert np.array_equal(arrays["vertices_mm"][v0:v1], mesh.vertices.astype(np.float32))
            assert np.array_equal(arrays["uvs"][t0:t1], mesh.uvs.astype(np.float32))
            assert np.array_equal(arrays["faces_v"][f0:f1], mesh.faces_v)
            assert np.array_equal(arrays["faces_vt"][f0:f1], mesh.faces_vt)
            assert np.array_equal(arrays["texture"][i], read_bmp(raw / row.bmp_path))
            assert (row.n_vertices, row.n_uvs, row.n_faces) == (
                len(mesh.vertices), len(mesh.uvs), len(mesh.faces_v))
            checked += 1
        codes, peak = sheet[sequence_id]
        assert sequences.at[sequence_id, "combo"] == parse_facs(codes).canonical
        assert sequences.at[sequence_id, "peak_frame"] == peak
        assert rows.loc[rows["is_peak"], "frame"].tolist() == [peak]
        annotations = store.table("annotations").query("sequence_id == @sequence_id")
        if len(annotations):
            points = store.open_array(f"{prefix}/annotations/landmarks_px")[:]
            assert store.open_array(f"{prefix}/annotations/frames")[:].tolist() == \
                annotations["frame"].tolist()
            for k, path in enumerate(annotations["path"]):
                assert np.array_equal(points[k], read_pts(raw / path).astype(np.float32))
        if with_groundtruth:
            landmarks = store.open_array(f"{prefix}/groundtruth/landmarks_px")[:]
            canonical = store.open_array(f"{prefix}/groundtruth/canonical_mm")[:]
            pose = store.open_array(f"{prefix}/groundtruth/head_pose")[:]
            for row in rows.itertuples():
                gt = np.load(raw / "groundtruth" / Path(row.obj_path).with_suffix(".npz"))
                i = row.frame_index
                v0, v1 = arrays["vertex_offsets"][i:i + 2]
                assert np.array_equal(landmarks[i], gt["landmarks_px"].astype(np.float32))
                assert np.array_equal(canonical[v0:v1], gt["canonical_mm"].astype(np.float32))
                assert np.array_equal(pose[i], gt["head_pose"])
    codes = store.table("au_codes")
    for sequence_id, (text, _) in sheet.items():
        expected = sorted((c.code, c.intensity, c.laterality) for c in parse_facs(text))
        got = sorted(map(tuple, codes.loc[codes["sequence_id"] == sequence_id,
                                          ["code", "intensity", "laterality"]].values.tolist()))
        assert got == expected
    return checked


@pytest.mark.slow
def test_tiny_corpus_round_trips_exactly(tiny_corpus, tmp_path):
    report = ingest(tiny_corpus, tmp_path / "store", with_groundtruth=True, workers=2,
                    progress=False)
    assert len(report.ingested) == 6 and not report.quarantined and report.errors.empty
    store = Store.open(tmp_path / "store")
    assert assert_round_trip(tiny_corpus, store, with_groundtruth=True) == 60 == report.frames
    texture = store.open_array(store.table("sequences")["array_prefix"][0] + "/texture")
    assert texture.metadata.dimension_names == ("frame", "v", "u", "rgb")
    assert texture.shape[1:] == (128, 160, 3)
    vertices = store.open_array(store.table("sequences")["array_prefix"][0] + "/vertices_mm")
    assert vertices.attrs["units"] == "mm"
    subjects = store.table("subjects").set_index("subject")
    assert subjects.loc["Joe", ["n_sequences", "n_frames"]].tolist() == [3, 30]
    assert subjects.at["Eva", "sex"] == "F" and subjects.at["Eva", "facs_expert"] == False  # noqa: E712


@pytest.mark.slow
def test_reduced_small_corpus_round_trips_exactly(tiny_corpus_factory, tmp_path):
    raw = tiny_corpus_factory(preset="small", subjects=1, sequences=2, n_frames=4)
    report = ingest(raw, tmp_path / "store", workers=1, progress=False)
    assert len(report.ingested) == 2 and report.frames == 8
    assert assert_round_trip(raw, Store.open(tmp_path / "store")) == 8


@pytest.fixture(scope="module")
def tiny_store(tiny_corpus, tmp_path_factory):
    url = tmp_path_factory.mktemp("tiny_store") / "store"
    ingest(tiny_corpus, url, workers=1, progress=False)
    return Store.open(url)


@pytest.mark.slow
def test_rerun_skips_unchanged_and_commits_nothing(tiny_corpus, tmp_path):
    ingest(tiny_corpus, tmp_path / "store", workers=1, progress=False)
    version = Store.open(tmp_path / "store").catalog_version
    again = ingest(tiny_corpus, tmp_path / "store", workers=1, progress=False)
    assert again.ingested == [] and len(again.unchanged) == 6 and again.frames == 0
    assert Store.open(tmp_path / "store").catalog_version == version


@pytest.mark.slow
def test_changed_sequence_gets_a_new_raw_version(tiny_corpus, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(tiny_corpus, raw)
    ingest(raw, tmp_path / "store", workers=1, progress=False)
    before = Store.open(tmp_path / "store")
    old_prefix = before.table("sequences").set_index("sequence_id").at["Joe/12", "array_prefix"]
    # Edit one frame of Joe/12: move its first vertex by 1 mm.
    obj = sorted((raw / "Joe" / "12").glob("*.obj"))[0]
    lines = obj.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("v "))
    x, y, z = map(float, lines[first].split()[1:])
    lines[first] = f"v {x + 1:.4f} {y:.4f} {z:.4f}"
    obj.write_text("\n".join(lines) + "\n")
    report = ingest(raw, tmp_path / "store", workers=1, progress=False)
    assert report.ingested == ["Joe/12"] and len(report.unchanged) == 5
    after = Store.open(tmp_path / "store")
    sequences = after.table("sequences").set_index("sequence_id")
    new_prefix = sequences.at["Joe/12", "array_prefix"]
    assert new_prefix != old_prefix and new_prefix.startswith("sequences/Joe/12/raw/")
    assert len(after.table("frames").query("sequence_id == 'Joe/12'")) == 10
    vertices = after.open_array(f"{new_prefix}/vertices_mm")[:]
    assert vertices[0, 0] == np.float32(round(x + 1, 4))
    # The old version is still readable until gc: a reader of the old catalogue is safe.
    assert np.array_equal(before.open_array(f"{old_prefix}/vertices_mm")[0, 1:], vertices[0, 1:])
    writer = Store.open(tmp_path / "store", mode="r+")
    assert old_prefix in writer.gc(grace_seconds=0, keep=1)["prefixes"]
    assert_round_trip(raw, after)


def test_file_name_pattern_override(tiny_corpus, tmp_path):
    raw = tmp_path / "raw"
    (raw / "Eva").mkdir(parents=True)
    shutil.copytree(tiny_corpus / "Eva" / "20", raw / "Eva" / "20")
    shutil.copy(tiny_corpus / "facs_coding.csv", raw)
    for path in (raw / "Eva" / "20").iterdir():
        number = int(path.stem.split("_")[1])
        path.rename(path.with_name(f"take1-frame{number}{path.suffix}"))
    default = ingest(raw, tmp_path / "s1", workers=1, progress=False)
    assert default.quarantined == ["Eva/20"]
    reasons = default.errors.query("sequence_id == 'Eva/20'")["reason"].tolist()
    assert len(reasons) == 1 and "no OBJ frames whose names match" in reasons[0]
    report = ingest(raw, tmp_path / "s2", workers=1, progress=False,
                    name_pattern=r"take1-frame(?P<frame>\d+)\.(?P<ext>obj|bmp)")
    assert report.ingested == ["Eva/20"] and report.frames == 10
    frames = Store.open(tmp_path / "s2").table("frames")
    expected = sorted(int(p.stem.split("frame")[1]) for p in (raw / "Eva" / "20").glob("*.obj"))
    assert frames["frame"].tolist() == expected


def test_flame_ply_corpus(tiny_corpus_factory, tmp_path):
    raw = tiny_corpus_factory(format="flame-ply", n_frames=3, with_groundtruth=False)
    report = ingest(raw, tmp_path / "store", format="flame-ply", workers=1, progress=False)
    assert len(report.ingested) == 6 and not report.quarantined
    store = Store.open(tmp_path / "store")
    sequences = store.table("sequences")
    assert set(sequences["format"]) == {"flame-ply"}
    frames = store.table("frames")
    for sequence_id, rows in frames.groupby("sequence_id"):
        prefix = sequences.set_index("sequence_id").at[sequence_id, "array_prefix"]
        vertices = store.open_array(f"{prefix}/registered/flame/vertices_mm")
        faces = store.open_array(f"{prefix}/registered/flame/faces")[:]
        assert vertices.metadata.dimension_names == ("frame", "vertex", "xyz")
        assert vertices.shape == (len(rows), 5023, 3) and faces.shape == (9976, 3)
        for row in rows.itertuples():
            mesh = read_ply(raw / row.obj_path)
            expected = (mesh.vertices * 1000.0).astype(np.float32)
            assert np.array_equal(vertices[row.frame_index], expected)
            assert np.array_equal(faces, mesh.faces)
            assert pd.isna(row.bmp_path) and row.n_vertices == 5023
        # Millimetres: a head is ~150-250 mm across, not 0.15-0.25.
        assert 100 < np.ptp(vertices[0][:, 1]) < 400


def expected_ids(raw: Path, predicate) -> list[str]:
    """Brute force over the coding sheet: the sequences whose parsed codes pass."""
    return sorted(sid for sid, (codes, _) in coding_sheet(raw).items()
                  if predicate(parse_facs(codes)))


def test_queries_on_ingested_tiny_corpus(tiny_store, tiny_corpus):
    def numbers(c):
        return set(c.numbers)
    cases = [
        ({"all_of": "25"}, lambda c: {25} <= numbers(c)),
        ({"all_of": "25+26"}, lambda c: {25, 26} <= numbers(c)),
        ({"any_of": "4+12"}, lambda c: bool({4, 12} & numbers(c))),
        ({"none_of": "25"}, lambda c: 25 not in numbers(c)),
        ({"exactly": "26+25"}, lambda c: numbers(c) == {25, 26}),
        ({"all_of": "25", "min_intensity": "C"},
         lambda c: any(a.code == 25 and a.intensity_level >= 3 for a in c)),
        ({"any_of": "25+26", "min_intensity": "D"},
         lambda c: any(a.code in (25, 26) and a.intensity_level >= 4 for a in c)),
        ({"laterality": "L"}, lambda c: any(a.laterality == "L" for a in c)),
        ({"any_of": "10", "laterality": "R"}, lambda c: False),
    ]
    for filters, predicate in cases:
        assert sorted(tiny_store.sequences(**filters)["sequence_id"]) == \
            expected_ids(tiny_corpus, predicate), filters
    # The tiny preset's literal content, as a cross-check of the brute force.
    assert sorted(tiny_store.sequences(all_of="25")["sequence_id"]) == ["Eva/16+10+25", "Joe/26+25"]
    assert sorted(tiny_store.sequences(laterality="L")["sequence_id"]) == ["Eva/16+10+25"]
    assert len(tiny_store.sequences(subject="Joe")) == 3
    assert len(tiny_store.sequences(expert=False)) == 6 and tiny_store.sequences(expert=True).empty
    assert len(tiny_store.sequences(min_frames=10, max_frames=10)) == 6
    assert tiny_store.sequences(min_frames=11).empty


def test_frame_queries_on_ingested_tiny_corpus(tiny_store, tiny_corpus):
    sheet = coding_sheet(tiny_corpus)
    window = tiny_store.frames(any_of="12+20", peak_window=2)
    for sequence_id, rows in window.groupby("sequence_id"):
        folder = tiny_corpus / sequence_id
        numbers = sorted(int(p.stem.rsplit("_", 1)[1]) for p in folder.glob("*.obj"))
        peak = sheet[sequence_id][1]
        assert rows["frame"].tolist() == [n for n in numbers if abs(n - peak) <= 2]
    assert sorted(window["sequence_id"].unique()) == ["Eva/20", "Joe/12"]
    peaks = tiny_store.frames(peak_window=0)
    assert sorted(zip(peaks["sequence_id"], peaks["frame"])) == sorted(
        (sid, peak) for sid, (_, peak) in sheet.items())
    assert len(tiny_store.frames(subject="Eva")) == 30


def test_sql_on_ingested_tiny_corpus(tiny_store):
    a = tiny_store.sql("SELECT sequence_id FROM sequences WHERE aus @> [25, 26] ORDER BY 1")
    b = tiny_store.sql("SELECT sequence_id FROM sequences WHERE [25, 26] <@ aus ORDER BY 1")
    assert a["sequence_id"].tolist() == b["sequence_id"].tolist() == ["Joe/26+25"]
    counts = tiny_store.sql("SELECT s.subject, count(*) AS n FROM frames f JOIN sequences s "
                            "USING (sequence_id) GROUP BY 1 ORDER BY 1")
    assert counts.values.tolist() == [["Eva", 30], ["Joe", 30]]


def run_cli(*argv) -> tuple[int, str]:
    out = io.StringIO()
    with redirect_stdout(out):
        code = main([str(a) for a in argv])
    return code, out.getvalue()


@pytest.mark.slow
def test_cli_ingest_query_sql_info(tiny_corpus, tmp_path):
    store = tmp_path / "store"
    code, out = run_cli("ingest", tiny_corpus, store, "--workers", "1", "--no-progress")
    assert code == 0 and "6 found, 6 ingested" in out
    code, out = run_cli("query", store, "25", "--format", "csv")
    rows = list(csv.DictReader(io.StringIO(out)))
    assert code == 0 and sorted(r["sequence_id"] for r in rows) == ["Eva/16+10+25", "Joe/26+25"]
    code, out = run_cli("query", store, "12+20", "--any", "--frames", "--peak-window", "1",
                        "--format", "json")
    frames = pd.read_json(io.StringIO(out))
    assert code == 0 and len(frames) == 6 and frames["is_peak"].sum() == 2
    code, out = run_cli("query", store, "25", "--exact")
    assert code == 0 and "(no rows)" in out
    code, out = run_cli("sql", store, "SELECT count(*) AS n FROM frames", "--format", "csv")
    assert out.split() == ["n", "60"]
    code, out = run_cli("info", store, "--png", tmp_path / "au.png")
    assert code == 0 and "sequences          6" in out and (tmp_path / "au.png").stat().st_size > 0
    assert "  25  Lips Part                    2" in out
    # Malformed query input is a clean error, not a traceback.
    assert main(["query", str(store), "1x"]) == 1


@pytest.mark.slow
def test_info_reproduces_table1_on_paper_preset(tmp_path):
    from d3dfacs.synth import generate_corpus
    raw = tmp_path / "paper"
    generate_corpus(raw, preset="paper", seed=0, n_frames=3, n_vertices=300,
                    resolution=(32, 40), progress=False, with_groundtruth=False, workers=2)
    report = ingest(raw, tmp_path / "store", workers=2, progress=False, batch_size=64)
    assert len(report.ingested) == 519 and not report.quarantined
    code, out = run_cli("info", tmp_path / "store", "--table1-csv", tmp_path / "t1.csv")
    assert code == 0
    # The paper's Table 1, as the repository carries it (catalog/).
    reference = pd.read_csv(Path(__file__).resolve().parents[1] / "catalog"
                            / "table1_au_frequencies.csv")
    assert pd.read_csv(tmp_path / "t1.csv").equals(reference)
    printed = [line.split() for line in out.splitlines() if line[:4].strip().isdigit()]
    assert [(int(p[0]), " ".join(p[1:-1]), int(p[-1])) for p in printed] == list(
        reference.itertuples(index=False, name=None))
    assert f"{'':>4s}  {'(all AUs)':24s} {1184:>5d}" in out


@pytest.mark.slow
@pytest.mark.parametrize("batch_size", [3, 6])
def test_batches_that_divide_the_corpus_exactly(tiny_corpus, tmp_path, batch_size):
    # the last batch then commits everything and the final commit is empty
    report = ingest(tiny_corpus, tmp_path / f"store{batch_size}", workers=1, progress=False,
                    batch_size=batch_size)
    store = Store.open(tmp_path / f"store{batch_size}")
    assert len(store.table("sequences")) == 6 and report.catalog_version is not None
    assert len(store.table("frames")) == 60


def _raw_of(source: Path, target: Path, renames: dict, subjects_csv: str) -> Path:
    """A RAW of ``source``'s subjects in ``renames`` (old -> new name), with
    its own ``subjects.csv`` (annotations and ground truth left out)."""
    target.mkdir()
    for old, new in renames.items():
        shutil.copytree(source / old, target / new)
    with open(source / "facs_coding.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["subject"] in renames]
    with open(target / "facs_coding.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows({**r, "subject": renames[r["subject"]]} for r in rows)
    (target / "subjects.csv").write_text(subjects_csv)
    return target


def _experts(url) -> int:
    code, out = run_cli("query", url, "--expert", "--format", "csv")
    assert code == 0
    return len(out.strip().splitlines()) - 1  # minus the header


@pytest.mark.slow
def test_second_ingest_keeps_other_subjects_metadata(tiny_corpus, tmp_path):
    """Issue 26: ingesting a RAW of other subjects set the first RAW's
    subjects' facs_expert, sex and age to null (``query --expert``: 6 -> 0)."""
    first = _raw_of(tiny_corpus, tmp_path / "a", {"Eva": "Eva", "Joe": "Joe"},
                    "subject,facs_expert,sex,age\nEva,true,F,27\nJoe,true,M,33\n")
    second = _raw_of(tiny_corpus, tmp_path / "b", {"Joe": "Ann"},
                     "subject,facs_expert,sex,age\nAnn,false,F,41\n")
    url = tmp_path / "store"
    ingest(first, url, workers=1, progress=False)
    before = Store.open(url).table("subjects").set_index("subject")
    assert _experts(url) == 6
    report = ingest(second, url, workers=1, progress=False)
    assert len(report.ingested) == 3
    after = Store.open(url).table("subjects").set_index("subject")
    assert sorted(after.index) == ["Ann", "Eva", "Joe"]
    pd.testing.assert_frame_equal(after.loc[["Eva", "Joe"]], before.loc[["Eva", "Joe"]])
    assert after.loc["Ann", ["facs_expert", "sex", "age", "n_sequences"]].tolist() == \
        [False, "F", 41, 3]
    assert _experts(url) == 6
    # A RAW without subjects.csv (the packaged table) fills gaps, never overwrites.
    third = _raw_of(tiny_corpus, tmp_path / "c", {"Eva": "Eva"}, "")
    (third / "subjects.csv").unlink()
    ingest(third, url, workers=1, progress=False)
    assert _experts(url) == 6
    # The same RAW's subjects.csv changing a value: that subject's row is updated.
    (first / "subjects.csv").write_text("subject,facs_expert,sex,age\nEva,false,F,28\n"
                                        "Joe,true,M,33\n")
    ingest(first, url, workers=1, progress=False)
    final = Store.open(url).table("subjects").set_index("subject")
    assert final.loc["Eva", ["facs_expert", "age"]].tolist() == [False, 28]
    assert final.loc["Ann", "sex"] == "F" and _experts(url) == 3
