"""``python -m pemjax compare RUN_DIR... [--metric eval_return] [--out fig.png]``: finished or
running runs side by side, with honest statistics over seeds.

For every run directory (one row per sweep point for a sweep): the final value of the evaluation
metric (the last evaluation) and the mean of its curve, each as mean ± 95% Student-t CI over seeds,
the final value's IQM with a stratified-bootstrap 95% CI, and the probability that the row's final
value beats the first row's (Mann-Whitney over seed pairs) with its bootstrap CI. Runs of different
environments (name or keywords) or different step budgets are refused: their numbers are not on
one scale. ``--out`` also draws the curves, mean ± 95% CI bands.

A second table is each row's reliability across time (``pemjax.analysis.stats``: dispersion, short-term and
long-term risk of every seed's evaluation curve; larger = less reliable) as mean ± 95% CI over
seeds, and its difference from the first row's with a bootstrap 95% CI.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from pemjax.config import ConfigError, config_from_dict
from pemjax.analysis.stats import RELIABILITY, bootstrap_ci, iqm_ci, mean_ci95, mean_difference, probability_of_improvement_ci


def load_evals(run_dir: Path, metric: str) -> Dict[str, Any]:
    """A run directory's config and its evaluations of ``metric`` as ``[runs, evals]`` (runs in
    run order: point-major, then seed), read without changing anything."""
    run_dir = Path(run_dir)
    try:
        cfg = config_from_dict(json.loads((run_dir / "config.json").read_text()))
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    except FileNotFoundError as e:
        raise ConfigError(f"compare: {e.filename} is missing; pass run directories written by `pemjax train`") from None
    except (ValueError, TypeError) as e:
        raise ConfigError(f"compare: {run_dir} has an unreadable config.json ({str(e).splitlines()[0]})") from None
    evals: Dict[int, Dict[int, float]] = {}
    steps: Dict[int, int] = {}
    for n, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except ValueError:
            raise ConfigError(f"compare: {run_dir / 'metrics.jsonl'} line {n} is unreadable") from None
        if "eval_return" not in row:
            continue
        if metric not in row:
            raise ConfigError(f"compare: {run_dir.name} logs no {metric!r}; evaluation metrics there: "
                              f"{', '.join(k for k in sorted(row) if k.startswith('eval_'))}")
        run = int(row.get("point", 0)) * cfg.seeds + int(row["seed"])
        evals.setdefault(int(row["iteration"]), {})[run] = np.nan if row[metric] is None else float(row[metric])
        steps[int(row["iteration"])] = int(row["env_steps"])
    its = sorted(i for i in evals if len(evals[i]) == cfg.num_runs)   # evaluations every run has reached
    if not its:
        raise ConfigError(f"compare: {run_dir.name} has no evaluation yet; wait for the first one")
    curve = np.array([[evals[i][r] for i in its] for r in range(cfg.num_runs)])
    return {"dir": run_dir, "cfg": cfg, "curve": curve, "env_steps": np.array([steps[i] for i in its])}


def rows_of(run: Dict[str, Any]) -> List[Dict[str, Any]]:
    """One row per sweep point (one for a run without a sweep): label and curves ``[seeds, evals]``."""
    cfg, s = run["cfg"], run["cfg"].seeds
    out = []
    for p, values in enumerate(cfg.sweep_points()):
        label = run["dir"].name + ("" if not values else " (" + ", ".join(f"{k}={v:g}" for k, v in values.items()) + ")")
        out.append({"label": label, "algo": cfg.algo, "curve": run["curve"][p * s:(p + 1) * s],
                    "env_steps": run["env_steps"]})
    return out


def compare(run_dirs: Sequence[Path], metric: str = "eval_return", out: Optional[Path] = None) -> str:
    """The comparison table (Markdown); ``out``: also the curves figure."""
    runs = [load_evals(d, metric) for d in run_dirs]
    first = runs[0]
    for r in runs[1:]:
        for what, key in (("environment", lambda c: (c.env, sorted(c.env_kwargs.items()))),
                          ("step budget", lambda c: c.num_iterations * c.iteration_steps)):
            if key(r["cfg"]) != key(first["cfg"]):
                raise ConfigError(f"compare: {r['dir'].name} and {first['dir'].name} differ in their {what} "
                                  f"({key(r['cfg'])} vs {key(first['cfg'])}); compare runs of one task and budget")
    rows = [row for r in runs for row in rows_of(r)]
    base = rows[0]["curve"][:, -1]
    lines = [f"| run | algo | seeds | final {metric} (mean ± 95% CI) | curve mean (mean ± 95% CI) | "
             f"IQM of final [95% CI] | P(final > first row's) [95% CI] |",
             "|---|---|---:|---|---|---|---|"]
    for i, row in enumerate(rows):
        final, curve_mean = row["curve"][:, -1], row["curve"].mean(axis=1)
        fm, fc = mean_ci95(final)
        cm, cc = mean_ci95(curve_mean)
        iqm, (lo, hi) = iqm_ci(final)
        if i == 0:
            poi = "—"
        else:
            p, (plo, phi) = probability_of_improvement_ci(final, base)
            poi = f"{p:.2f} [{plo:.2f}, {phi:.2f}]"
        lines.append(f"| {row['label']} | {row['algo']} | {len(final)} | {fm:.2f} ± {fc:.2f} | {cm:.2f} ± {cc:.2f} | "
                     f"{iqm:.2f} [{lo:.2f}, {hi:.2f}] | {poi} |")
    lines += ["", reliability_table(rows)]
    if out is not None:
        plot(rows, metric, Path(out))
    return "\n".join(lines)


def reliability_table(rows: List[Dict[str, Any]]) -> str:
    """Each row's reliability metrics over its seeds, and the difference from the first row's."""
    names = list(RELIABILITY)
    head = " | ".join(f"{n.replace('_', ' ')} (mean ± 95% CI) | Δ vs first row [95% CI]" for n in names)
    lines = [f"| run | {head} |", "|---|" + "---|---|" * len(names)]
    if rows[0]["curve"].shape[1] < 2:
        return "reliability across time: needs >= 2 evaluations per run"
    base = {n: f(rows[0]["curve"]) for n, f in RELIABILITY.items()}
    for i, row in enumerate(rows):
        cells = []
        for n, f in RELIABILITY.items():
            v = f(row["curve"])
            m, c = mean_ci95(v)
            if i == 0:
                cells += [f"{m:.2f} ± {c:.2f}", "—"]
            else:
                lo, hi = bootstrap_ci(mean_difference, v, base[n])
                cells += [f"{m:.2f} ± {c:.2f}", f"{mean_difference(v, base[n]):+.2f} [{lo:+.2f}, {hi:+.2f}]"]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: List[Dict[str, Any]], metric: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pemjax.host.atomic import save_figure

    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    for row in rows:
        mean, ci = mean_ci95(row["curve"], axis=0)
        line, = ax.plot(row["env_steps"], mean, lw=1.5, label=f"{row['label']} ({len(row['curve'])} seeds)")
        ax.fill_between(row["env_steps"], mean - ci, mean + ci, alpha=0.2, color=line.get_color())
    ax.set_xlabel("environment steps per seed")
    ax.set_ylabel(metric)
    ax.set_title("mean ± 95% CI over seeds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
