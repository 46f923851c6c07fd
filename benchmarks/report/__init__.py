"""The benchmark's report, in three parts: :mod:`.summary` (numbers), :mod:`.plots` (pictures), :mod:`.markdown`
(``report.md``, ``results.json``)."""

from .markdown import write_report
from .plots import plot_all, record_rollouts
from .summary import honesty_notes, separated_pairs, summarize, summary_train_minutes, wilson_interval

__all__ = [
    "honesty_notes",
    "plot_all",
    "record_rollouts",
    "separated_pairs",
    "summarize",
    "summary_train_minutes",
    "wilson_interval",
    "write_report",
]
