"""``d3dfacs demo`` end to end on the tiny preset: every step, the report, a split, the table."""
from __future__ import annotations

import pandas as pd
import pytest

from d3dfacs.cli import main
from d3dfacs.demo import PIPELINE
from d3dfacs.names import AU_MODEL
from d3dfacs.store import Store
from d3dfacs.transforms.provenance import status


@pytest.mark.slow
def test_demo_runs_the_main_job_and_ends_with_a_split_and_its_f1_table(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--preset", "tiny", "--quiet"]) == 0
    printed = capsys.readouterr().out
    store = Store.open(out / "store")
    assert len(store.table("sequences")) == 6            # tiny: 2 subjects x 3 sequences
    states = status(store)
    assert set(states["state"]) == {"done"}
    # Every pipeline step, and the AU-feature model (build_model once more).
    assert len(states) == 6 * (len(PIPELINE) + 1)
    assert (out / "report" / "report.md").exists()
    # Two subjects: the demo falls back from kfold:3 to loso.
    splits = out / "splits_loso"
    for name in ("splits.parquet", "labels.parquet", "README.md", "baseline.csv",
                 "baseline_f1.png"):
        assert (splits / name).exists(), name
    table = pd.read_parquet(splits / "splits.parquet")
    test_subjects = table[table["split"] == "test"].set_index("fold")["subject"]
    assert sorted(test_subjects) == ["Eva", "Joe"] and len(table) == 4
    baseline = pd.read_csv(splits / "baseline.csv")
    assert baseline["au"].iloc[-1] == "mean"
    tail = printed[printed.index("AU recognition baseline"):]
    assert f"model:{AU_MODEL}@neutral" in tail and "loso subject-exclusive" in tail
    assert "  mean " in tail and "the same splits on landmarks:aam_tps@neutral" in tail
    # Run again: ingest and every step are up to date, nothing recomputed.
    assert main(["demo", "--out", str(out), "--preset", "tiny", "--quiet"]) == 0
    again = capsys.readouterr().out
    assert again.count(" 0 computed, 6 up to date") == len(PIPELINE) + 1
