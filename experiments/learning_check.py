"""Learning check: HAPPO and PEM+HAPPO on spread and reference (continuous, HARL's MPE defaults).

For every (env, algo) one ``pemjax.runner.run_training`` call trains all seeds at once (outputs
under ``runs/learning_check/<time>_<env>_<algo>/``). Then: a table of the final deterministic
evaluation team return (mean +- 95% CI over seeds) against the target, ``learning_check.json``
and ``learning_check.png`` (eval curves, mean +- 95% CI, both algorithms per env).

Targets (final eval team return, mean over seeds): spread >= -65, reference >= -12.

    python experiments/learning_check.py [--steps 10e6] [--seeds 4] [--envs spread,reference]
        [--algos happo,pem_happo] [--out experiments/results] [--runs runs/learning_check]

The full default (10M steps x 4 seeds x 4 runs) takes hours on a 2-core CPU; see experiments/README.md.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere, ahead of any stale install
sys.path.insert(0, str(ROOT / "experiments"))

import _study  # noqa: E402

if __name__ == "__main__":
    _study.single_threaded_eigen()

from pemjax.cliutil import comma_list  # noqa: E402
from pemjax.config import ALGOS, ConfigError, load_config  # noqa: E402

#: final eval team return to reach (mean over seeds)
TARGETS = {"spread": -65.0, "reference": -12.0}
_fail = _study.failer("learning_check")


def _list(text: str, flag: str, allowed: Sequence[str]) -> List[str]:
    return comma_list(text, flag, allowed, _fail)


def parse_args(argv=None):
    p = _study.Parser(_fail, description=__doc__.splitlines()[0])
    p.add_argument("--steps", default="10e6", help="environment steps per seed (default 10e6)")
    p.add_argument("--seeds", type=int, default=4, help="seeds per (env, algo), trained at once (default 4)")
    p.add_argument("--envs", default=",".join(TARGETS), help="comma-separated, from: " + ", ".join(TARGETS))
    p.add_argument("--algos", default="happo,pem_happo", help="comma-separated, from: " + ", ".join(ALGOS))
    p.add_argument("--out", default=str(ROOT / "experiments" / "results"),
                   help="directory for learning_check.json / .png (default experiments/results)")
    p.add_argument("--runs", default=str(ROOT / "runs" / "learning_check"),
                   help="root of the per-run output directories (default runs/learning_check)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    a.steps = _study.parse_steps(a.steps, _fail, example="10e6")
    _study.check_seeds(a.seeds, _fail)
    a.envs = _list(a.envs, "--envs", tuple(TARGETS))
    a.algos = _list(a.algos, "--algos", ALGOS)
    try:  # every config is valid before the first run compiles
        a.configs = {(e, al): config_for(e, al, a.steps, a.seeds) for e in a.envs for al in a.algos}
    except ConfigError as e:
        _fail(str(e))
    return a


def config_for(env: str, algo: str, steps: int, seeds: int):
    # continuous actions and HARL's MPE defaults are the env files' defaults; only the budget changes
    return load_config(env, algo, {"total_steps": steps, "seeds": seeds, "env_kwargs": {"continuous": True}})


def verdict(mean: float, target: float) -> str:
    return "met" if mean >= target else f"missed by {target - mean:.2f}"


def results_table(rows: Sequence[Dict[str, Any]]) -> str:
    lines = ["| env | algo | steps/seed | seeds | final eval team return (mean ± 95% CI) | target | met? | wall s |",
             "|---|---|---:|---:|---|---:|---|---:|"]
    for r in rows:
        lines.append(f"| {r['env']} | {_study.label(r['algo'])} | {r['steps_per_seed']:,} | "
                     f"{r['seeds']} | {r['final_mean']:.2f} ± {r['final_ci95']:.2f} | {r['target']:g} | "
                     f"{verdict(r['final_mean'], r['target'])} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def plot_curves(rows: Sequence[Dict[str, Any]], path: Path) -> None:
    env_names = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = _study.panels(len(env_names))
    for ax, env in zip(axes, env_names):
        for r in (r for r in rows if r["env"] == env):
            _study.plot_mean_ci(ax, r, "eval_return")
        ax.axhline(TARGETS[env], color="k", ls="--", lw=1, label=f"target {TARGETS[env]:g}")
        ax.set_title(f"{env} (continuous), mean ± 95% CI")
        ax.set_xlabel("environment steps per seed")
        ax.set_ylabel("eval team return")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    from pemjax.runner import save_figure
    save_figure(fig, path)


def run_one(cfg, runs_root: Path, progress: bool) -> Dict[str, Any]:
    row = _study.train_row(cfg, runs_root, progress, "eval_return")
    row["target"] = TARGETS[cfg.env]
    row["met"] = bool(row["final_mean"] >= TARGETS[cfg.env])
    return row


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    rows = []
    for (env, algo), cfg in a.configs.items():
        print(f"== {env} / {_study.label(algo)}: {cfg.seeds} seeds x {cfg.num_iterations * cfg.batch_size:,} "
              f"steps", flush=True)
        rows.append(run_one(cfg, runs_root, progress=not a.no_progress))
    print()
    print(results_table(rows))
    result = {"targets": TARGETS, "args": {"steps": a.steps, "seeds": a.seeds, "envs": a.envs, "algos": a.algos},
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "config_note": "continuous actions, HARL's MPE defaults (pemjax/configs/mpe.toml)", "runs": rows}
    _study.write_json(out_dir / "learning_check.json", result)
    plot_curves(rows, out_dir / "learning_check.png")
    print(f"wrote {out_dir / 'learning_check.json'} and {out_dir / 'learning_check.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
