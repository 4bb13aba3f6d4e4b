"""A corpus with deliberately broken files: each problem is reported (file, line or
byte, reason), its sequence quarantined, and every other sequence ingested."""
import shutil
from pathlib import Path

import numpy as np
import pytest

from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.io.bmp import write_bmp
from d3dfacs.store import Store

COMBOS = ["12", "4", "26+25", "1", "20", "16+10+25", "1+2"]


def frame_files(raw: Path, sequence: str, ext: str) -> list[Path]:
    return sorted((raw / sequence).glob(f"*.{ext}"))


def line_of(path: Path, prefix: str, index: int = 0) -> int:
    """1-based line number of the index-th line starting with prefix."""
    hits = [n for n, line in enumerate(path.read_text().splitlines(), 1) if line.startswith(prefix)]
    return hits[index]


def replace_line(path: Path, number: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def broken(tiny_corpus_factory, tmp_path_factory):
    """(raw, report, store, expected) for a 2 x 7 corpus with 8 broken sequences."""
    source = tiny_corpus_factory(n_frames=3, sequences=COMBOS, with_groundtruth=False)
    raw = tmp_path_factory.mktemp("broken") / "raw"
    shutil.copytree(source, raw)
    expected = {}

    # 1. A truncated OBJ (cut mid-file, inside a face record).
    obj = frame_files(raw, "Joe/12", "obj")[1]
    data = obj.read_bytes()
    cut = data.rfind(b"\nf ", 0, len(data) // 2 + len(data) // 4) + 6
    obj.write_bytes(data[:cut])
    expected["Joe/12"] = ("mesh", obj.relative_to(raw).as_posix())

    # 2. A BMP whose header is garbled (bad magic).
    bmp = frame_files(raw, "Joe/4", "bmp")[0]
    data = bytearray(bmp.read_bytes())
    data[0:2] = b"XX"
    bmp.write_bytes(bytes(data))
    expected["Joe/4"] = ("texture", bmp.relative_to(raw).as_posix())

    # 3. A face index out of range.
    obj = frame_files(raw, "Joe/26+25", "obj")[2]
    face_line = line_of(obj, "f ", 5)
    replace_line(obj, face_line, "f 1/1 2/2 999999/3")
    expected["Joe/26+25"] = ("mesh", obj.relative_to(raw).as_posix(), face_line)

    # 4. A NaN vertex coordinate.
    obj = frame_files(raw, "Eva/1", "obj")[0]
    vertex_line = line_of(obj, "v ", 10)
    replace_line(obj, vertex_line, "v nan 1.0 2.0")
    expected["Eva/1"] = ("mesh", obj.relative_to(raw).as_posix(), vertex_line)

    # 5. A texture of the wrong size (vs the sequence's first frame).
    bmp = frame_files(raw, "Eva/20", "bmp")[2]
    write_bmp(bmp, np.zeros((64, 80, 3), np.uint8))
    expected["Eva/20"] = ("texture", bmp.relative_to(raw).as_posix())

    # 6. A frame whose texture is missing.
    bmp = frame_files(raw, "Eva/16+10+25", "bmp")[1]
    bmp.unlink()
    expected["Eva/16+10+25"] = ("texture", bmp.relative_to(raw).as_posix())

    # 7. A folder name that is not an AU combination.
    bad = raw / "Joe" / "12P+3"
    shutil.copytree(raw / "Joe" / "1+2", bad)
    for path in bad.iterdir():
        path.rename(path.with_name(path.name.replace("1+2_", "12P+3_")))
    expected["Joe/12P+3"] = ("layout", "Joe/12P+3")

    # 8. An unreadable coding-sheet row (bad FACS string) for Eva/1+2.
    sheet = raw / "facs_coding.csv"
    lines = sheet.read_text().splitlines()
    number = next(n for n, line in enumerate(lines, 1) if line.startswith("Eva,1+2,"))
    fields = lines[number - 1].split(",")
    fields[3] = "1+2Q"
    lines[number - 1] = ",".join(fields)
    sheet.write_text("\n".join(lines) + "\n")
    expected["Eva/1+2"] = ("coding_sheet", "facs_coding.csv", number)

    report = ingest(raw, tmp_path_factory.mktemp("broken_store") / "store", workers=1,
                    progress=False)
    return raw, report, Store.open(report.store_url), expected


def test_every_problem_is_reported_and_quarantined(broken):
    raw, report, store, expected = broken
    assert sorted(report.quarantined) == sorted(expected)
    errors = store.table("ingest_errors")
    problems = errors[errors["severity"] == "error"]
    assert sorted(problems["sequence_id"]) == sorted(expected)
    for sequence_id, (stage, path, *line) in expected.items():
        row = problems[problems["sequence_id"] == sequence_id].iloc[0]
        assert (row["stage"], row["path"]) == (stage, path), sequence_id
        assert row["reason"]
        if line:
            assert row["line"] == line[0], (sequence_id, row.to_dict())


def test_reasons_and_positions_are_specific(broken):
    raw, report, store, expected = broken
    errors = store.table("ingest_errors").set_index("sequence_id")
    assert "face corner" in errors.at["Joe/26+25", "reason"]
    assert "non-finite" in errors.at["Eva/1", "reason"]
    assert errors.at["Joe/4", "byte"] == 0
    assert "64" in errors.at["Eva/20", "reason"] and "128" in errors.at["Eva/20", "reason"]
    assert "missing BMP" in errors.at["Eva/16+10+25", "reason"]
    assert "not an AU combination" in errors.at["Joe/12P+3", "reason"]
    assert "'1+2Q'" in errors.at["Eva/1+2", "reason"]
    assert errors.at["Joe/12", "line"] > 0
    # The printed report has one clear line per problem.
    text = report.summary()
    assert "8 quarantined" in text
    assert f"[coding_sheet] facs_coding.csv:{expected['Eva/1+2'][2]}:" in text
    assert f"[mesh] {expected['Joe/26+25'][1]}:{expected['Joe/26+25'][2]}:" in text
    assert f"[texture] {expected['Joe/4'][1]} (byte 0):" in text


def test_everything_else_is_ingested(broken):
    raw, report, store, expected = broken
    all_ids = {f"{s}/{c}" for s in ("Eva", "Joe") for c in COMBOS} | {"Joe/12P+3"}
    good = sorted(all_ids - set(expected))
    assert len(good) == 7
    assert sorted(store.table("sequences")["sequence_id"]) == good == sorted(report.ingested)
    frames = store.table("frames")
    assert sorted(frames["sequence_id"].unique()) == good and len(frames) == 7 * 3
    assert set(store.table("au_codes")["sequence_id"]) == set(good)
    # No array versions were left behind for quarantined sequences.
    for sequence_id in expected:
        raw_dir = Path(report.store_url) / "zarr" / "sequences" / sequence_id / "raw"
        assert not raw_dir.exists() or not [p for p in raw_dir.iterdir() if p.is_dir()]


def test_fixing_a_file_and_rerunning_ingests_it(broken, tmp_path):
    raw, report, store, expected = broken
    fixed = tmp_path / "raw"
    shutil.copytree(raw, fixed)
    shutil.rmtree(fixed / "Joe" / "12P+3")
    bmp = fixed / expected["Eva/20"][1]
    write_bmp(bmp, np.zeros((128, 160, 3), np.uint8))
    url = tmp_path / "store"
    shutil.copytree(report.store_url, url)
    again = ingest(fixed, url, workers=1, progress=False)
    assert again.ingested == ["Eva/20"] and len(again.unchanged) == 7
    errors = Store.open(url).table("ingest_errors")
    assert "Eva/20" not in set(errors["sequence_id"])
    # The folder that was removed from RAW keeps its (historical) error row.
    assert len(again.quarantined) == 6
