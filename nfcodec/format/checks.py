"""Checks of decoded msgpack values, shared by the record parsers of every version."""

from __future__ import annotations

from typing import Any, cast

from ..coding.checks import expect

__all__ = ["defined", "expect", "integer", "name_in", "record_map"]


def integer(body: dict, key: str, where: str, low: int, high: int) -> int:
    """``body[key]``, which must be an integer in [``low``, ``high``]."""
    value = body.get(key)
    if not (type(value) is int and low <= value <= high):
        expect(False, where, f"{key!r} an integer in [{low}, {high}], got {value!r}")
    return cast(int, value)


def defined(body: dict, key: str, value: int, meaning: str, where: str) -> int:
    """``body[key]``, which must be ``value``: the only one SPEC.md defines."""
    got = body.get(key)
    expect(type(got) is int and got == value, where,
           f"{key!r} {value} ({meaning}, the only field this format defines), got {got!r}")
    return value


def name_in(value: Any, names: Any) -> bool:
    """Whether ``value`` is one of the strings ``names`` (any other type is simply not)."""
    return isinstance(value, str) and value in names


def record_map(obj: Any, kind: str, keys: set[str], where: str) -> dict:
    """``obj`` as a record map of type ``kind`` holding at least ``keys`` (the header's form,
    and every record's in versions 1 and 2)."""
    expect(isinstance(obj, dict), where, f"a {kind} record map")
    expect(obj.get("type") == kind, where, f"a record of type {kind!r}, got {obj.get('type')!r}")
    missing = keys - set(obj)
    expect(not missing, where, f"fields {sorted(missing)} in the {kind} record")
    return obj
