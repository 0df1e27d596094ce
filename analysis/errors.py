"""The one error class of the analyzers."""

from __future__ import annotations


class AnalysisError(ValueError):
    """A recording or an option that the analysis cannot work with (one clear line)."""
