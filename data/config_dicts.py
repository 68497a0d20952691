"""Config dataclasses from JSON objects: one strict rule for every stage (a typo in a config is an error)."""
from __future__ import annotations


def known_fields(cls, d, what: str) -> dict:
    """`d` as keyword arguments of dataclass `cls`; ValueError if it is not an object or names a field `cls` lacks."""
    if not isinstance(d, dict):
        raise ValueError(f"{what} settings must be an object, got {type(d).__name__}")
    unknown = set(d) - set(cls.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown {what} keys {sorted(unknown)}")
    return dict(d)
