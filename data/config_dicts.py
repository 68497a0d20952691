"""Config dataclasses from JSON objects and from command-line overrides: one strict rule for every stage (a typo
in a config is an error), used by every CLI (`--set model.num_topics=8`)."""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict, fields, is_dataclass, replace
from pathlib import Path
from typing import Sequence


def _known_fields(cls, d, what: str) -> dict:
    """`d` as keyword arguments of dataclass `cls`; ValueError if it is not an object or names a field `cls` lacks."""
    if not isinstance(d, dict):
        raise ValueError(f"{what} settings must be an object, got {type(d).__name__}")
    unknown = set(d) - set(cls.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown {what} keys {sorted(unknown)}")
    return dict(d)


def _parse_value(text: str):
    """A JSON literal (8, 0.5, true, null, [1, 2], {"a": 1}); anything else is the plain string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def config_from_dict(cls, d, what: str):
    """A config dataclass from a JSON object: its defaults with the object's settings, nested objects into nested
    configs, every value checked against the type of the default it replaces, unknown keys refused."""
    return _coerce(cls(), _known_fields(cls, d, what), what)


def _coerce(current, value, key: str):
    """`value` in the type of the setting it replaces (a nested config from an object, its fields checked)."""
    if is_dataclass(current):
        if not isinstance(value, dict):
            raise ValueError(f"{key}: expected an object of {type(current).__name__} settings, got {value!r}")
        _known_fields(type(current), value, key.rsplit(".", 1)[-1])
        # one replace for the whole object: its checks see the final combination, not each step
        return replace(current, **{k: _coerce(getattr(current, k), v, f"{key}.{k}") for k, v in value.items()})
    if current is None or value is None:
        return value
    if isinstance(current, bool) or isinstance(value, bool):
        if not (isinstance(current, bool) and isinstance(value, bool)):
            raise ValueError(f"{key}: expected {type(current).__name__}, got {value!r}")
        return value
    if isinstance(current, float) and isinstance(value, int):
        return float(value)
    if isinstance(current, Path):
        return Path(value)
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if not isinstance(value, type(current)):
        raise ValueError(f"{key}: expected {type(current).__name__}, got {value!r}")
    return value


def _set_path(cfg, path: Sequence[str], value, key: str):
    """cfg with the setting at `path` replaced (nested configs rebuilt, never mutated; their checks run again)."""
    if not is_dataclass(cfg):
        raise ValueError(f"{key}: {type(cfg).__name__} has no settings")
    names = [f.name for f in fields(cfg)]
    if path[0] not in names:
        raise ValueError(f"unknown setting {key!r}: {type(cfg).__name__} has {', '.join(names)}")
    current = getattr(cfg, path[0])
    new = _set_path(current, path[1:], value, key) if len(path) > 1 else _coerce(current, value, key)
    return replace(cfg, **{path[0]: new})


def apply_overrides(cfg, assignments: Sequence[str]):
    """cfg with every 'a.b.c=value' applied in order (value parsed by `_parse_value`)."""
    for a in assignments:
        key, sep, text = a.partition("=")
        if not sep or not key:
            raise ValueError(f"override {a!r} is not key=value (e.g. model.num_topics=8)")
        cfg = _set_path(cfg, key.strip().split("."), _parse_value(text.strip()), key.strip())
    return cfg


def config_json(cfg) -> str:
    """The full config as JSON (what a CLI writes beside its output)."""
    return json.dumps(asdict(cfg), indent=1, sort_keys=True, default=str)


def add_set_argument(ap, what: str, example: str) -> None:
    """Every CLI's `--set KEY=VALUE` (dotted, repeatable) over its stage's config dataclass `what`."""
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help=f"override a {what} setting, dotted, repeatable (e.g. {example})")


def add_device_argument(ap, settings: Sequence[str]) -> None:
    """`--device D`: the same as `--set S=D` for each of `settings` (the stage configs' device fields), in its
    place among the --set arguments (a later one wins)."""
    class SetDevices(argparse.Action):
        def __call__(self, parser, namespace, value, option_string=None):
            namespace.set = list(getattr(namespace, "set", None) or []) + [f"{s}={value}" for s in settings]

    ap.add_argument("--device", action=SetDevices, metavar="DEVICE",
                    help="where the tensors live: auto (the GPU where torch sees one, else the CPU; the default), "
                         f"cpu, cuda or cuda:N; sets {', '.join(settings)}")


def overridden(ap, cfg, assignments: Sequence[str]):
    """cfg with the --set assignments applied; a bad one is the parser's usage error (exit 2), not a traceback."""
    try:
        return apply_overrides(cfg, assignments)
    except ValueError as e:
        ap.error(str(e))
