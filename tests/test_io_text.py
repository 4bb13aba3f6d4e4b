"""read_coding_sheet and read_pts: good files, every bad-row kind, line numbers."""
from __future__ import annotations

import numpy as np
import pytest

from d3dfacs.errors import FacsParseError, InputError, ParameterError
from d3dfacs.io.coding_sheet import read_coding_sheet
from d3dfacs.io.landmarks import read_pts, write_pts

SHEET = (
    "subject,sequence,peak_frame,codes\n"
    "Subject01,20+16+25+26,52,20C+16B+25C+26B\n"       # line 2
    "Subject01,1+2+4+5+20+25,47,1C+2C+4B+5B+20B+25C\n"  # line 3
    "Subject02,12,40,L12B\n"                           # line 4
)


def test_good_sheet(tmp_path):
    path = tmp_path / "coding.csv"
    path.write_text(SHEET)
    rows, errors = read_coding_sheet(path)
    assert errors == []
    assert list(rows["subject"]) == ["Subject01", "Subject01", "Subject02"]
    assert list(rows["sequence"]) == ["20+16+25+26", "1+2+4+5+20+25", "12"]
    assert rows["peak_frame"].dtype == np.int64 and list(rows["peak_frame"]) == [52, 47, 40]
    assert list(rows["combo"]) == ["16B+20C+25C+26B", "1C+2C+4B+5B+20B+25C", "L12B"]
    assert list(rows["line"]) == [2, 3, 4]


def test_bom_and_crlf(tmp_path):
    path = tmp_path / "windows.csv"
    path.write_bytes(b"\xef\xbb\xbf" + SHEET.replace("\n", "\r\n").encode())
    rows, errors = read_coding_sheet(path)
    assert errors == [] and len(rows) == 3
    assert list(rows["codes"])[2] == "L12B" and list(rows["line"]) == [2, 3, 4]


def test_bad_rows_name_their_sequence_even_with_a_bom_and_quoted_newlines(tmp_path):
    # The key is what ingest quarantines: it must come from the parsed row,
    # not from re-splitting the file's lines (a BOM or a quoted newline
    # would shift or hide it).
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbf" + (
        'subject,sequence,peak_frame,codes,notes\r\n'
        'Eva,12,40,12B,"two\r\nlines"\r\n'      # lines 2-3, good
        'Eva,1+2,30,1Z+2C,x\r\n'                 # line 4, bad FACS token
        ',4,20,4B,x\r\n'                        # line 5, no subject
        'Joe,9,20,9B,x,extra\r\n'               # line 6, too many fields
    ).encode())
    rows, errors = read_coding_sheet(path)
    assert list(rows["sequence"]) == ["12"]
    assert [e.line for e in errors] == [4, 5, 6]
    assert [e.sequence_key for e in errors] == [("Eva", "1+2"), None, ("Joe", "9")]


def test_bad_rows_are_reported_with_their_lines(tmp_path):
    path = tmp_path / "typos.csv"
    path.write_text(
        "subject,sequence,peak_frame,codes,notes\n"
        "Subject01,1+2,30,1C+2C,ok\n"           # 2 good
        "Subject01,4,,4B,x\n"                   # 3 missing peak frame
        "Subject01,5,12.5,5B,x\n"               # 4 non-integer
        "Subject01,9,20,9Z,x\n"                 # 5 bad FACS token
        "Subject01,1+2,31,1C+2C,x\n"            # 6 duplicate of line 2
        ",10,20,10,x\n"                         # 7 missing subject
        "Subject01,61,20,999,x\n"               # 8 not a FACS code
        "\n"                                    # 9 blank, skipped
        "Subject01,12,-3,12,x\n"                # 10 negative frame
        "Subject01,14,25,14,x,extra\n"          # 11 too many fields
        "Subject02,1+2,30,1+2,fine\n"           # 12 good
    )
    rows, errors = read_coding_sheet(path)
    assert list(rows["line"]) == [2, 12]
    assert list(rows["notes"]) == ["ok", "fine"]
    assert [e.line for e in errors] == [3, 4, 5, 6, 7, 8, 10, 11]
    reasons = [str(e) for e in errors]
    assert all(r.startswith(f"{path}:{e.line}:") for r, e in zip(reasons, errors))
    assert "missing field 'peak_frame'" in reasons[0]
    assert "'12.5' is not an integer" in reasons[1]
    assert isinstance(errors[2], FacsParseError) and "'9Z'" in reasons[2]
    assert "duplicate" in reasons[3] and "first on line 2" in reasons[3]
    assert "missing field 'subject'" in reasons[4]
    assert "999 is not a FACS 2002 code" in reasons[5]
    assert "negative" in reasons[6]
    assert "6 fields" in reasons[7]


@pytest.mark.parametrize("text, reason", [
    ("subject,sequence,codes\nS1,1,1\n", "lacks column(s) peak_frame"),
    ("", "lacks column(s) subject"),
])
def test_bad_header_raises(tmp_path, text, reason):
    path = tmp_path / "header.csv"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_coding_sheet(path)
    assert reason in str(info.value)
    assert info.value.line == 1 and "header.csv:1:" in str(info.value)


