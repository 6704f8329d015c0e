"""A verdict on PEM with its statistical power, and the reliability of every Table 1 cell, from
committed ``mpe_table1`` results (nothing is trained).

For every PEM variant and its base algorithm in a result (per env): the difference of the mean
Finals (PEM minus base) with a Welch 95% CI, read as an equivalence bound ("PEM's effect on the
Final lies in [lo, hi] with 95% confidence"); P(PEM's Final > base's) with its bootstrap 95% CI;
the smallest difference the comparison could detect (a two-sided Welch test at 5%, 80% power, at
the measured seed spread); the paper's difference of Finals; and, where that gain lies inside our
CI, the seeds per algorithm a CI half-width of at most the paper's gain would need (at the pooled
spread) and their cost in environment steps.

For every cell: the reliability across time of Chan et al. (2020) per seed from its evaluation
curve (``pemjax.analysis.stats``: dispersion = IQR of the differences between evaluations, short-term
risk = CVaR of the drops, long-term risk = CVaR of the drawdown; larger = less reliable), mean ±
95% CI over seeds, and PEM minus base with a bootstrap 95% CI.

    python experiments/pem_verdict.py [RESULT.json ...] [--out experiments/results/pem_verdict/pem_verdict.json]

Default inputs: the committed Table 1 results (2M steps x 8 seeds, and the 10M-step merges where
they exist). Prints the tables; writes one JSON.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

import _study  # the sibling module: this script's directory is first on sys.path

from pemjax.host.atomic import write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, failer  # noqa: E402
from pemjax.analysis.stats import (RELIABILITY, bootstrap_ci, detectable_difference, mean_ci95, mean_difference,  # noqa: E402
                          probability_of_improvement_ci, seeds_for_half_width, welch_diff_ci)

RESULTS = _study.RESULTS
DEFAULT_INPUTS = [RESULTS / "table1_2m" / "mpe_table1_v2.json", *sorted((RESULTS / "table1_10m").glob("*/merged/mpe_table1_v2.json"))]
fail = failer("pem_verdict")


def _paper():
    from mpe_table1 import PAPER
    return PAPER


def _label(res: Dict[str, Any]) -> str:
    args = res.get("args", {})
    steps = int(args.get("steps") or res["runs"][0]["steps_per_seed"])
    return f"{steps / 1e6:g}M steps, entropy {args.get('entropy_measure', 'mean')}"


def cell_reliability(curve: np.ndarray) -> Dict[str, Any]:
    out = {}
    for name, f in RELIABILITY.items():
        v = f(curve)
        m, c = mean_ci95(v)
        out[name] = {"per_seed": v.tolist(), "mean": float(m), "ci95": float(c)}
    return out


def comparison(pem_finals, base_finals, pem_curve, base_curve, paper_gain, steps: int) -> Dict[str, Any]:
    x, y = np.asarray(pem_finals, np.float64), np.asarray(base_finals, np.float64)
    diff, (lo, hi) = welch_diff_ci(x, y)
    p, (plo, phi) = probability_of_improvement_ci(x, y)
    sx, sy = float(x.std(ddof=1)), float(y.std(ddof=1))
    row = {"seeds": [int(x.size), int(y.size)], "final_diff": diff, "welch_ci95": [lo, hi],
           "half_width": (hi - lo) / 2, "p_improvement": p, "p_ci95": [plo, phi],
           "detectable_80": detectable_difference(sx, sy, x.size, y.size), "sd": [sx, sy],
           "paper_gain": paper_gain}
    if paper_gain is not None and lo <= paper_gain <= hi:
        n = seeds_for_half_width(float(np.sqrt((sx ** 2 + sy ** 2) / 2)), abs(paper_gain))
        row["seeds_for_paper_gain"] = n
        row["env_steps_for_paper_gain"] = 2 * n * steps
    rel = {}
    for name, f in RELIABILITY.items():
        a, b = f(pem_curve), f(base_curve)
        blo, bhi = bootstrap_ci(mean_difference, a, b)
        rel[name] = {"diff": mean_difference(a, b), "ci95": [blo, bhi]}
    row["reliability_diff"] = rel
    return row


def verdict(path: Path) -> Dict[str, Any]:
    try:
        res = json.loads(Path(path).read_text())
        rows = res["runs"]
        cells = {(r["env"], r["algo"]): r for r in rows}
    except (OSError, ValueError, KeyError, TypeError) as e:
        fail(f"{path} is not an mpe_table1 result ({e}); give mpe_table1_<version>.json files")
    paper = _paper() if res.get("mpe_version") == "v2" else {}
    out = {"source": _study.portable_path(path), "label": _label(res), "cells": [], "comparisons": []}
    for (env, algo), r in cells.items():
        curve = np.asarray(r["curve_eval_return"], np.float64)
        out["cells"].append({"env": env, "algo": algo, "seeds": int(curve.shape[0]),
                             "final": float(curve[:, -1].mean()), "reliability": cell_reliability(curve)})
    for (env, algo), r in sorted(cells.items()):
        base = algo.removeprefix("pem_")
        if not algo.startswith("pem_") or (env, base) not in cells:
            continue
        pc = np.asarray(r["curve_eval_return"], np.float64)
        bc = np.asarray(cells[(env, base)]["curve_eval_return"], np.float64)
        ref = paper.get(env, {})
        gain = ref[algo][0] - ref[base][0] if algo in ref and base in ref else None
        c = comparison(pc[:, -1], bc[:, -1], pc, bc, gain, int(r["steps_per_seed"]))
        out["comparisons"].append({"env": env, "pem": algo, "base": base, **c})
    return out


def tables(v: Dict[str, Any]) -> str:
    lab = _study.label
    lines = [f"### {v['label']} ({v['source']})", "",
             "| comparison | env | seeds | Final diff (PEM − base) [Welch 95% CI] | P(PEM > base) [95% CI] | "
             "detectable at 80% power | paper's gain | seeds per algorithm for a half-width ≤ the paper's gain |",
             "|---|---|---:|---|---|---:|---:|---|"]
    for c in v["comparisons"]:
        lo, hi = c["welch_ci95"]
        need = c.get("seeds_for_paper_gain")
        need = "— (outside our CI)" if c["paper_gain"] is not None and need is None else (
            "—" if need is None else f"{need} ({c['env_steps_for_paper_gain'] / 1e6:,.0f}M env steps)")
        gain = "—" if c["paper_gain"] is None else f"{c['paper_gain']:+.2f}"
        lines.append(f"| {lab(c['pem'])} vs {lab(c['base'])} | {c['env']} | {c['seeds'][0]} + {c['seeds'][1]} | "
                     f"{c['final_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}] | {c['p_improvement']:.2f} "
                     f"[{c['p_ci95'][0]:.2f}, {c['p_ci95'][1]:.2f}] | {c['detectable_80']:.2f} | {gain} | {need} |")
    names = list(RELIABILITY)
    lines += ["", "| cell | env | seeds | " + " | ".join(n.replace("_", " ") for n in names) + " |",
              "|---|---|---:|" + "---|" * len(names)]
    for c in v["cells"]:
        rel = c["reliability"]
        lines.append(f"| {lab(c['algo'])} | {c['env']} | {c['seeds']} | " +
                     " | ".join(f"{rel[n]['mean']:.2f} ± {rel[n]['ci95']:.2f}" for n in names) + " |")
    lines += ["", "| comparison | env | " + " | ".join(f"Δ {n.replace('_', ' ')} [95% CI]" for n in names) + " |",
              "|---|---|" + "---|" * len(names)]
    for c in v["comparisons"]:
        d = c["reliability_diff"]
        lines.append(f"| {lab(c['pem'])} vs {lab(c['base'])} | {c['env']} | " +
                     " | ".join(f"{d[n]['diff']:+.2f} [{d[n]['ci95'][0]:+.2f}, {d[n]['ci95'][1]:+.2f}]"
                                for n in names) + " |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = OneLineParser(prog="pem_verdict", description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="*", help="mpe_table1 result JSONs (default: the committed Table 1 results)")
    p.add_argument("--out", default=str(RESULTS / "pem_verdict" / "pem_verdict.json"), help="the JSON to write")
    a = p.parse_args(argv)
    a.paths = [Path(x) for x in a.results] or [q for q in DEFAULT_INPUTS if q.exists()]
    if not a.paths:
        fail("no mpe_table1 result to read; give their paths")
    for path in a.paths:
        if not path.is_file():
            fail(f"{path} is not an mpe_table1 result (no such file); give mpe_table1_<version>.json files")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    verdicts: List[Dict[str, Any]] = []
    for path in a.paths:
        v = verdict(path)
        verdicts.append(v)
        print(tables(v))
        print()
    write_json(Path(a.out), {"verdicts": verdicts, "alpha": 0.05, "power": 0.8,
                             "note": "Final diff = PEM minus base (higher is better); reliability metrics: larger = "
                                     "less reliable, so a negative PEM minus base is PEM more reliable"})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
