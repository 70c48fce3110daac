"""Judging and showing runs: the scenario checks, the teleop timelines scenarios are written in,
and the plots (docs/operating.md, scenarios; docs/design.md §6)."""

from whleaper.analysis.scenario import Check, Run, parse_checks
from whleaper.analysis.timeline import Entry, Timeline, load_timeline, parse_timeline

__all__ = ["Check", "Entry", "Run", "Timeline", "load_timeline", "parse_checks", "parse_timeline"]
