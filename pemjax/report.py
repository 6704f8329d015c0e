"""What a finished run reports: ``summary.json``'s contents and ``curve.png``."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict

import numpy as np

from pemjax.atomic import save_figure
from pemjax.config import Config
from pemjax.stats import mean_ci95


def summary(cfg: Config, ev: Dict[str, np.ndarray], steps_per_iteration: int, **timing: Any) -> Dict[str, Any]:
    """Final evaluation over seeds (mean, std, 95% CI, per seed; normalized return if the env
    reports one) and the run's identity, followed by ``timing`` (wall/compile/run seconds, ...)."""
    final = ev["eval_return"][:, -1]
    out = {
        "env": cfg.env, "algo": cfg.algo, "seeds": cfg.seeds, "total_steps": cfg.num_iterations * steps_per_iteration,
        "final_eval_return_mean": float(np.mean(final)),
        "final_eval_return_std": float(np.std(final)),
        "final_eval_return_ci95": float(mean_ci95(final)[1]),
        "final_eval_return_per_seed": [float(v) for v in final],
        **timing,
    }
    if "eval_normalized_return" in ev:
        fn = ev["eval_normalized_return"][:, -1]
        out["final_eval_normalized_return_mean"] = float(np.mean(fn))
        out["final_eval_normalized_return_std"] = float(np.std(fn))
    return out


def plot_curve(ev: Dict[str, np.ndarray], cfg: Config, path: Path) -> None:
    """Deterministic evaluation return per seed, their mean and its 95% CI (Student t)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = ev["env_steps"][0]
    mean, ci = mean_ci95(ev["eval_return"], axis=0)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for i, curve in enumerate(ev["eval_return"]):
        ax.plot(x, curve, lw=0.8, alpha=0.35, color="C0", label="seeds" if i == 0 else None)
    ax.plot(x, mean, lw=2, color="C0", label=f"{cfg.algo} (mean of {cfg.seeds} seeds)")
    ax.fill_between(x, mean - ci, mean + ci, alpha=0.25, label="95% CI")
    ax.set_xlabel("environment steps per seed")
    ax.set_ylabel("eval team return")
    ax.set_title(f"{cfg.env} — {cfg.algo}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
