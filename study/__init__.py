"""`landscape study`: the paper's experiment end to end - train, analyse, compare, report.

Trains every (variant, seed) of the study in one lockstep run (``agents``), analyses each recording
from its MCAP file alone (``analysis``), and writes ``study.rrd`` - one tab per variant with the
paper's figure set and a comparison tab (:mod:`study.views`) - and ``report.md``, which sets our
numbers beside what the paper reports (:mod:`study.report`). :mod:`study.run` orchestrates.
"""

from study.run import StudyResult, StudyRun, ViewerError, run_study

__all__ = ["StudyResult", "StudyRun", "ViewerError", "run_study"]
