"""The one check every parser of stored bytes makes: a condition, or a CorruptRecordError
saying where and what was expected."""

from __future__ import annotations

from ..errors import CorruptRecordError


def expect(cond: bool, where: str, what: str) -> None:
    """Raise :class:`CorruptRecordError` "``where``: expected ``what``" unless ``cond``."""
    if not cond:
        raise CorruptRecordError(f"{where}: expected {what}")
