"""`make demo`: build both small simulated worlds, run a reduced paper protocol end to end, print Table I.

    python eval/tools/demo.py [--trials 3] [--out reports/demo]
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from data.make_world import make_dataset
from data.world import WorldConfig
from eval.experiment import ExperimentConfig, run_experiment
from eval.protocol import ProtocolConfig


def _ensure_world(env: int, seed: int, root: Path) -> Path:
    out = root / f"env{env}-small-seed{seed}"
    if not (out / "dataset.json").is_file():
        print(f"building simulated world: env {env}, small preset, seed {seed} → {out}", flush=True)
        make_dataset(WorldConfig(env=env, preset="small", seed=seed), out, quiet=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0, help="evaluation world seed (the vocabulary uses its own)")
    ap.add_argument("--out", type=Path, default=Path("reports/demo"))
    ap.add_argument("--datasets", type=Path, default=Path("datasets"))
    a = ap.parse_args(argv)
    t0 = time.time()
    dirs = [_ensure_world(env, a.seed, a.datasets) for env in (1, 2)]
    run_experiment(dirs, a.out, ExperimentConfig(ProtocolConfig(trials=a.trials)),
                   "shoal-demo " + shlex.join(sys.argv[1:] if argv is None else argv))
    print((a.out / "table1.md").read_text())
    print(f"demo finished in {time.time() - t0:.0f}s; figures in {a.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
