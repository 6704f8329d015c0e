"""MA-MuJoCo study: HAPPO, PEM+HAPPO and MAPPO on halfcheetah_6x1 and ant_4x2 (brax, CPU budget).

For every (task, algo) one ``pemjax.host.runner.run_training`` call trains all seeds at once (outputs
under ``runs/mamujoco_study/<time>_<task>_<algo>/``) with the task's defaults from
``pemjax/configs/<task>.toml`` (HARL's tuned MA-MuJoCo HAPPO settings, see mamujoco.toml) and only
the budget changed. Then: a table of the final deterministic evaluation team return (mean ± 95%
CI over seeds, 8 episodes of up to 1000 steps per seed; the team return is the sum over agents of
their rewards, each agent getting brax's reward, so it is N times brax's episode return, which the
table shows too), training env-steps/s and compile time;
``mamujoco_study.json`` and ``mamujoco_study.png`` (eval return curves, mean ± 95% CI, one panel per
task). The JSON and PNG are rewritten after every run (``"complete": false`` until the last), so a
study cut short keeps its finished runs and ``--resume`` runs only the missing ones.

Reference point: HARL reports HAPPO ≈ 7000 on HalfCheetah 2x3 after 10M steps on a GPU (MuJoCo
physics). This budget is 1% of that on 2 CPU cores and brax's physics, so the numbers say how far
a CPU hour gets, not where the algorithms end up; experiments/mamujoco_baselines.py gives the
returns of zero and random actions to read them against.

    python experiments/mamujoco_study.py [--steps 1e5] [--seeds 4] [--envs halfcheetah_6x1,ant_4x2]
        [--algos happo,pem_happo,mappo] [--out experiments/results/mamujoco_study] [--runs runs/mamujoco_study]
        [--no-progress] [--resume]

Needs the ``[brax]`` extra (``make setup-brax``). The default budget, 1e5 env steps per seed
(25 iterations of 20 envs x 200 steps: one chunk, one compile per run), was sized for the hour
the issue allows for the 6 runs on the 2-core development CPU; they took 1 h 28 min there
(``--steps 6e4`` would fit the hour). One iteration of HARL's
HalfCheetah settings is 90 full-batch actor steps (6 agents x 15 epochs) on 4 x 4000 samples, so
the updates cost about as much as the physics. docs/MAMUJOCO.md has the measured times.
"""
from __future__ import annotations

import importlib.util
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

TASKS = ("halfcheetah_6x1", "ant_4x2", "halfcheetah_2x3", "walker2d_2x3", "hopper_3x1", "humanoid_9|8")
DEFAULT_ENVS = ("halfcheetah_6x1", "ant_4x2")
DEFAULT_ALGOS = ("happo", "pem_happo", "mappo")
DEFAULT_STEPS = "1e5"
#: published reference, quoted in the table and the JSON (not a target for this budget)
HARL_REFERENCE = {"task": "HalfCheetah-v2 2x3 (MuJoCo)", "algo": "happo", "return": 7000, "steps": 10_000_000,
                  "source": "HARL (Zhong et al. 2024), MA-MuJoCo results, GPU"}

fail = failer("mamujoco_study")


def parse_args(argv=None):
    p = OneLineParser(prog="mamujoco_study", description=__doc__.splitlines()[0])
    _study.add_common_arguments(p, "mamujoco_study", DEFAULT_STEPS, TASKS, DEFAULT_ENVS, DEFAULT_ALGOS)
    p.add_argument("--resume", action="store_true",
                   help="keep the (task, algo) runs already in --out's mamujoco_study.json (same --steps and "
                        "--seeds) and run only the others: the JSON is rewritten after every run")
    a = p.parse_args(argv)
    _study.check_common_arguments(a, fail, TASKS, example="1e5")
    if importlib.util.find_spec("brax") is None:
        fail("the MA-MuJoCo tasks need brax, which is not installed: pip install -e '.[brax]' (or make setup-brax)")
    _study.make_configs(a, config_for, fail)
    return a


def config_for(env: str, algo: str, steps: int, seeds: int):
    # everything else comes from pemjax/configs/<task>.toml (all extend mamujoco.toml)
    return load_config(env, algo, {"total_steps": steps, "seeds": seeds})


def results_table(rows: Sequence[Dict[str, Any]]) -> str:
    """Final eval team return (the sum over agents, what the trainer logs) and the same divided by the
    number of agents: every agent gets brax's reward, so that is brax's episode return, the quantity
    MaMuJoCo / HARL results report."""
    from envs.mamujoco.partitions import TASKS as SPECS

    lines = ["| task | algo | steps/seed | seeds | final eval team return (mean ± 95% CI) | per seed "
             "| episode return (team / agents) | train env-steps/s | compile s | wall s |",
             "|---|---|---:|---:|---|---|---|---:|---:|---:|"]
    for r in rows:
        per_seed = ", ".join(f"{v:.0f}" for v in r["final_per_seed"])
        n = len(SPECS[r["env"]].partition)
        lines.append(f"| {r['env']} | {_study.label(r['algo'])} | {r['steps_per_seed']:,} | {r['seeds']} | "
                     f"{r['final_mean']:.1f} ± {r['final_ci95']:.1f} | {per_seed} | "
                     f"{r['final_mean'] / n:.1f} ± {r['final_ci95'] / n:.1f} | {r['steps_per_second']:,.0f} | "
                     f"{r['compile_s']:.0f} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def plot_curves(rows: Sequence[Dict[str, Any]], path: Path) -> None:
    def decorate(ax, task):
        ax.set_title(f"{task} (brax generalized), mean ± 95% CI")
        ax.set_ylabel("eval team return (sum over agents)")
        ax.legend(loc="upper left", fontsize=8)

    _study.plot_panels(rows, "eval_return", decorate, path)


def result_json(a, rows, complete: bool) -> Dict[str, Any]:
    return {"complete": complete, "args": {"steps": a.steps, "seeds": a.seeds, "envs": a.envs, "algos": a.algos},
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "harl_reference": HARL_REFERENCE,
            "config_note": "per-task defaults from pemjax/configs/<task>.toml; only total_steps and seeds set here",
            "runs": rows}


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    json_path, png_path = out_dir / "mamujoco_study.json", out_dir / "mamujoco_study.png"
    rows = _study.previous_rows(json_path, a, fail) if a.resume else []

    def run_cell(cfg):
        r = _study.train_row(cfg, runs_root, not a.no_progress, "eval_return")
        r["machine"] = _study.machine()
        return r

    def summary(r):
        return (f"final eval return {r['final_mean']:.1f} ± {r['final_ci95']:.1f}, {r['steps_per_second']:,.0f} "
                f"env-steps/s, compile {r['compile_s']:.0f} s, wall {r['wall_s']:.0f} s")

    def save(rows, complete):
        write_json(json_path, result_json(a, rows, complete))
        plot_curves(rows, png_path)

    rows = _study.run_cells(a, json_path, rows, run_cell, summary, save)
    print()
    print(results_table(rows))
    print(f"reference: {HARL_REFERENCE['source']}: HAPPO ≈ {HARL_REFERENCE['return']} on {HARL_REFERENCE['task']} "
          f"after {HARL_REFERENCE['steps']:,} steps; this study ran {a.steps:,} steps per seed "
          f"({a.steps / HARL_REFERENCE['steps']:.1%} of that)")
    write_json(json_path, result_json(a, rows, True))
    plot_curves(rows, png_path)
    print(f"wrote {json_path} and {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
