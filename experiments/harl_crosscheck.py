"""Our on-policy curves on spread v2 beside HARL's own code, measured on the same machine.

Reads the committed Table 1 results (2M steps x 8 seeds; the 10M-step merges of both entropy
regimes where they exist) and HARL's measured evaluations (``experiments/results/harl_crosscheck/harl_crosscheck.json``:
HARL's HAPPO, HATRPO and MAPPO, one seed per curve, its tuned configs, after its entropy fix).
Draws our mean ± 95% CI bands with HARL's points on them and the paper's 10M-step Final, and
prints the side-by-side table at 0.5M / 1M / 1.5M / 2M steps (HARL: the mean of its 3 evaluations
around the checkpoint; ours: mean ± 95% t-CI over seeds [min, max] of the mean of the evaluations
within ±100k steps of it), then, for the 10M curves, the budget where ours and the paper's Final part.

    python experiments/harl_crosscheck.py [--out experiments/results/harl_crosscheck/harl_crosscheck.png]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

import _study  # the sibling module: this script's directory is first on sys.path

from pemjax.cli.util import OneLineParser  # noqa: E402
from pemjax.analysis.stats import mean_ci95  # noqa: E402

RESULTS = _study.RESULTS
ALGOS = ("happo", "hatrpo", "mappo")
CHECKPOINTS = (500_000, 1_000_000, 1_500_000, 2_000_000)


def our_cells() -> List[Dict[str, Any]]:
    """``{label, algo, env_steps, curve}`` of every spread cell of ALGOS in the committed results."""
    sources = [("2M, entropy mean", RESULTS / "table1_2m" / "mpe_table1_v2.json")]
    for merged in sorted((RESULTS / "table1_10m").glob("*/merged/mpe_table1_v2.json")):
        sources.append((f"10M, entropy {merged.parents[1].name}", merged))
    cells = []
    for label, path in sources:
        if not path.exists():
            continue
        for r in json.loads(path.read_text())["runs"]:
            if r["env"] == "spread" and r["algo"] in ALGOS:
                cells.append({"label": label, "algo": r["algo"], "env_steps": np.asarray(r["curve_env_steps"]),
                              "curve": np.asarray(r["curve_eval_return"], np.float64)})
    return cells


def around(steps: np.ndarray, curve: np.ndarray, at: int, half: int) -> np.ndarray:
    """Per seed: the mean of the evaluations within ``half`` env steps of ``at``."""
    sel = np.abs(steps - at) <= half
    return curve[:, sel].mean(axis=1)


def table(cells, harl) -> str:
    lines = ["| checkpoint | algo | HARL (seed: value) | ours (mean ± 95% CI [min, max], seeds) |", "|---:|---|---|---|"]
    for at in CHECKPOINTS:
        for algo in ALGOS:
            h = []
            for name, pts in sorted(harl.items()):
                if name.startswith(algo + "_"):
                    p = np.asarray(pts, np.float64)
                    if p[:, 0].max() >= at:
                        h.append(f"{name.split('_seed')[1]}: {around(p[:, 0], p[None, :, 1], at, 100_000)[0]:.1f}")
            mine = [c for c in cells if c["algo"] == algo and c["label"].startswith("2M")]
            if not h or not mine:
                continue
            v = around(mine[0]["env_steps"], mine[0]["curve"], at, 100_000)
            m, ci = mean_ci95(v)
            lines.append(f"| {at / 1e6:g}M | {_study.label(algo)} | {', '.join(h)} | {m:.1f} ± {ci:.1f} "
                         f"[{v.min():.1f}, {v.max():.1f}], {len(v)} |")
    return "\n".join(lines)


def parting(cells, paper) -> List[str]:
    """For each 10M curve: its Final against the paper's, and the first budget at which its mean over
    seeds (±250k steps) reaches the paper's Final, if it does."""
    out = []
    for c in cells:
        if not c["label"].startswith("10M"):
            continue
        goal = paper["spread"][c["algo"]][0]
        steps, curve = c["env_steps"], c["curve"]
        means = np.array([around(steps, curve, s, 250_000).mean() for s in steps])
        above = steps[means >= goal]
        first = f"first reaches it at {above[0] / 1e6:.2f}M steps" if above.size else "never reaches it"
        m, ci = mean_ci95(curve[:, -1])
        out.append(f"{_study.label(c['algo'])} ({c['label']}): Final {m:.2f} ± {ci:.2f} against the paper's {goal:.2f}; "
                   f"its ±250k-step mean {first}")
    return out


def plot(cells, harl, paper, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pemjax.host.atomic import save_figure

    fig, axes = plt.subplots(1, len(ALGOS), figsize=(5 * len(ALGOS), 4), dpi=110, sharey=True)
    for ax, algo in zip(axes, ALGOS):
        for c in (c for c in cells if c["algo"] == algo):
            m, ci = mean_ci95(c["curve"], axis=0)
            line, = ax.plot(c["env_steps"] / 1e6, m, lw=1.3, label=f"pemjax, {c['label']} ({len(c['curve'])} seeds)")
            ax.fill_between(c["env_steps"] / 1e6, m - ci, m + ci, alpha=0.2, color=line.get_color())
        for name, pts in sorted(harl.items()):
            if name.startswith(algo + "_"):
                p = np.asarray(pts)
                ax.plot(p[:, 0] / 1e6, p[:, 1], "o", ms=3.5, label=f"HARL (its code), seed {name.split('_seed')[1]}")
        ax.axhline(paper["spread"][algo][0], ls="--", color="k", lw=1, label="the paper's Final (10M)")
        ax.set_title(f"{_study.label(algo)} on spread v2 (continuous)")
        ax.set_xlabel("environment steps per seed (millions)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_ylabel("eval team return (mean ± 95% CI over seeds)")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    p = OneLineParser(prog="harl_crosscheck", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(RESULTS / "harl_crosscheck" / "harl_crosscheck.png"), help="the figure to write")
    a = p.parse_args(argv)
    from mpe_table1 import PAPER

    harl = json.loads((RESULTS / "harl_crosscheck" / "harl_crosscheck.json").read_text())["curves"]
    cells = our_cells()
    print(table(cells, harl))
    for line in parting(cells, PAPER):
        print("- " + line)
    plot(cells, harl, PAPER, Path(a.out))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