def test_a_line_that_is_not_utf8_is_one_error_and_the_rest_is_read(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes(SHEET.encode() + "Sujet\xe9,1,2,1\n".encode("latin-1"))
    rows, errors = read_coding_sheet(path)
    good, _ = read_coding_sheet(_write(tmp_path / "good.csv", SHEET))
    assert len(rows) == len(good)                       # every good row kept
    assert [str(e) for e in errors] and "latin1.csv:5" in str(errors[0])
    assert "UTF-8" in str(errors[0])


def test_a_header_that_is_not_utf8_raises(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes("subj\xe9ct,sequence,peak_frame,codes\n".encode("latin-1"))
    with pytest.raises(InputError, match="latin1.csv:1"):
        read_coding_sheet(path)


def _write(path, text):
    path.write_text(text)
    return path


# ---------------------------------------------------------------- landmarks


def test_pts_round_trip(tmp_path):
    points = np.random.default_rng(2).uniform(0, 1280, (47, 2))
    path = tmp_path / "frame.pts"
    write_pts(path, points)
    read = read_pts(path, expected_points=47)
    assert read.shape == (47, 2) and read.dtype == np.float64
    assert np.abs(read - points).max() <= 0.0005 + 1e-9  # written with 3 decimals


def test_pts_tolerates_crlf_blank_lines_and_no_version():
    read = read_pts(b"n_points:  2\r\n\r\n{\r\n1.5 2\r\n-3e1 4.25\r\n}\r\n", origin=0)
    np.testing.assert_array_equal(read, [[1.5, 2], [-30, 4.25]])


BAD_PTS = [
    ("count.pts", b"version: 1\nn_points: 3\n{\n1 2\n3 4\n}\n", 6, "n_points is 3 but 2"),
    ("number.pts", b"version: 1\nn_points: 2\n{\n1 2\n3 y\n}\n", 5, "bad number"),
    ("columns.pts", b"version: 1\nn_points: 2\n{\n1 2\n3 4 5\n}\n", 5, "got 3 values"),
    ("open.pts", b"version: 1\nn_points: 1\n1 2\n}\n", 3, "expected '{'"),
    ("close.pts", b"version: 1\nn_points: 2\n{\n1 2\n3 4\n", 6, "no closing '}'"),
    ("header.pts", b"version: 1\npoints: 2\n{\n1 2\n3 4\n}\n", 2, "expected 'n_points"),
    ("version.pts", b"version: 2\nn_points: 1\n{\n1 2\n}\n", 1, "unsupported version"),
    ("nan.pts", b"version: 1\nn_points: 1\n{\nnan 2\n}\n", 4, "non-finite"),
    ("after.pts", b"n_points: 1\n{\n1 2\n}\n3 4\n", 5, "after the closing"),
    ("empty.pts", b"", 1, "no 'n_points'"),
]


@pytest.mark.parametrize("name, text, line, reason", BAD_PTS)
def test_pts_errors_name_the_line(tmp_path, name, text, line, reason):
    path = tmp_path / name
    path.write_bytes(text)
    with pytest.raises(InputError) as info:
        read_pts(path)
    assert info.value.line == line
    assert f"{name}:{line}:" in str(info.value) and reason in str(info.value)


def test_pts_expected_points(tmp_path):
    path = tmp_path / "ten.pts"
    write_pts(path, np.zeros((10, 2)))
    with pytest.raises(InputError, match="ten.pts:2: 10 landmarks, expected 47"):
        read_pts(path, expected_points=47)


def test_pts_files_are_written_and_read_in_the_ibug_1_based_convention(tmp_path):
    """IBUG/300-W .pts files (and menpo, which subtracts 1 on import) put the
    centre of the top-left pixel at (1, 1); d3dfacs' pixels are 0-based.
    Oracle: the file's own numbers, parsed with NumPy."""
    from d3dfacs.io.landmarks import read_pts, write_pts
    points = np.array([[0.0, 0.0], [412.25, 301.5], [1279.0, 1023.0]])
    path = tmp_path / "a.pts"
    write_pts(path, points)
    body = np.loadtxt(path.read_text().splitlines()[3:-1])
    np.testing.assert_allclose(body, points + 1)
    np.testing.assert_allclose(read_pts(path), points)
    # A 0-based file (synthetic corpora of raw-corpus version 1) reads with origin=0.
    write_pts(tmp_path / "b.pts", points, origin=0)
    np.testing.assert_allclose(np.loadtxt((tmp_path / "b.pts").read_text().splitlines()[3:-1]),
                               points)
    np.testing.assert_allclose(read_pts(tmp_path / "b.pts", origin=0), points)
    with pytest.raises(ParameterError, match="origin"):
        read_pts(path, origin=2)


def test_ingest_reads_version_1_synthetic_corpora_as_0_based(tmp_path):
    import json
    from d3dfacs.ingest.task import _pts_origin
    assert _pts_origin(tmp_path) == 1  # a real capture tree: IBUG
    (tmp_path / "groundtruth").mkdir()
    manifest = tmp_path / "groundtruth" / "manifest.json"
    manifest.write_text(json.dumps({"generator": "d3dfacs.synth", "format_version": 1}))
    assert _pts_origin(tmp_path) == 0
    manifest.write_text(json.dumps({"generator": "d3dfacs.synth", "format_version": 2}))
    assert _pts_origin(tmp_path) == 1
