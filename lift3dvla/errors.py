"""Error messages shared by every layer (imports nothing of the package)."""

from __future__ import annotations


def first_line(message: object) -> str:
    """The first non-empty line of an error or message; an error without one gives its type's name."""
    lines = [line.strip() for line in str(message).splitlines() if line.strip()]
    if lines:
        return lines[0]
    return type(message).__name__ if isinstance(message, BaseException) else ""
