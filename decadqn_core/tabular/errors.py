"""Errors raised while reading problem files: each names where and what was expected."""
from __future__ import annotations


class ProblemFileError(ValueError):
    """A problem file that cannot be used. `line` is 1-based, or None when the fault is not
    tied to one line (e.g. a distribution assembled from several lines)."""

    def __init__(self, message: str, line: int | None = None, source: str | None = None):
        self.message = message
        self.line = line
        self.source = source
        where = ", ".join(p for p in (source, f"line {line}" if line is not None else None) if p)
        super().__init__(f"{where}: {message}" if where else message)


class DpomdpSyntaxError(ProblemFileError):
    """A .dpomdp line that does not follow the MADP grammar (or names something undeclared)."""


class DpomdpProbabilityError(ProblemFileError):
    """A start, transition or observation distribution that is not a probability vector."""


class MatrixGameError(ProblemFileError):
    """A matrix-game YAML file without a usable rectangular `payoff` table."""
