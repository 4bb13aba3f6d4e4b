"""What a run did, per sequence: the :class:`RunReport` and how a task's result enters it."""
from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

from ..names import BLOCKED, DONE, FAILED


@dataclass
class RunReport:
    """What a run did, per sequence."""

    transform: str
    selected: int = 0
    up_to_date: list[str] = field(default_factory=list)
    computed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: dict[str, str] = field(default_factory=dict)
    frames: int = 0
    seconds: float = 0.0
    #: Where the tasks ran and why (:meth:`d3dfacs.runtime.parallel.Choice.describe`).
    executor: str = ""

    def table(self) -> pd.DataFrame:
        rows = ([(s, "up to date", "") for s in self.up_to_date]
                + [(s, "computed", "") for s in self.computed]
                + [(s, FAILED, e) for s, e in self.failed.items()]
                + [(s, BLOCKED, e) for s, e in self.blocked.items()])
        return pd.DataFrame(rows, columns=["sequence_id", "outcome", "detail"])

    def summary_line(self) -> str:
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        return (f"{self.transform}: {self.selected} selected, {len(self.computed)} computed, "
                f"{len(self.up_to_date)} up to date, {len(self.failed)} failed, "
                f"{len(self.blocked)} blocked; {self.frames} frames in "
                f"{self.seconds:.1f} s ({rate:.1f} frames/s)"
                + (f"; ran {self.executor}" if self.executor else ""))


def record(report: RunReport, result) -> None:
    if result.status == DONE:
        report.computed.append(result.sequence_id)
        report.frames += int(result.summary.get("n_frames", 0))
    else:
        report.failed[result.sequence_id] = result.error.splitlines()[0] if result.error else FAILED
