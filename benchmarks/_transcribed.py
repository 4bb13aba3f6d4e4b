"""Figures measured before ``_results.py`` existed, kept as result files.

Their benchmarks take 15-40 minutes or more on the project's shared 2-core
machine (or check out an older commit beside this one), so they were not
re-measured for this release. Each entry is the table the docs printed, with
the command and the date it was measured; :func:`_results.write_result` with
``measured=DATE`` writes it to ``docs/results/NAME.json`` / ``NAME.md``
labelled "not re-measured in this release". Running the benchmark's command
replaces the file with a fresh measurement (same ``NAME``), which this script
then never overwrites; drop the entry here.

    python benchmarks/_transcribed.py            # (re)write every entry
    python benchmarks/_transcribed.py table2     # only these
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _results import RESULTS_DIR, write_result


def rows_from_markdown(text: str) -> list[dict]:
    """The rows of a markdown table (``| a | b |`` lines; the ``|---|`` line skipped)."""
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    split = [[cell.strip() for cell in line.strip("|").split(" | ")] for line in lines]
    header, body = split[0], [row for row in split[1:] if not set("".join(row)) <= set("-|: ")]
    return [dict(zip(header, row)) for row in body]


ENTRIES: dict[str, dict] = {}


def entry(name: str, command: str, measured: str, note: str, tables: dict[str, str]) -> None:
    ENTRIES[name] = {"command": command, "measured": measured, "note": note, "tables": tables}


entry("cold_start", "python benchmarks/bench_cold_start.py --baseline-ref b7216d3", "2026-12-15",
      "load ~1 on the 2 shared cores; a fresh venv per version (pip install -e)", {"": """
| install | compile wall s | first run wall s (synth / ingest / run) | second run wall s |
|---|---|---|---|
| this version, Quickstart setup | 7.9 | 7.6 (2.7 / 2.4 / 2.5) | 7.4 |
| this version, no compile step | - | 13.9 (3.9 / 6.6 / 3.4) | 7.5 |
| b7216d3 | - | 24.6 (4.2 / 15.9 / 4.5) | 10.5 |
"""})

entry("rasterise_step", "nice -n 10 python benchmarks/bench_rasterise_step.py "
      "--store /tmp/bp12/new/store", "2026-12-15",
      "2 x 12 paper-size frames, 5 timed runs per layout, shared 2-core machine", {"": """
| layout | core-s/frame median | core-s/frame min | MB/frame |
|---|---|---|---|
| old (7cc15c93) | 0.086 | 0.083 | 1.303 |
| new (this checkout then) | 0.050 | 0.044 | 1.274 |
"""})

entry("table2", "nice -n 10 python benchmarks/bench_table2.py --out /tmp/t2_13 --seeds 3 "
      "--resolution 256x320 --frames 30 --vertices 8000 --frame-step 3 --workers 2", "2026-12-15",
      "table2 preset, paper difficulty, seeds 0-2; 870 s on the 2 shared cores at load 7-9", {
          "Table 2: mean landmark error px@1024 over non-annotated frames, mean [95% CI] over "
          "the 3 seeds": """
