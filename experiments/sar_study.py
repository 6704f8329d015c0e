"""SAR study: PEM+MAPPO, MAPPO, HAPPO and PEM+HAPPO on sar and sar_discrete, beside the scripted
and random policies.

For every (env, algo) one ``pemjax.runner.run_training`` call trains all seeds at once (outputs
under ``runs/sar_study/<time>_<env>_<algo>/``), with the env's defaults from
``pemjax/configs/<env>.toml`` and only the budget changed. The scripted and random policies are
evaluated in this script too (``envs.sar.baselines.evaluate``, 256 episodes each). Then: a table of
the final deterministic evaluation normalized return (rescued / victims; mean ± 95% CI over
seeds) beside both baselines and the goal, ``sar_study.json`` and ``sar_study.png``
(normalized-return curves, mean ± 95% CI, one panel per env, baselines as horizontal lines).

Goal (issue 4): trained PEM+HAPPO >= 0.8 normalized return on sar and above the scripted policy.

    python experiments/sar_study.py [--steps 8e5] [--seeds 4] [--envs sar,sar_discrete]
        [--algos pem_mappo,mappo,happo,pem_happo] [--out experiments/results] [--runs runs/sar_study]
        [--baseline-episodes 256] [--no-progress]

The default budget (8e5 steps per seed, 8 runs x 4 seeds) takes about 25 minutes on the 2-core
development CPU with nothing else running; see docs/SAR.md for the measurements.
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
from pemjax.stats import mean_ci95  # noqa: E402

ENVS = ("sar", "sar_discrete")
DEFAULT_ALGOS = ("pem_mappo", "mappo", "happo", "pem_happo")
DEFAULT_STEPS = "8e5"
#: the goal: PEM+HAPPO's final normalized return on sar, mean over seeds
GOAL_ENV, GOAL_ALGO, GOAL_MIN = "sar", "pem_happo", 0.8
fail = failer("sar_study")


def parse_args(argv=None):
    p = OneLineParser(prog="sar_study", description=__doc__.splitlines()[0])
    _study.add_common_arguments(p, "sar_study", DEFAULT_STEPS, ENVS, ENVS, DEFAULT_ALGOS)
    p.add_argument("--baseline-episodes", type=int, default=256,
                   help="episodes per baseline policy (default 256)")
    a = p.parse_args(argv)
    _study.check_common_arguments(a, fail, ENVS, example="8e5")
    if a.baseline_episodes < 2:
        fail(f"--baseline-episodes {a.baseline_episodes} must be >= 2 (for a CI)")
    _study.make_configs(a, config_for, fail)
    return a


def config_for(env: str, algo: str, steps: int, seeds: int):
    # everything else comes from pemjax/configs/<env>.toml (sar_discrete extends sar)
    return load_config(env, algo, {"total_steps": steps, "seeds": seeds})


def baselines(env_name: str, episodes: int, seed: int = 0) -> Dict[str, Dict[str, float]]:
    """Scripted and uniform-random policies' normalized return (mean, 95% CI half-width)."""
    import jax

    import envs
    from envs.sar.baselines import evaluate
    from envs.sar.scripted import scripted_policy

    env = envs.make(env_name)
    policies = {"scripted": scripted_policy(env), "random": lambda k, obs: env.sample_actions(k)}
    out = {}
    for name, pol in policies.items():
        r = evaluate(env, pol, jax.random.PRNGKey(seed), episodes)
        mean, ci = mean_ci95(r["normalized_return"])
        out[name] = {"mean": float(mean), "ci95": float(ci), "episodes": episodes}
    return out


def goal_verdict(mean: float, scripted: float) -> str:
    if mean >= GOAL_MIN and mean > scripted:
        return "met"
    misses = []
    if mean < GOAL_MIN:
        misses.append(f"{GOAL_MIN - mean:.3f} below {GOAL_MIN}")
    if mean <= scripted:
        misses.append(f"{scripted - mean:.3f} below scripted")
    return "missed (" + ", ".join(misses) + ")"


