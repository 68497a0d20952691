"""Picture of an environment: class map with the 12 robot paths, and a few rendered frames (RGB, depth, labels).

    python data/preview.py --env 1 --preset paper --out docs/img/env1.png
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from data.paths import team_plan
from data.render import Renderer
from data.world import WorldConfig, make_world

_PALETTE = np.array([[230, 215, 170], [190, 180, 150], [105, 100, 95], [200, 200, 205], [60, 150, 60],
                    [140, 120, 40], [220, 160, 60], [200, 90, 80], [150, 100, 170], [240, 130, 170]], np.float32) / 255


def _label_image(labels: np.ndarray) -> np.ndarray:
    img = np.zeros(labels.shape + (3,), np.float32)
    ok = labels >= 0
    img[ok] = _PALETTE[labels[ok] % len(_PALETTE)]
    return img


def _draw_preview(env: int, preset: str, seed: int, out: Path, frames_shown: int = 3, imagery: str = "sim") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    world = make_world(WorldConfig(env=env, preset=preset, seed=seed, imagery=imagery))
    plans = team_plan(world, 12)
    renderer = Renderer(world)
    fig = plt.figure(figsize=(12, 6.2), dpi=72)
    ax = fig.add_axes([0.01, 0.08, 0.42, 0.85])
    step = max(1, world.class_map.shape[0] // 500)
    ax.imshow(_label_image(world.class_map[::step, ::step].astype(np.int32)), origin="lower",
              extent=(0, world.size, 0, world.size), interpolation="nearest")
    picks = [("r00", 0.3), ("r04", 0.5), ("r10", 0.7)][:frames_shown]
    for name, p in plans.items():
        xy = p.poses[:, :2, 3]
        ax.plot(xy[:, 0], xy[:, 1], "-", lw=0.6, color="k", alpha=0.7)
        ax.text(xy[0, 0], xy[0, 1], name, fontsize=6)
    for name, frac in picks:
        i = int(frac * (len(plans[name].poses) - 1))
        x, y = plans[name].poses[i, :2, 3]
        ax.plot([x], [y], "o", ms=6, mfc="none", mec="red", mew=1.5)
    ax.set_title(f"Env {env} ({imagery} imagery, {preset}, {world.size:.0f} m, seed {seed}): classes and 12 robot paths",
                 fontsize=9)
    ax.tick_params(labelsize=7)
    handles = [Patch(color=_PALETTE[k], label=n) for k, n in enumerate(world.class_names)]
    fig.legend(handles=handles, loc="lower left", ncol=5, fontsize=7, frameon=False, bbox_to_anchor=(0.01, 0.0))
    for r, (name, frac) in enumerate(picks):
        i = int(frac * (len(plans[name].poses) - 1))
        rgb, depth, labels = renderer.render(plans[name].poses[i], seed=i)
        for c, (img, title) in enumerate([(rgb, "RGB"), (depth, "depth (m)"), (_label_image(labels), "labels")]):
            a = fig.add_axes([0.45 + c * 0.185, 0.68 - r * 0.31, 0.18, 0.27])
            im = a.imshow(img, cmap="viridis" if c == 1 else None)
            if c == 1:
                cb = fig.colorbar(im, ax=a, fraction=0.04, pad=0.01)
                cb.ax.tick_params(labelsize=6)
            a.set_axis_off()
            a.set_title(f"{name} frame {i}: {title}", fontsize=7)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    print(f"wrote {out} ({out.stat().st_size // 1024} KB)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", type=int, choices=(1, 2), default=1)
    ap.add_argument("--preset", choices=("paper", "small"), default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--imagery", choices=("sim", "photo"), default="sim")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    _draw_preview(a.env, a.preset, a.seed, a.out, imagery=a.imagery)


if __name__ == "__main__":
    main()
