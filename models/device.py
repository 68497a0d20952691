"""Where a stage's tensors live: one setting, "auto" | "cpu" | "cuda" | "cuda:N", resolved by one function.

"auto" is the GPU where torch sees one and the CPU elsewhere, so a machine without a GPU computes exactly what it
did before the setting existed (docs/decisions/device.md).
"""
from __future__ import annotations

import functools
import re

import torch

_DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
_FORM = re.compile(r"auto|cpu|cuda(:\d+)?")


def check_device_setting(setting, name: str = "device") -> str:
    """The setting itself, if it is one of the forms (checked where a config is built; whether the machine has
    that device is asked only when the work starts, so a GPU run's config still loads on any machine)."""
    if not isinstance(setting, str) or not _FORM.fullmatch(setting):
        raise ValueError(f"{name} must be {_DEVICE_CHOICES}, got {setting!r}")
    return setting


def resolve_device(setting: str, name: str = "device") -> torch.device:
    """The torch.device a setting names on this machine; a GPU the machine lacks is a ValueError naming the
    setting."""
    check_device_setting(setting, name)
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(setting)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "no CUDA"
            raise ValueError(f"{name}={setting}: torch sees no CUDA GPU on this machine (torch {torch.__version__}, "
                             f"built with {build}); set {name}=auto or {name}=cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{name}={setting}: this machine has {torch.cuda.device_count()} CUDA GPU(s), "
                             f"numbered from 0")
    return dev



def resolve_devices(cfg, settings) -> dict[str, torch.device]:
    """Every dotted device setting of a config (e.g. "runs.robot.device") resolved, before the work they are for
    starts: the first one this machine lacks is the ValueError."""
    return {s: resolve_device(functools.reduce(getattr, s.split("."), cfg), s) for s in settings}
