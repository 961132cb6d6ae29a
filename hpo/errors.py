"""The study's errors, a leaf every ``hpo`` module can import: nothing here imports ``hpo``."""

from __future__ import annotations


class StudyError(ValueError):
    """A study that cannot be opened or does not match the request: nothing was changed."""