def results_table(rows: Sequence[Dict[str, Any]], base: Dict[str, Dict[str, Dict[str, float]]]) -> str:
    lines = ["| env | algo | steps/seed | seeds | final eval normalized return (mean ± 95% CI) | scripted | random "
             "| goal | wall s |",
             "|---|---|---:|---:|---|---|---|---|---:|"]
    for r in rows:
        b = base[r["env"]]
        goal = goal_verdict(r["final_mean"], b["scripted"]["mean"]) if r["goal_applies"] else "—"
        lines.append(f"| {r['env']} | {_study.label(r['algo'])} | {r['steps_per_seed']:,} | "
                     f"{r['seeds']} | {r['final_mean']:.3f} ± {r['final_ci95']:.3f} | "
                     f"{b['scripted']['mean']:.3f} ± {b['scripted']['ci95']:.3f} | "
                     f"{b['random']['mean']:.3f} ± {b['random']['ci95']:.3f} | {goal} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def plot_curves(rows: Sequence[Dict[str, Any]], base: Dict[str, Dict[str, Dict[str, float]]], path: Path) -> None:
    def decorate(ax, env):
        for name, style in (("scripted", "--"), ("random", ":")):
            ax.axhline(base[env][name]["mean"], color="k", ls=style, lw=1,
                       label=f"{name} {base[env][name]['mean']:.3f}")
        if env == GOAL_ENV:
            ax.axhline(GOAL_MIN, color="tab:red", ls="-.", lw=1, label=f"goal {GOAL_MIN:g}")
        ax.set_title(f"{env}, mean ± 95% CI over seeds")
        ax.set_ylabel("eval normalized return (rescued / victims)")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(loc="center right", fontsize=7)

    _study.plot_panels(rows, "eval_normalized_return", decorate, path)


def run_one(cfg, runs_root: Path, progress: bool) -> Dict[str, Any]:
    row = _study.train_row(cfg, runs_root, progress, "eval_normalized_return")
    row["goal_applies"] = cfg.env == GOAL_ENV and cfg.algo == GOAL_ALGO
    return row


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    base = {}
    for env in a.envs:
        base[env] = baselines(env, a.baseline_episodes)
        print(f"== {env} baselines ({a.baseline_episodes} episodes): "
              + ", ".join(f"{k} {v['mean']:.3f} ± {v['ci95']:.3f}" for k, v in base[env].items()), flush=True)
    rows = []
    for (env, algo), cfg in a.configs.items():
        print(f"== {env} / {_study.label(algo)}: {cfg.seeds} seeds x {cfg.num_iterations * cfg.iteration_steps:,} "
              f"steps", flush=True)
        rows.append(run_one(cfg, runs_root, progress=not a.no_progress))
    print()
    print(results_table(rows, base))
    goal = next((r for r in rows if r["goal_applies"]), None)
    if goal is not None:
        verdict = goal_verdict(goal["final_mean"], base[GOAL_ENV]["scripted"]["mean"])
        print(f"goal (PEM+HAPPO on sar >= {GOAL_MIN:g} and above scripted): {verdict}")
    result = {"goal": {"env": GOAL_ENV, "algo": GOAL_ALGO, "min_normalized_return": GOAL_MIN,
                       "above_scripted": True,
                       "verdict": None if goal is None else goal_verdict(goal["final_mean"],
                                                                         base[GOAL_ENV]["scripted"]["mean"])},
              "args": {"steps": a.steps, "seeds": a.seeds, "envs": a.envs, "algos": a.algos,
                       "baseline_episodes": a.baseline_episodes},
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "config_note": "per-env defaults from pemjax/configs/<env>.toml; only total_steps and seeds set here",
              "baselines": base, "runs": rows}
    write_json(out_dir / "sar_study.json", result)
    plot_curves(rows, base, out_dir / "sar_study.png")
    print(f"wrote {out_dir / 'sar_study.json'} and {out_dir / 'sar_study.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
