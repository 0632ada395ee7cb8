"""Exceptions raised by the analysis package."""

from __future__ import annotations


class AnalysisError(ValueError):
    """The runs given cannot be analysed the way asked (missing variable, no data in a window,
    runs that cannot be combined, ...). The message is one sentence meant for the user."""
