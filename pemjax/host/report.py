"""What a finished run reports: ``summary.json``'s contents and ``curve.png``."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict

import numpy as np

from pemjax.host.atomic import save_figure
from pemjax.config import Config
from pemjax.analysis.stats import mean_ci95


def _finals(ev: Dict[str, np.ndarray], rows) -> Dict[str, Any]:
    """Final evaluation over the runs ``rows`` (their seeds): mean, std, 95% CI, per seed, and the
    normalized return when the env reports one."""
    final = ev["eval_return"][rows, -1]
    out = {"final_eval_return_mean": float(np.mean(final)), "final_eval_return_std": float(np.std(final)),
           "final_eval_return_ci95": float(mean_ci95(final)[1]),
           "final_eval_return_per_seed": [float(v) for v in final]}
    if "eval_normalized_return" in ev:
        fn = ev["eval_normalized_return"][rows, -1]
        out["final_eval_normalized_return_mean"] = float(np.mean(fn))
        out["final_eval_normalized_return_std"] = float(np.std(fn))
    if "eval_win_rate" in ev:
        fw = ev["eval_win_rate"][rows, -1]
        out["final_eval_win_rate_mean"] = float(np.mean(fw))
        out["final_eval_win_rate_std"] = float(np.std(fw))
    return out


def summary(cfg: Config, ev: Dict[str, np.ndarray], steps_per_iteration: int, **timing: Any) -> Dict[str, Any]:
    """The run's identity (``seed_offset`` too when it is not 0) and final evaluation over seeds
    (``_finals``), followed by ``timing``
    (wall/compile/run seconds, ...). With a sweep the final evaluation is given per point, under
    ``sweep_points`` (``[{"point", "values", final_*...}]``), instead of over all runs."""
    head = {"env": cfg.env, "algo": cfg.algo, "seeds": cfg.seeds,
            "total_steps": cfg.num_iterations * steps_per_iteration}
    if cfg.seed_offset:   # the per-seed lists are then seeds seed_offset, seed_offset + 1, ...
        head["seed_offset"] = cfg.seed_offset
    if not cfg.sweep:
        finals = _finals(ev, slice(None))
        normalized = {k: finals.pop(k) for k in list(finals) if "normalized" in k or "win_rate" in k}
        return {**head, **finals, **timing, **normalized}
    s = cfg.seeds
    points = [{"point": p, "values": values, **_finals(ev, slice(p * s, (p + 1) * s))}
              for p, values in enumerate(cfg.sweep_points())]
    return {**head, "sweep": {k: list(v) for k, v in cfg.sweep.items()}, "sweep_points": points, **timing}


def plot_curve(ev: Dict[str, np.ndarray], cfg: Config, path: Path) -> None:
    """Deterministic evaluation return per seed, their mean and its 95% CI (Student t); with a
    sweep, one mean ± CI line per point."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = ev["env_steps"][0]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    if cfg.sweep:
        s = cfg.seeds
        for p, values in enumerate(cfg.sweep_points()):
            mean, ci = mean_ci95(ev["eval_return"][p * s:(p + 1) * s], axis=0)
            label = ", ".join(f"{k}={v:g}" for k, v in values.items())
            line, = ax.plot(x, mean, lw=1.5, label=label)
            ax.fill_between(x, mean - ci, mean + ci, alpha=0.15, color=line.get_color())
        ax.set_title(f"{cfg.env} — {cfg.algo}, sweep (mean ± 95% CI of {s} seeds)")
        ax.legend(loc="lower right", fontsize=7)
    else:
        mean, ci = mean_ci95(ev["eval_return"], axis=0)
        for i, curve in enumerate(ev["eval_return"]):
            ax.plot(x, curve, lw=0.8, alpha=0.35, color="C0", label="seeds" if i == 0 else None)
        ax.plot(x, mean, lw=2, color="C0", label=f"{cfg.algo} (mean of {cfg.seeds} seeds)")
        ax.fill_between(x, mean - ci, mean + ci, alpha=0.25, label="95% CI")
        ax.set_title(f"{cfg.env} — {cfg.algo}")
        ax.legend(loc="lower right")
    ax.set_xlabel("environment steps per seed")
    ax.set_ylabel("eval team return")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
