"""Learning check: HAPPO and PEM+HAPPO on spread and reference (continuous, HARL's MPE defaults).

For every (env, algo) one ``pemjax.host.runner.run_training`` call trains all seeds at once (outputs
under ``runs/learning_check/<time>_<env>_<algo>/``). Then: a table of the final deterministic
evaluation team return (mean +- 95% CI over seeds) against the target, ``learning_check.json``
and ``learning_check.png`` (eval curves, mean +- 95% CI, both algorithms per env).

Targets (final eval team return, mean over seeds): on v3 (mpe2, the default) spread >= -65,
reference >= -12; with ``--mpe-version v2`` (PettingZoo 1.22's tasks, what the paper ran) each
algorithm's final return in the paper's Table 1.

    python experiments/learning_check.py [--steps 10e6] [--seeds 4] [--envs spread,reference]
        [--algos happo,pem_happo] [--mpe-version v3|v2] [--out experiments/results/learning_check] [--runs runs/learning_check]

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

from pemjax.host.atomic import write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, failer  # noqa: E402
from pemjax.config import load_config  # noqa: E402

#: final eval team return to reach (mean over seeds) on v3, the learning check's own targets
TARGETS = {"spread": -65.0, "reference": -12.0}
#: on v2 the target is the paper's Table 1 "Final" of the algorithm (PettingZoo 1.22's v2 tasks)
PAPER_FINAL = {
    "spread": {"mappo": -76.95, "happo": -61.64, "pem_happo": -59.78, "haa2c": -106.21, "pem_haa2c": -102.58},
    "reference": {"mappo": -8.88, "happo": -9.37, "pem_happo": -9.17, "haa2c": -34.23, "pem_haa2c": -30.61},
}
_fail = failer("learning_check")


def parse_args(argv=None):
    p = OneLineParser(prog="learning_check", description=__doc__.splitlines()[0])
    _study.add_common_arguments(p, "learning_check", "10e6", TARGETS, TARGETS, ("happo", "pem_happo"))
    p.add_argument("--mpe-version", choices=("v3", "v2"), default="v3",
                   help="v3 (mpe2, default; targets -65 / -12) or v2 (PettingZoo 1.22, what the paper ran; target "
                        "= the paper's Table 1 Final of each algorithm); v2 results go to learning_check_v2.*")
    a = p.parse_args(argv)
    _study.check_common_arguments(a, _fail, TARGETS, example="10e6")
    if a.mpe_version == "v2":
        missing = [al for al in a.algos if any(al not in PAPER_FINAL[e] for e in a.envs)]
        if missing:
            _fail(f"--algos {missing[0]} has no Table 1 figure to compare with on v2; valid: "
                  f"{', '.join(PAPER_FINAL['spread'])}")
    _study.make_configs(a, lambda e, al, st, se: config_for(e, al, st, se, a.mpe_version), _fail)
    return a


def config_for(env: str, algo: str, steps: int, seeds: int, version: str = "v3"):
    # continuous actions and HARL's MPE defaults are the env files' defaults; only the budget changes
    return load_config(env, algo, {"total_steps": steps, "seeds": seeds,
                                   "env_kwargs": {"continuous": True, "version": version}})


def target_for(env: str, algo: str, version: str) -> float:
    return PAPER_FINAL[env][algo] if version == "v2" else TARGETS[env]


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
        version = next(r["mpe_version"] for r in rows if r["env"] == env)
        for r in rows:
            if r["env"] == env:
                label = "target" if version == "v3" else f"paper's {_study.label(r['algo'])}"
                ax.axhline(r["target"], color="k", ls="--", lw=1, label=f"{label} {r['target']:g}")
                if version == "v3":
                    break   # one target per env on v3
        ax.set_title(f"{env} {version} (continuous), mean ± 95% CI")
        ax.set_ylabel("eval team return")
        ax.legend(loc="lower right", fontsize=8)

    _study.plot_panels(rows, "eval_return", decorate, path)


def run_one(cfg, runs_root: Path, progress: bool) -> Dict[str, Any]:
    row = _study.train_row(cfg, runs_root, progress, "eval_return")
    row["mpe_version"] = version = dict(cfg.env_kwargs).get("version", "v3")
    row["target"] = target_for(cfg.env, cfg.algo, version)
    row["met"] = bool(row["final_mean"] >= row["target"])
    return row


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    rows = []
    for (env, algo), cfg in a.configs.items():
        print(f"== {env} / {_study.label(algo)}: {cfg.seeds} seeds x {cfg.num_iterations * cfg.iteration_steps:,} "
              f"steps", flush=True)
        rows.append(run_one(cfg, runs_root, progress=not a.no_progress))
    print()
    print(results_table(rows))
    name = "learning_check" + ("_v2" if a.mpe_version == "v2" else "")
    result = {"targets": TARGETS if a.mpe_version == "v3" else PAPER_FINAL, "mpe_version": a.mpe_version,
              "args": {"steps": a.steps, "seeds": a.seeds, "envs": a.envs, "algos": a.algos},
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "config_note": f"MPE {a.mpe_version}, continuous actions, HARL's MPE defaults (pemjax/configs/mpe.toml)",
              "runs": rows}
    write_json(out_dir / f"{name}.json", result)
    plot_curves(rows, out_dir / f"{name}.png")
    print(f"wrote {out_dir / f'{name}.json'} and {out_dir / f'{name}.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
