"""AU-combination, subject and frame queries, and SQL, on a hand-made catalogue."""
import numpy as np
import pandas as pd
import pytest

from d3dfacs.store.schema import au_code_rows, sequence_record
from d3dfacs.errors import ParameterError
from d3dfacs.facs import parse_facs
from d3dfacs.store.query import au_frequencies, parse_intensity, parse_laterality
from d3dfacs.store import Store

# subject, folder, coded combo (None: from the folder), frame numbers, peak frame
SEQUENCES = [
    ("Gwenda", "1+2", "1C+2B", [10, 11, 12, 13, 14], 12),
    ("Gwenda", "4", "4E", [0, 1, 2], 1),
    ("Joe", "1+2+4", "1A+2A+4", [5, 6, 7, 8, 9], 7),
    ("Joe", "12", "L12C", [3, 4], 3),
    ("Joe", "20+16+25+26", None, [100, 101, 102, 103], None),
    ("Eva", "12+25", "R12B+25D", [1, 2, 4], 2),
    ("Eva", "43+64", "43+64", [7, 8], 8),
]
EXPERT = {"Gwenda": True, "Joe": False, "Eva": False}


def build(tmp_path, table=SEQUENCES, expert=EXPERT) -> Store:
    store = Store.create(tmp_path / "store")
    sequences, codes, frames = [], [], []
    for subject, folder, coded, numbers, peak in table:
        combo = parse_facs(coded or folder)
        sequence_id = f"{subject}/{folder}"
        sequences.append(sequence_record(
            subject, folder, combo, frame_numbers=numbers, peak_frame=peak,
            source="coding_sheet" if coded else "folder",
            array_prefix=f"sequences/{sequence_id}/raw/k", content_hash="h"))
        codes += au_code_rows(sequence_id, combo)
        frames += [{"sequence_id": sequence_id, "frame": n, "frame_index": i,
                    "obj_path": f"{sequence_id}/{folder}_{n:03d}.obj",
                    "bmp_path": f"{sequence_id}/{folder}_{n:03d}.bmp", "n_vertices": 10,
                    "n_uvs": 10, "n_faces": 8, "obj_sha256": "a", "bmp_sha256": "b",
                    "is_peak": n == peak} for i, n in enumerate(numbers)]
    subjects = [{"subject_id": i, "subject": name, "facs_expert": expert[name],
                 "n_sequences": sum(s[0] == name for s in table),
                 "n_frames": sum(len(s[3]) for s in table if s[0] == name)}
                for i, name in enumerate(sorted(expert))]
    store.commit({"sequences": pd.DataFrame(sequences), "au_codes": pd.DataFrame(codes),
                  "frames": pd.DataFrame(frames), "subjects": pd.DataFrame(subjects)})
    return Store.open(tmp_path / "store")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build(tmp_path_factory.mktemp("query"))


def ids(frame):
    return sorted(frame["sequence_id"])


@pytest.mark.parametrize("filters, expected", [
    ({}, sorted(f"{s}/{f}" for s, f, *_ in SEQUENCES)),
    ({"all_of": "1+2"}, ["Gwenda/1+2", "Joe/1+2+4"]),
    ({"all_of": [2, 1]}, ["Gwenda/1+2", "Joe/1+2+4"]),
    ({"all_of": "1+2", "min_intensity": "B"}, ["Gwenda/1+2"]),
    ({"all_of": "1+2", "min_intensity": "C"}, []),
    ({"all_of": 1, "min_intensity": 3}, ["Gwenda/1+2"]),
    ({"any_of": "4+64"}, ["Eva/43+64", "Gwenda/4", "Joe/1+2+4"]),
    ({"any_of": "4+64", "min_intensity": "E"}, ["Gwenda/4"]),
    ({"any_of": "12+25", "min_intensity": "C"}, ["Eva/12+25", "Joe/12"]),
    ({"min_intensity": "D"}, ["Eva/12+25", "Gwenda/4"]),
    ({"none_of": "1+25"}, ["Eva/43+64", "Gwenda/4", "Joe/12"]),
    ({"exactly": "12"}, ["Joe/12"]),
    ({"exactly": "25+12"}, ["Eva/12+25"]),
    ({"exactly": "1+2"}, ["Gwenda/1+2"]),
    ({"exactly": "64+43"}, ["Eva/43+64"]),
    ({"all_of": "16+26"}, ["Joe/20+16+25+26"]),
    ({"all_of": "12", "laterality": "L"}, ["Joe/12"]),
    ({"any_of": "12", "laterality": "right"}, ["Eva/12+25"]),
    ({"laterality": "L"}, ["Joe/12"]),
    ({"any_of": "25", "laterality": "R"}, []),
    ({"subject": "Joe"}, ["Joe/1+2+4", "Joe/12", "Joe/20+16+25+26"]),
    ({"subject": ["Eva", "Gwenda"]}, ["Eva/12+25", "Eva/43+64", "Gwenda/1+2", "Gwenda/4"]),
    ({"expert": True}, ["Gwenda/1+2", "Gwenda/4"]),
    ({"expert": False, "all_of": "12"}, ["Eva/12+25", "Joe/12"]),
    ({"min_frames": 4}, ["Gwenda/1+2", "Joe/1+2+4", "Joe/20+16+25+26"]),
    ({"max_frames": 2}, ["Eva/43+64", "Joe/12"]),
    ({"min_frames": 3, "max_frames": 3, "none_of": "4"}, ["Eva/12+25"]),
    ({"all_of": "1", "none_of": "4", "subject": "Gwenda"}, ["Gwenda/1+2"]),
])
def test_sequences_filters(store, filters, expected):
    assert ids(store.sequences(**filters)) == expected


