"""The robustness sweep: what non-ideal robots cost the map, with and without the robots' photometric step.

For each world (env, imagery, seed), layout (the robots' parts disjoint or overlapping: data/paths.py), navigation
drift level and camera variant (camera mismatch, a share of low-resolution cameras) the world is rendered once
(data/cameras.py), every robot trained once per photometric setting (cached runs; with the team camera calibration,
on by default, again on corrected frames: eval/cameracal.py), and the recommended method (the flow-back) over the
whole team and the single robot are scored against the true ground truth, where the team believes each cell is.
Each row keeps the offsets the calibration subtracted. The command: eval/tools/robustness.py.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from data.cameras import CAMERA_PRESETS, CameraSpread, DriftConfig
from data.make_world import make_dataset
from data.paths import PathConfig
from data.render import RenderConfig
from data.world import WorldConfig
from eval.experiment import ExperimentConfig, check_colour_bins, team_inputs
from eval.figures import plot_ami_vs_drift
from eval.groundtruth import ground_truth_for
from eval.matching import FusionConfig
from eval.methods import FLOWBACK
from eval.protocol import ProtocolConfig, score_method
from eval.runcache import RunConfig, train_dataset
from models.photometric import PhotometricConfig

_LOW_RES = CameraSpread(low_res_share=0.25, low_res_scale=0.5)   # a quarter of the team at half resolution
VARIANTS = {"none": CameraSpread(), "mild": CAMERA_PRESETS["mild"], "strong": CAMERA_PRESETS["strong"],
            "lowres": _LOW_RES, "strong+lowres": replace(CAMERA_PRESETS["strong"], low_res_share=0.25)}


@dataclass(frozen=True)
class World:
    env: int
    seed: int
    imagery: str = "sim"

    @property
    def name(self) -> str:
        return f"env{self.env}-{'' if self.imagery == 'sim' else self.imagery + '-'}small-seed{self.seed}"


@dataclass(frozen=True)
class SweepConfig:
    variants: tuple[str, ...] = ("none", "mild", "strong", "lowres", "strong+lowres")
    drift_pct: tuple[float, ...] = (0.0,)        # navigation drift levels, % of distance (a row each)
    overlap: tuple[float, ...] = (0.0,)          # layouts: PathConfig.overlap of the robots' parts (a row each)
    photometric: tuple[str, ...] = ("none", "white-balance")   # the robots' photometric modes compared
    frames: int = 70                             # frames per robot of each rendered world (the small preset's)
    working_width: int = -1                      # -1: the team's lowest camera width where it has low-res cameras
    single: bool = True                          # also train and score the single-robot baseline
    runs: RunConfig = field(default_factory=RunConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)   # e.g. --set fusion.shared_cell_vote=true

    def __post_init__(self):
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad:
            raise ValueError(f"unknown variants {bad}; known: {', '.join(VARIANTS)}")
        for m in self.photometric:
            PhotometricConfig(mode=m)   # an unknown mode fails here, before any rendering
        for k in ("drift_pct", "overlap"):   # one number is a sweep of one
            v = getattr(self, k)
            object.__setattr__(self, k, tuple(float(x) for x in (v if isinstance(v, (tuple, list)) else (v,))))
        for d in self.drift_pct:
            if not 0.0 <= d <= 50.0:
                raise ValueError(f"drift must be in [0, 50] % of the distance, got {d:g}")
        for o in self.overlap:
            PathConfig(overlap=o)       # out of range fails here


def variant_world(world: World, variant: str, drift_pct: float, overlap: float = 0.0) -> WorldConfig:
    return WorldConfig(env=world.env, preset="small", seed=world.seed, imagery=world.imagery,
                       cameras=VARIANTS[variant], drift=DriftConfig.percent(drift_pct),
                       paths=PathConfig(overlap=overlap))


def _ensure_variant(world: World, variant: str, drift_pct: float, root: Path, frames: int = 70,
                    overlap: float = 0.0) -> Path:
    """The world rendered with this variant's cameras, drift and layout (once; an ideal one is the demo's world)."""
    tag = "" if variant == "none" and drift_pct == 0 else f"-{variant}" + (f"-drift{drift_pct:g}" if drift_pct else "")
    tag += f"-overlap{overlap:g}" if overlap else ""
    out = root / f"{world.name}{'' if frames == 70 else f'-f{frames}'}{tag}"
    if not (out / "dataset.json").is_file():
        make_dataset(variant_world(world, variant, drift_pct, overlap), out, frames=frames, quiet=True)
    return out


def photometric_for(mode: str, spread: CameraSpread, width: int, cfg: SweepConfig) -> PhotometricConfig:
    """The robots' step: the mode, and the team's common detail where some cameras have less (-1: their width)."""
    ww = cfg.working_width
    if ww < 0:
        ww = round(width * spread.low_res_scale) if spread.low_res_share > 0 and mode != "none" else 0
    return replace(cfg.runs.robot.photometric, mode=mode, working_width=ww)


def score_variant(dataset: Path, photometric: PhotometricConfig, runs: RunConfig,
                  progress: Callable[[str], None], single: bool = True, fusion: FusionConfig = FusionConfig()) -> dict:
    """{"flowback": AMI of the whole team's fused map, "single": the single robot's AMI (None: not run),
    "camera_offsets": stream → the log colour offsets the team calibration subtracted (empty: none)}."""
    cfg = ExperimentConfig(ProtocolConfig(trials=1, methods=(FLOWBACK,), fusion=fusion),
                           replace(runs, robot=replace(runs.robot, photometric=photometric)))
    check_colour_bins(cfg)
    trained = train_dataset(dataset, cfg.runs, progress, with_single=single)
    gt = ground_truth_for(dataset, trained, cfg.runs, progress)
    team = team_inputs(trained, cfg)
    fusion = cfg.protocol.fusion
    return {FLOWBACK: score_method(team, sorted(team.final), FLOWBACK, gt, fusion),
            "single": score_method(team, [], "single", gt, fusion) if single else None,
            "camera_offsets": trained.camera_offsets}


def run_sweep(worlds: list[World], cfg: SweepConfig, datasets: Path, out: Path,
              progress: Callable[[str], None] = print) -> dict:
    """results.json's rows {world, variant, overlap, drift_pct, photometric, flowback, single, camera_offsets};
    written after every row (resumable); then OUT/table.md and OUT/ami_vs_drift.png."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    rows = json.loads(path.read_text())["rows"] if path.is_file() else []
    done = {_row_key(r) for r in rows}
    for w, ov, d, v in ((w, ov, d, v) for w in worlds for ov in cfg.overlap for d in cfg.drift_pct
                        for v in cfg.variants):
        ds = _ensure_variant(w, v, d, datasets, cfg.frames, ov)
        for mode in cfg.photometric:
            row = {"world": w.name, "frames": cfg.frames, "variant": v, "overlap": ov, "drift_pct": d,
                   "photometric": mode}
            if _row_key(row) in done:
                continue
            pcfg = photometric_for(mode, VARIANTS[v], RenderConfig().width, cfg)   # make_dataset's camera
            progress(f"{w.name} {v} overlap {ov:g} drift {d:g} %: photometric {mode} "
                     f"(working width {pcfg.working_width or 'native'})")
            rows.append({**row, "working_width": pcfg.working_width,
                         **score_variant(ds, pcfg, cfg.runs, progress, cfg.single, cfg.fusion)})
            path.write_text(json.dumps({"rows": rows}, indent=1))
    (out / "table.md").write_text(table(rows))
    plot_ami_vs_drift(rows, out / "ami_vs_drift.png")
    return {"rows": rows}


def _row_key(r: dict) -> tuple:
    """A row's settings (rows written before the layout knob have the disjoint layout)."""
    return r["world"], r["frames"], r["variant"], r.get("overlap", 0.0), r["photometric"], r["drift_pct"]


def table(rows: list[dict]) -> str:
    """Markdown: one line per world × variant × overlap × drift, the flow-back and the single robot per photometric
    mode."""
    modes = list(dict.fromkeys(r["photometric"] for r in rows))
    keys = list(dict.fromkeys((r["world"], r["variant"], r.get("overlap", 0.0), r["drift_pct"]) for r in rows))
    by = {(r["world"], r["variant"], r.get("overlap", 0.0), r["drift_pct"], r["photometric"]): r for r in rows}
    head = ["world", "cameras", "overlap", "drift %"] + [f"{FLOWBACK}, {m}" for m in modes] + \
        [f"single, {m}" for m in modes]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k in keys:
        cells = [by.get((*k, m), {}).get(col) for col in (FLOWBACK, "single") for m in modes]
        lines.append("| " + " | ".join([k[0], k[1], f"{k[2]:g}", f"{k[3]:g}"] +
                                       ["—" if c is None else f"{c:.3f}" for c in cells]) + " |")
    return "\n".join(lines) + "\n"