| AU sequence | AAM-TPS | LK | LK+TPS | AAM+dense | no registration (ref.) | similarity oracle (ref., GT) | AAM-TPS (paper) | LK (paper) |
|---|---|---|---|---|---|---|---|---|
| 1+2+4+5+20+25 | 1.4 [1.0, 1.8] | 3.2 [2.5, 3.8] | 3.7 [2.3, 5.1] | 1.3 [1.0, 1.7] | 17.5 [6.1, 28.8] | 4.2 [1.7, 6.8] | 18.6 | 43.1 |
| 20+23+25 | 1.3 [1.0, 1.6] | 2.6 [1.3, 4.0] | 2.8 [1.5, 4.2] | 1.2 [0.9, 1.4] | 10.3 [-16.3, 37.0] | 3.0 [-1.3, 7.4] | 53.8 | 63.8 |
| 9+10+25 | 1.4 [0.9, 1.9] | 3.6 [3.5, 3.7] | 4.1 [3.1, 5.2] | 1.3 [1.0, 1.5] | 14.8 [5.0, 24.6] | 3.9 [2.5, 5.4] | 25.4 | 41.7 |
| 18+25 | 2.0 [0.4, 3.6] | 3.8 [3.1, 4.4] | 4.2 [2.5, 5.9] | 1.7 [0.5, 3.0] | 21.6 [-2.6, 45.7] | 5.0 [0.8, 9.3] | 15.3 | 43.6 |
| 16+10+25 | 1.4 [1.1, 1.7] | 3.5 [2.2, 4.8] | 4.3 [2.1, 6.4] | 1.3 [1.0, 1.6] | 11.9 [10.2, 13.6] | 3.6 [1.5, 5.7] | 23.2 | 38.8 |
| 12+10 | 1.4 [0.6, 2.2] | 2.6 [1.8, 3.4] | 3.2 [1.3, 5.1] | 1.3 [0.6, 2.1] | 17.9 [4.9, 30.9] | 2.5 [0.8, 4.2] | 15.2 | 48.7 |
| 4+7+17+23 | 1.3 [1.3, 1.4] | 3.0 [2.4, 3.6] | 3.7 [1.7, 5.7] | 1.2 [1.1, 1.3] | 11.2 [6.5, 16.0] | 3.1 [2.3, 3.9] | 3.4 | 28.5 |
| 1+4+15 | 1.5 [0.2, 2.8] | 2.5 [1.3, 3.7] | 3.2 [-0.6, 7.0] | 1.3 [0.3, 2.4] | 12.5 [6.9, 18.2] | 3.7 [0.3, 7.1] | 2.3 | 26.2 |
""",
          "calibration (median over the 8 rows vs the paper's median; target ratio [0.5, 2])": """
| method | median ours px | median paper px | ratio |
|---|---|---|---|
| AAM-TPS | 1.40 | 16.95 | 0.08 |
| LK | 3.09 | 42.40 | 0.07 |
""",
          "order": """
| AAM-TPS < LK rows | significant (paired t over seeds, p < 0.05) | rows |
|---|---|---|
| 8 | 8 | 8 |
""",
          "headline, mean [95% CI] over seeds": """