def test_sequence_rows_carry_combo_masks_and_gaps(store):
    rows = store.sequences(subject="Eva").set_index("folder")
    assert rows.at["12+25", "combo"] == "R12B+25D"
    assert list(rows.at["12+25", "aus"]) == [12, 25]
    assert bool(rows.at["12+25", "has_gap"]) and not bool(rows.at["43+64", "has_gap"])
    assert int(rows.at["12+25", "au_mask_lo"]) == (1 << 12) | (1 << 25)
    assert int(rows.at["43+64", "au_mask_lo"]) == 1 << 43
    assert int(rows.at["43+64", "au_mask_hi"]) == 1
    folder = store.sequences(subject="Joe", all_of="16").iloc[0]
    assert folder["combo"] == "16+20+25+26" and folder["source"] == "folder"


def test_frames_all_and_peak_window(store):
    frames = store.frames(subject="Eva", all_of="12")
    assert frames["frame"].tolist() == [1, 2, 4]
    assert frames["frame_index"].tolist() == [0, 1, 2]
    window = store.frames(all_of="1+2", peak_window=1)
    assert list(zip(window["sequence_id"], window["frame"])) == [
        ("Gwenda/1+2", 11), ("Gwenda/1+2", 12), ("Gwenda/1+2", 13),
        ("Joe/1+2+4", 6), ("Joe/1+2+4", 7), ("Joe/1+2+4", 8)]
    peaks = store.frames(peak_window=0)
    # The folder-coded sequence has no known peak and contributes nothing.
    assert sorted(zip(peaks["sequence_id"], peaks["frame"])) == sorted(
        (f"{s}/{f}", p) for s, f, _, _, p in SEQUENCES if p is not None)
    assert peaks["is_peak"].all()
    # Eva/12+25 has a gap at 3: a window of 1 around 2 keeps 1 and 2 only.
    assert store.frames(subject="Eva", exactly="12+25", peak_window=1)["frame"].tolist() == [1, 2]
    assert store.frames(all_of="9").empty


def test_bad_filters_raise_parameter_errors(store):
    with pytest.raises(ParameterError, match="all_of.*'1x'"):
        store.sequences(all_of="1x+2")
    with pytest.raises(ParameterError, match="min_intensity 'F'"):
        store.sequences(all_of="1", min_intensity="F")
    with pytest.raises(ParameterError, match="laterality 'Q'"):
        store.sequences(laterality="Q")
    with pytest.raises(ParameterError, match="peak_window"):
        store.frames(peak_window=-1)


def test_parsers():
    assert [parse_intensity(x) for x in ("A", "c", 5, "2", None)] == [1, 3, 5, 2, None]
    assert [parse_laterality(x) for x in ("L", "r", "left", "unilateral", None)] == [
        "L", "R", "L", "U", None]


def test_sql_views_and_list_containment(store):
    assert store.sql("SELECT count(*) AS n FROM frames")["n"][0] == sum(len(s[3]) for s in SEQUENCES)
    contains = store.sql("SELECT sequence_id FROM sequences WHERE aus @> [1, 2] ORDER BY 1")
    assert contains["sequence_id"].tolist() == ["Gwenda/1+2", "Joe/1+2+4"]
    # `<@` is `@>` reversed: "[1,2] is contained by aus" is the same query ...
    reversed_ = store.sql("SELECT sequence_id FROM sequences WHERE [1, 2] <@ aus ORDER BY 1")
    assert reversed_["sequence_id"].tolist() == contains["sequence_id"].tolist()
    same = store.sql("SELECT sequence_id FROM sequences WHERE list_has_all(aus, [1, 2]) ORDER BY 1")
    assert same["sequence_id"].tolist() == contains["sequence_id"].tolist()
    # ... while "aus is contained by [1,2,4]" asks for subsets.
    subsets = store.sql("SELECT sequence_id FROM sequences WHERE aus <@ [1, 2, 4] ORDER BY 1")
    assert subsets["sequence_id"].tolist() == ["Gwenda/1+2", "Gwenda/4", "Joe/1+2+4"]
    assert store.sql("SELECT sequence_id FROM sequences WHERE [1, 2] @> aus")[
        "sequence_id"].tolist() == ["Gwenda/1+2"]


def test_sql_bitmask_matches_api_and_joins(store):
    mask = (1 << 1) | (1 << 2)
    by_mask = store.sql(f"SELECT sequence_id FROM sequences WHERE (au_mask_lo & {mask}::UBIGINT)"
                        f" = {mask}::UBIGINT ORDER BY 1")
    assert by_mask["sequence_id"].tolist() == ids(store.sequences(all_of="1+2"))
    joined = store.sql("""
        SELECT s.subject, count(*) AS n FROM sequences s JOIN au_codes c USING (sequence_id)
        WHERE c.code = 12 GROUP BY s.subject ORDER BY 1""")
    assert joined.values.tolist() == [["Eva", 1], ["Joe", 1]]
    with pytest.raises(ParameterError, match="SQL error"):
        store.sql("SELECT nope FROM sequences")


def test_au_frequencies_table1_layout(store):
    table = au_frequencies(store)
    assert list(table.columns) == ["au", "description", "total"]
    counts = dict(zip(table["au"], table["total"]))
    expected = {}
    for _, folder, coded, _, _ in SEQUENCES:
        for code in parse_facs(coded or folder).numbers:
            expected[code] = expected.get(code, 0) + 1
    assert counts == expected
    assert table.set_index("au").at[1, "description"] == "Inner Brow Raiser"
    assert table["au"].tolist() == sorted(expected)
