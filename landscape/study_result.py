"""What a study produced: each (variant, seed)'s analysis, as the report and the views read it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from analysis.run import RunAnalysis


@dataclass
class StudyRun:
    """One trained and analysed (variant, seed) of the study."""

    variant: str
    seed: int
    analysis: RunAnalysis


@dataclass
class StudyResult:
    out: Path
    runs: dict[str, list[StudyRun]]  # variant -> one per seed, in seed order
    episodes: int
    steps: int
    seeds: list[int]
    train_seconds: float
    analysis_seconds: float
