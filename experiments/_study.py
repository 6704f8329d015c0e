"""What the experiment scripts (learning_check, sar_study, mamujoco_study) share: one-line argument
errors, the ``--steps`` / ``--seeds`` checks, one training run summarised as a row (final
deterministic-evaluation value over seeds with its 95% CI, the curve, timing), mean ± 95% CI curve
panels and atomic JSON output.

Import it after the script has put the repository root on ``sys.path`` and set ``XLA_FLAGS``
(nothing here imports jax or pemjax at module level, so the flag is set before either loads).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import numpy as np

ALGO_LABEL = {"happo": "HAPPO", "pem_happo": "PEM+HAPPO", "mappo": "MAPPO", "pem_mappo": "PEM+MAPPO",
              "haa2c": "HAA2C", "pem_haa2c": "PEM+HAA2C"}


def label(algo: str) -> str:
    return ALGO_LABEL.get(algo, algo)


def single_threaded_eigen() -> None:
    """A guard for the 2-core development machine: training calls once wedged there (root cause, a
    batched LAPACK QR in the initializer, is fixed in pemjax/networks.py); single-threaded Eigen
    measured as fast. Call before jax creates its CPU client; an explicit XLA_FLAGS setting wins."""
    if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()


def failer(prog: str) -> Callable[[str], None]:
    """``fail(message)``: prints ``<prog>: error: <message>`` on stderr and exits 2."""
    def fail(msg: str) -> None:
        print(f"{prog}: error: {msg}", file=sys.stderr)
        sys.exit(2)
    return fail


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line and exit 2 through ``fail``."""

    def __init__(self, fail: Callable[[str], None], **kwargs):
        super().__init__(**kwargs)
        self._fail = fail

    def error(self, message):
        self._fail(f"{message} (see --help)")


def parse_steps(text: str, fail: Callable[[str], None], flag: str = "--steps", example: str = "8e5") -> int:
    """``"8e5"`` -> 800000; a whole number >= 1, else ``fail``."""
    try:
        steps = float(text)
    except ValueError:
        fail(f"{flag} {text!r} is not a number (e.g. {example})")
    if not (steps >= 1 and steps.is_integer()):
        fail(f"{flag} {text!r} must be a whole number of env steps >= 1")
    return int(steps)


def check_seeds(seeds: int, fail: Callable[[str], None]) -> None:
    if seeds < 1:
        fail(f"--seeds {seeds} must be a positive integer")


def train_row(cfg, runs_root: Path, progress: bool, curve_key: str) -> Dict[str, Any]:
    """One ``run_training`` call (all seeds at once) summarised: the final value of the eval metric
    ``curve_key`` (mean, 95% CI, per seed), its curve ``[seeds, evals]`` and the run's timing."""
    from pemjax.runner import run_training
    from pemjax.stats import mean_ci95

    t0 = time.perf_counter()
    res = run_training(cfg, out_root=runs_root, progress=progress, plot=True)
    wall = time.perf_counter() - t0
    s, ev = res["summary"], res["output"]["eval"]
    curve = np.asarray(ev[curve_key])  # [seeds, evals]
    mean, ci = mean_ci95(curve[:, -1])
    return {"env": cfg.env, "algo": cfg.algo, "seeds": cfg.seeds, "steps_per_seed": s["total_steps"],
            "final_mean": float(mean), "final_ci95": float(ci), "final_per_seed": [float(v) for v in curve[:, -1]],
            "wall_s": wall, "compile_s": s["compile_time_s"], "steps_per_second": s["steps_per_second"],
            "run_dir": str(res["run_dir"]),
            "curve_env_steps": [int(v) for v in np.asarray(ev["env_steps"])[0]],
            f"curve_{curve_key}": curve.tolist()}


def plot_mean_ci(ax, row: Dict[str, Any], curve_key: str) -> None:
    """One algorithm's eval curve on ``ax``: mean over seeds with its 95% CI band."""
    from pemjax.stats import mean_ci95

    x = np.asarray(row["curve_env_steps"])
    mean, ci = mean_ci95(np.asarray(row[f"curve_{curve_key}"]), axis=0)  # [seeds, evals]
    line, = ax.plot(x, mean, lw=2, marker="o", ms=3,  # markers: visible with one eval
                    label=f"{label(row['algo'])} ({row['seeds']} seeds)")
    ax.fill_between(x, mean - ci, mean + ci, color=line.get_color(), alpha=0.2)


def panels(n: int):
    """``(fig, axes)``: ``n`` side-by-side panels on the Agg backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 4), dpi=110, squeeze=False)
    return fig, axes[0]


def write_json(path: Path, obj: Any, default: Optional[Callable] = None) -> None:
    """Write ``obj`` as JSON atomically (temp file + rename): a killed run leaves the old file whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp"
    tmp.write_text(json.dumps(obj, indent=2, default=default))
    os.replace(tmp, path)
