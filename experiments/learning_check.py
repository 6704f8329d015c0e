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
from typing import Any, Dict, Sequence

import _study  # the sibling module: this script's directory is first on sys.path

if __name__ == "__main__":
    _study.single_threaded_eigen()

from pemjax.atomic import write_json  # noqa: E402
from pemjax.cliutil import OneLineParser, failer  # noqa: E402
from pemjax.config import load_config  # noqa: E402

#: final eval team return to reach (mean over seeds)
TARGETS = {"spread": -65.0, "reference": -12.0}
_fail = failer("learning_check")


def parse_args(argv=None):
    p = OneLineParser(prog="learning_check", description=__doc__.splitlines()[0])
    _study.add_common_arguments(p, "learning_check", "10e6", TARGETS, TARGETS, ("happo", "pem_happo"))
    a = p.parse_args(argv)
    _study.check_common_arguments(a, _fail, TARGETS, example="10e6")
    _study.make_configs(a, config_for, _fail)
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
    def decorate(ax, env):
        ax.axhline(TARGETS[env], color="k", ls="--", lw=1, label=f"target {TARGETS[env]:g}")
        ax.set_title(f"{env} (continuous), mean ± 95% CI")
        ax.set_ylabel("eval team return")
        ax.legend(loc="lower right", fontsize=8)

    _study.plot_panels(rows, "eval_return", decorate, path)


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
    write_json(out_dir / "learning_check.json", result)
    plot_curves(rows, out_dir / "learning_check.png")
    print(f"wrote {out_dir / 'learning_check.json'} and {out_dir / 'learning_check.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
