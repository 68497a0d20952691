"""Loading an onboard export with torch alone: this file imports nothing of shoal, so a robot may copy it as is.

Two files carry the same module and the same `shoal.json`: the TorchScript file and its torch.export program
(`.pt2`, for the torch to come; models.export writes both).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

SCHEMA, META_FILE = "shoal-onboard/1", "shoal.json"   # metadata stored inside both archives

__all__ = ["SCHEMA", "META_FILE", "load_onboard"]


def load_onboard(path: str | Path, expect_vocab_hash: str | None = None):
    """(callable, metadata) of an exported file: a `.pt2` torch.export program, else TorchScript; refuses a file of
    another schema or vocabulary."""
    extra = {META_FILE: ""}
    if Path(path).suffix == ".pt2":
        mod = torch.export.load(str(path), extra_files=extra).module()
    else:
        mod = torch.jit.load(str(path), _extra_files=extra)
    if not extra[META_FILE]:
        raise ValueError(f"{path}: no {META_FILE} inside — not a shoal onboard export (or one older than {SCHEMA})")
    meta = json.loads(extra[META_FILE])
    if meta.get("schema") != SCHEMA:
        raise ValueError(f"{path}: schema {meta.get('schema')!r}, this shoal reads {SCHEMA!r}")
    if expect_vocab_hash is not None and meta["vocab_hash"] != expect_vocab_hash:
        raise ValueError(f"{path}: vocabulary {meta['vocab_hash']}, expected {expect_vocab_hash}")
    return mod, meta
