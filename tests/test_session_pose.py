"""``session_pose_deg``: the head pose between a subject's sessions, planted and read back.

The oracle is the ground truth the synth writes (``groundtruth/head_pose`` of
each frame's ``.npz``): the rotation between two sessions' first frames,
measured by scipy from the stored matrices, must be the requested angle.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from d3dfacs.synth import generate_corpus

SMALL = dict(preset="tiny", subjects=1, n_frames=3, n_vertices=300, resolution=(32, 40),
             progress=False)


def _first_poses(root):
    """``folder -> (frames, 4, 4)`` head poses of the one subject, in frame order."""
    (subject,) = [p for p in (root / "groundtruth").iterdir() if p.is_dir()]
    out = {}
    for folder in sorted(p for p in subject.iterdir() if p.is_dir()):
        files = sorted(folder.glob("*.npz"))
        out[folder.name] = np.stack([np.load(f)["head_pose"] for f in files])
    return out


def _relative(a, b):
    """``b @ inv(a)``: the motion taking pose a to pose b (4x4)."""
    return b @ np.linalg.inv(a)


@pytest.mark.parametrize("angle", [0.0, 5.0, 10.0, 20.0])
@pytest.mark.parametrize("difficulty", ["easy", "paper"])
def test_sessions_differ_by_the_requested_angle_at_their_first_frames(tmp_path, angle,
                                                                      difficulty):
    generate_corpus(tmp_path / "c", session_pose_deg=angle, difficulty=difficulty, **SMALL)
    poses = _first_poses(tmp_path / "c")
    assert len(poses) == 3
    first, *others = poses.values()
    for other in others:
        rel = _relative(first[0], other[0])
        measured = np.degrees(Rotation.from_matrix(rel[:3, :3]).magnitude())
        assert abs(measured - angle) <= 0.01, (measured, angle)
        # pivoting about the neck: the pivot is the fixed point of the motion
        pivot = np.array([0.0, -90.0, -40.0])
        np.testing.assert_allclose(rel[:3, :3] @ pivot + rel[:3, 3], pivot, atol=1e-6)
        if angle:
            axis = Rotation.from_matrix(rel[:3, :3]).as_rotvec() / np.radians(angle)
            assert abs(axis[1]) > 0.7, axis      # mostly yaw (the vertical axis)
        # the sequence keeps its own small motion after its first frame
        assert not np.allclose(other[1], other[0], atol=1e-9)


def test_none_keeps_each_sequences_own_pose_and_the_first_sequence_is_unchanged(tmp_path):
    generate_corpus(tmp_path / "none", **SMALL)
    generate_corpus(tmp_path / "ten", session_pose_deg=10.0, **SMALL)
    plain, turned = _first_poses(tmp_path / "none"), _first_poses(tmp_path / "ten")
    names = list(plain)
    np.testing.assert_array_equal(plain[names[0]], turned[names[0]])
    rel = _relative(plain[names[0]][0], plain[names[1]][0])
    free = np.degrees(Rotation.from_matrix(rel[:3, :3]).magnitude())
    assert abs(free - 10.0) > 0.01      # without the option the angle is whatever was drawn
    # the motion within a rebased sequence is its own motion, restarted
    for name in names[1:]:
        a, b = plain[name], turned[name]
        np.testing.assert_allclose(_relative(b[0], b[-1]), _relative(a[0], a[-1]), atol=1e-9)


def test_cli_threads_the_option_into_the_manifest_and_the_poses(tmp_path):
    from d3dfacs.cli import main
    code = main(["synth", str(tmp_path / "c"), "--preset", "tiny", "--n-subjects", "1",
                 "--frames", "3", "--vertices", "300", "--resolution", "32x40", "--quiet",
                 "--session-pose-deg", "7.5"])
    assert code == 0
    manifest = json.loads((tmp_path / "c" / "groundtruth" / "manifest.json").read_text())
    assert manifest["difficulty_params"]["session_pose_deg"] == 7.5
    first, second, _ = _first_poses(tmp_path / "c").values()
    rel = _relative(first[0], second[0])
    assert abs(np.degrees(Rotation.from_matrix(rel[:3, :3]).magnitude()) - 7.5) <= 0.01


@pytest.mark.parametrize("bad", ["-3", "200", "nan"])
def test_cli_bad_angle_is_one_line_and_writes_nothing(tmp_path, capsys, bad):
    from d3dfacs.cli import main
    code = main(["synth", str(tmp_path / "x"), "--quiet", f"--session-pose-deg={bad}"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1 and "session_pose_deg" in err
    assert not (tmp_path / "x").exists()