| method | landmark error px@1024 | dense mean mm |
|---|---|---|
| LK | 3.10 [2.78, 3.42] | 1.54 [1.24, 1.83] |
| LK+TPS | 3.66 [3.25, 4.06] | 1.78 [1.34, 2.22] |
| AAM-TPS | 1.47 [1.13, 1.81] | 2.25 [1.86, 2.64] |
| AAM+flow | (AAM-TPS's landmarks) | 1.85 [1.55, 2.16] |
| AAM+dense | 1.34 [1.10, 1.57] | 0.40 [0.39, 0.41] |
| no registration (ref.) | 14.7 [12.7, 16.7] | 3.80 [3.37, 4.23] |
| similarity oracle (ref.) | 3.64 [3.03, 4.26] | 1.52 [1.38, 1.67] |
""",
          "time (s)": """
| synth | ingest | rasterise | lk | lk_tps | aam_tps | aam_flow | aam_dense | evaluate | total |
|---|---|---|---|---|---|---|---|---|---|
| 147 | 46 | 42 | 105 | 52 | 58 | 81 | 205 | 128 | 870 |
"""})

entry("table2_methods", "nice -n 10 python benchmarks/bench_table2.py --out /tmp/t2_13 --seeds 3 "
      "--resolution 256x320 --frames 30 --vertices 8000 --frame-step 3 --workers 2", "2026-12-15",
      "the run of `table2`; recomputed by hand from its per-seed table2.csv and "
      "dense_per_sequence.csv (bench_table2.py does not print this table; "
      "bench_registration_methods.py does, for its own run); p: paired t over seeds of "
      "aam_dense against the runner-up on that measure (aam_flow's landmarks are the AAM's, "
      "not counted as a landmark runner-up); measured before the compact warp storage", {"": """
| Table-2 row | measure | lk | lk_tps | aam_tps | aam_flow | aam_dense | aam_dense best? (p vs runner-up) |
|---|---|---|---|---|---|---|---|
| 1+2+4+5+20+25 | landmark px@1024 | 3.19 [2.54, 3.83] | 3.72 [2.32, 5.11] | 1.42 [0.99, 1.85] | 1.42 [0.99, 1.85] | 1.35 [0.96, 1.73] | yes (vs aam_tps, p=0.179) |
| 1+2+4+5+20+25 | dense mm | 1.91 [1.47, 2.35] | 2.06 [0.86, 3.27] | 2.95 [1.74, 4.15] | 2.42 [1.37, 3.48] | 0.53 [0.43, 0.62] | yes (vs lk, p=0.008) |
| 20+23+25 | landmark px@1024 | 2.64 [1.27, 4.01] | 2.84 [1.46, 4.21] | 1.26 [0.97, 1.55] | 1.26 [0.97, 1.55] | 1.18 [0.94, 1.42] | yes (vs aam_tps, p=0.029) |
| 20+23+25 | dense mm | 2.04 [-0.96, 5.03] | 2.21 [-0.64, 5.05] | 2.33 [1.14, 3.51] | 1.87 [1.07, 2.66] | 0.37 [0.19, 0.55] | yes (vs aam_flow, p=0.009) |
| 9+10+25 | landmark px@1024 | 3.57 [3.45, 3.69] | 4.14 [3.10, 5.18] | 1.38 [0.88, 1.89] | 1.38 [0.88, 1.89] | 1.27 [1.02, 1.52] | yes (vs aam_tps, p=0.219) |
| 9+10+25 | dense mm | 1.22 [0.49, 1.95] | 1.59 [0.51, 2.67] | 1.49 [0.74, 2.25] | 1.17 [0.53, 1.82] | 0.33 [0.22, 0.45] | yes (vs aam_flow, p=0.021) |
| 18+25 | landmark px@1024 | 3.75 [3.10, 4.41] | 4.17 [2.46, 5.87] | 2.00 [0.39, 3.61] | 2.00 [0.39, 3.61] | 1.73 [0.49, 2.98] | yes (vs aam_tps, p=0.089) |
| 18+25 | dense mm | 1.46 [0.53, 2.39] | 2.22 [1.60, 2.84] | 2.73 [2.03, 3.43] | 2.40 [1.78, 3.03] | 0.41 [0.29, 0.54] | yes (vs lk, p=0.042) |
| 16+10+25 | landmark px@1024 | 3.53 [2.24, 4.82] | 4.25 [2.06, 6.44] | 1.38 [1.06, 1.71] | 1.38 [1.06, 1.71] | 1.30 [1.01, 1.59] | yes (vs aam_tps, p=0.080) |
| 16+10+25 | dense mm | 1.23 [0.21, 2.26] | 1.53 [0.73, 2.33] | 1.71 [0.52, 2.89] | 1.36 [0.58, 2.15] | 0.33 [0.24, 0.42] | yes (vs lk, p=0.061) |
| 12+10 | landmark px@1024 | 2.62 [1.84, 3.41] | 3.24 [1.35, 5.13] | 1.44 [0.64, 2.24] | 1.44 [0.64, 2.24] | 1.33 [0.56, 2.09] | yes (vs aam_tps, p=0.100) |
| 12+10 | dense mm | 1.52 [1.35, 1.69] | 1.44 [0.79, 2.09] | 2.27 [0.32, 4.22] | 1.95 [0.01, 3.89] | 0.38 [0.21, 0.54] | yes (vs lk_tps, p=0.014) |
| 4+7+17+23 | landmark px@1024 | 2.99 [2.39, 3.58] | 3.72 [1.71, 5.74] | 1.33 [1.26, 1.41] | 1.33 [1.26, 1.41] | 1.19 [1.07, 1.31] | yes (vs aam_tps, p=0.006) |
| 4+7+17+23 | dense mm | 1.29 [0.15, 2.44] | 1.52 [0.76, 2.28] | 2.10 [0.95, 3.25] | 1.82 [0.88, 2.76] | 0.39 [0.25, 0.54] | yes (vs lk, p=0.076) |
| 1+4+15 | landmark px@1024 | 2.49 [1.29, 3.68] | 3.20 [-0.60, 7.00] | 1.54 [0.24, 2.84] | 1.54 [0.24, 2.84] | 1.35 [0.28, 2.42] | yes (vs aam_tps, p=0.072) |
| 1+4+15 | dense mm | 1.59 [0.85, 2.33] | 1.66 [1.17, 2.15] | 2.44 [1.40, 3.47] | 1.79 [0.67, 2.92] | 0.48 [0.45, 0.52] | yes (vs lk, p=0.023) |
"""})

entry("table2_ablation", "nice -n 10 python benchmarks/bench_table2.py --ablate --out /tmp/abl13 "
      "--resolution 256x320 --frames 30 --vertices 8000 --frame-step 3 --workers 2", "2026-12-15",
      "table2 preset, seed 0, one corpus per variant, Step 2 by LK, LK+TPS and AAM-TPS; median "
      "over the 8 Table-2 rows, px@1024, annotated frames excluded; 1966 s for the 9 variants "
      "on the 2 shared cores, load 7-9", {"": """
| variant | AAM-TPS | LK | LK+TPS | no registration (ref.) | similarity oracle (ref.) | AAM < LK rows | non-rigid | rigid | outside span |
|---|---|---|---|---|---|---|---|---|---|
| paper | 1.41 | 2.96 | 3.55 | 13.14 | 3.64 | 8/8 | 3.57 | 12.17 | 0.025 |
| paper-no-timing | 1.47 | 3.27 | 4.13 | 20.95 | 4.07 | 8/8 | 4.00 | 20.14 | 0.019 |
| paper-no-amplitudes | 1.43 | 2.95 | 3.52 | 13.24 | 3.40 | 8/8 | 3.34 | 12.56 | 0.026 |
| paper-no-occlusion | 1.38 | 3.11 | 3.81 | 13.16 | 3.64 | 8/8 | 3.57 | 12.19 | 0.025 |
| paper-no-specular+seam | 1.38 | 2.93 | 3.52 | 13.14 | 3.64 | 8/8 | 3.57 | 12.17 | 0.025 |
| paper-no-blinks | 1.36 | 2.88 | 3.40 | 12.95 | 3.39 | 8/8 | 3.34 | 11.96 | 0.010 |
| paper-no-annotator_frames | 1.29 | 2.96 | 3.52 | 13.05 | 3.56 | 8/8 | 3.57 | 12.17 | 0.027 |
| easy | 1.22 | 3.01 | 3.26 | 13.89 | 3.00 | 8/8 | 2.96 | 13.35 | 0.007 |
| hard | 1.56 | 3.29 | 4.03 | 23.35 | 5.11 | 7/8 | 4.99 | 21.92 | 0.055 |
"""})

entry("groundtruth_steps", "nice -n 10 python benchmarks/bench_groundtruth_steps.py "
      "bench-methods/seed0/store bench-methods/seed1/store bench-methods/seed2/store",
      "2026-12-15",
      "on the seed stores of `bench_registration_methods.py --seeds 0,1,2 --rows 256 --frames "
      "24` made before the corpus's brow, lip-corner and blink constants changed (table2 "
      "preset, paper difficulty, 256x320, 24 frames); aam_dense; mean [95% t] over the 3 "
      "stores", {"": """
| step | measure | relation | refine=none | refine=dense |
|---|---|---|---|---|
| 3 | dense inside hull, all frames (mm) | cross | 1.410 [-0.957, 3.776] | 1.411 [-0.786, 3.608] |
| 3 | dense outside hull, all frames (mm) | cross | 4.671 [2.966, 6.375] | 4.763 [3.507, 6.018] |
| 3 | dense inside hull, neutral frames (mm) | cross | 1.405 [-1.000, 3.810] | 1.403 [-0.842, 3.648] |
| 3 | dense outside hull, neutral frames (mm) | cross | 4.692 [3.007, 6.378] | 4.769 [3.516, 6.023] |
| 3 | dense inside hull, all frames (mm) | within | 0.995 [-0.984, 2.974] | 0.708 [0.023, 1.393] |
| 3 | dense outside hull, all frames (mm) | within | 3.439 [0.040, 6.838] | 0.699 [0.296, 1.101] |
| 3 | dense inside hull, neutral frames (mm) | within | 1.014 [-0.945, 2.972] | 0.715 [-0.014, 1.443] |
| 3 | dense outside hull, neutral frames (mm) | within | 3.434 [0.027, 6.842] | 0.600 [0.104, 1.097] |
| 4 | sampled-mesh vertex error (mm) | cross | 4.186 [2.226, 6.146] | 4.252 [2.797, 5.707] |
| 4 | sampled-mesh vertex error (mm) | within | 1.956 [0.183, 3.728] | 0.810 [0.478, 1.142] |
| 5 | pose rotation error (deg) | all | 0.107 [0.068, 0.146] | 0.102 [0.065, 0.140] |
| 5 | pose error on the face (mm) | all | 0.215 [-0.006, 0.436] | 0.212 [-0.030, 0.454] |
| 6 | LOSO generalisation vs GT, k=16 (mm) | held-out subject | 4.116 [2.553, 5.680] | 4.116 [3.349, 4.883] |
| 6 | specificity vs GT, k=16 (mm) | all | 3.730 [2.433, 5.026] | 3.680 [2.907, 4.454] |
"""})

entry("warp_codec", "python benchmarks/bench_warp_codec.py STORE", "2026-12-15",
      "STORE = d3dfacs synth --preset small --n-subjects 1 --max-sequences 2 --frames 12 "
      "--difficulty paper, ingested, every method and register_global run by the code of the "
      "previous (full-warp) layout; 512x640, 4 frames per sequence; errors over the covered "
      "pixels; KB/frame in blosc-zstd-3 with bit shuffle, the codec of the time", {"": """
| step | factor px | coarse max px | coarse p99.9 px | max px (with residual) | residual % | KB/frame |
|---|---|---|---|---|---|---|
| aam_dense | 3 | 1.184 | 0.285 | 0.0625 | 2.72 | 58.6 |
| aam_dense | 5 | 1.237 | 0.391 | 0.0625 | 4.46 | 46.1 |
| aam_dense | 7 | 1.429 | 0.460 | 0.0625 | 6.45 | 48.5 |
| aam_dense | 9 | 1.987 | 0.498 | 0.0625 | 8.39 | 46.5 |
| aam_dense | 11 | 3.132 | 0.741 | 0.0625 | 10.98 | 51.1 |
| aam_dense | 15 | 3.857 | 0.991 | 0.0625 | 15.14 | 59.0 |
| aam_flow | 3 | 1.204 | 0.078 | 0.0625 | 1.06 | 43.3 |
| aam_flow | 5 | 1.316 | 0.153 | 0.0625 | 1.97 | 27.0 |
| aam_flow | 7 | 1.389 | 0.227 | 0.0625 | 3.28 | 28.3 |
| aam_flow | 9 | 1.941 | 0.239 | 0.0625 | 4.66 | 24.2 |
| aam_flow | 11 | 3.256 | 0.726 | 0.0625 | 6.55 | 27.7 |
| aam_flow | 15 | 3.884 | 0.998 | 0.0625 | 10.83 | 35.6 |
| aam_tps | 3 | 1.311 | 0.060 | 0.0625 | 0.22 | 34.4 |
| aam_tps | 5 | 1.400 | 0.126 | 0.0625 | 0.51 | 17.5 |
| aam_tps | 7 | 1.430 | 0.207 | 0.0625 | 0.92 | 16.8 |
| aam_tps | 9 | 2.128 | 0.214 | 0.0625 | 1.33 | 10.2 |
| aam_tps | 11 | 3.286 | 0.732 | 0.0625 | 2.05 | 10.8 |
| aam_tps | 15 | 3.964 | 1.014 | 0.0625 | 3.56 | 13.6 |
| global_aam_dense | 3 | 3.043 | 0.571 | 0.0625 | 5.12 | 94.2 |
| global_aam_dense | 5 | 3.156 | 0.773 | 0.0625 | 8.18 | 76.3 |
| global_aam_dense | 7 | 3.361 | 0.898 | 0.0625 | 11.49 | 80.3 |
| global_aam_dense | 9 | 3.537 | 1.098 | 0.0625 | 15.04 | 79.1 |
| global_aam_dense | 11 | 3.337 | 1.256 | 0.0625 | 18.49 | 85.5 |
| global_aam_dense | 15 | 4.048 | 1.456 | 0.0625 | 25.23 | 98.8 |
| global_aam_tps | 3 | 3.046 | 0.475 | 0.0625 | 3.03 | 76.2 |
| global_aam_tps | 5 | 3.167 | 0.720 | 0.0625 | 5.02 | 55.4 |
| global_aam_tps | 7 | 3.386 | 0.823 | 0.0625 | 7.53 | 58.2 |
| global_aam_tps | 9 | 3.512 | 1.035 | 0.0625 | 10.28 | 54.1 |
| global_aam_tps | 11 | 3.347 | 1.222 | 0.0625 | 12.70 | 58.1 |
| global_aam_tps | 15 | 4.048 | 1.441 | 0.0625 | 18.00 | 68.5 |
| lk | 3 | 1.837 | 0.303 | 0.0625 | 1.53 | 33.5 |
| lk | 5 | 2.339 | 0.681 | 0.0625 | 4.50 | 33.7 |
| lk | 7 | 4.770 | 1.249 | 0.0625 | 9.17 | 49.0 |
| lk | 9 | 4.776 | 1.789 | 0.0625 | 13.90 | 62.7 |
| lk | 11 | 4.540 | 2.071 | 0.0625 | 19.32 | 77.3 |
| lk | 15 | 6.424 | 2.847 | 0.0625 | 28.68 | 99.4 |
| lk_tps | 3 | 0.557 | 0.047 | 0.0625 | 0.03 | 32.5 |
| lk_tps | 5 | 0.558 | 0.085 | 0.0625 | 0.08 | 15.2 |
| lk_tps | 7 | 0.920 | 0.158 | 0.0625 | 0.24 | 13.8 |
| lk_tps | 9 | 0.944 | 0.198 | 0.0625 | 0.45 | 7.9 |
| lk_tps | 11 | 1.427 | 0.343 | 0.0625 | 0.94 | 8.8 |
| lk_tps | 15 | 1.902 | 0.616 | 0.0625 | 2.35 | 11.7 |
"""})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     epilog="example: python benchmarks/_transcribed.py table2")
    parser.add_argument("names", nargs="*", help=f"default all: {', '.join(ENTRIES)}")
    parser.add_argument("--results-dir", default=str(RESULTS_DIR))
    args = parser.parse_args(argv)
    for name in args.names or ENTRIES:
        item = ENTRIES[name]
        existing = Path(args.results_dir) / f"{name}.json"
        if existing.exists() and not json.loads(existing.read_text()).get("transcribed"):
            print(f"{name}: kept the measured {existing} (not replaced by the transcription)")
            continue
        write_result(name, {title: rows_from_markdown(text) for title, text in item["tables"].items()},
                     command=item["command"], measured=item["measured"],
                     meta={"conditions": item["note"]}, results_dir=args.results_dir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
