"""MA-MuJoCo study: HAPPO, PEM+HAPPO and MAPPO on halfcheetah_6x1 and ant_4x2 (brax, CPU budget).

For every (task, algo) one ``pemjax.runner.run_training`` call trains all seeds at once (outputs
under ``runs/mamujoco_study/<time>_<task>_<algo>/``) with the task's defaults from
``pemjax/configs/<task>.toml`` (HARL's tuned MA-MuJoCo HAPPO settings, see mamujoco.toml) and only
the budget changed. Then: a table of the final deterministic evaluation team return (mean ± 95%
CI over seeds, 8 episodes of 1000 steps per seed), training env-steps/s and compile time;
``mamujoco_study.json`` and ``mamujoco_study.png`` (eval return curves, mean ± 95% CI, one panel per
task).

Reference point: HARL reports HAPPO ≈ 7000 on HalfCheetah 2x3 after 10M steps on a GPU (MuJoCo
physics). This budget is 2% of that on 2 CPU cores and brax's physics, so the numbers say how far
a CPU hour gets, not where the algorithms end up.

    python experiments/mamujoco_study.py [--steps 2e5] [--seeds 4] [--envs halfcheetah_6x1,ant_4x2]
        [--algos happo,pem_happo,mappo] [--out experiments/results] [--runs runs/mamujoco_study]
        [--no-progress]

Needs the ``[brax]`` extra (``make setup-brax``). The default budget, 2e5 env steps per seed
(50 iterations of 20 envs x 200 steps: one checkpoint chunk, one compile per run), is sized to take
about an hour for the 6 runs on the 2-core development CPU; docs/MAMUJOCO.md has the measured time.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Dict, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere, ahead of any stale install
sys.path.insert(0, str(ROOT / "experiments"))

import _study  # noqa: E402

if __name__ == "__main__":
    _study.single_threaded_eigen()

from pemjax.cliutil import comma_list  # noqa: E402
from pemjax.config import ALGOS, ConfigError, load_config  # noqa: E402

TASKS = ("halfcheetah_6x1", "ant_4x2", "halfcheetah_2x3", "walker2d_2x3", "hopper_3x1", "humanoid_9|8")
DEFAULT_ENVS = ("halfcheetah_6x1", "ant_4x2")
DEFAULT_ALGOS = ("happo", "pem_happo", "mappo")
DEFAULT_STEPS = "2e5"
#: published reference, quoted in the table and the JSON (not a target for this budget)
HARL_REFERENCE = {"task": "HalfCheetah-v2 2x3 (MuJoCo)", "algo": "happo", "return": 7000, "steps": 10_000_000,
                  "source": "HARL (Zhong et al. 2024), MA-MuJoCo results, GPU"}

fail = _study.failer("mamujoco_study")


def parse_args(argv=None):
    p = _study.Parser(fail, description=__doc__.splitlines()[0])
    p.add_argument("--steps", default=DEFAULT_STEPS, help=f"environment steps per seed (default {DEFAULT_STEPS})")
    p.add_argument("--seeds", type=int, default=4, help="seeds per (task, algo), trained at once (default 4)")
    p.add_argument("--envs", default=",".join(DEFAULT_ENVS), help="comma-separated, from: " + ", ".join(TASKS))
    p.add_argument("--algos", default=",".join(DEFAULT_ALGOS), help="comma-separated, from: " + ", ".join(ALGOS))
    p.add_argument("--out", default=str(ROOT / "experiments" / "results"),
                   help="directory for mamujoco_study.json / .png (default experiments/results)")
    p.add_argument("--runs", default=str(ROOT / "runs" / "mamujoco_study"),
                   help="root of the per-run output directories (default runs/mamujoco_study)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    a.steps = _study.parse_steps(a.steps, fail, example="2e5")
    _study.check_seeds(a.seeds, fail)
    a.envs = comma_list(a.envs, "--envs", TASKS, fail)
    a.algos = comma_list(a.algos, "--algos", ALGOS, fail)
    try:
        import brax  # noqa: F401
    except ImportError:
        fail("the MA-MuJoCo tasks need brax, which is not installed: pip install -e '.[brax]' (or make setup-brax)")
    try:  # every config is valid before anything compiles
        a.configs = {(e, al): config_for(e, al, a.steps, a.seeds) for e in a.envs for al in a.algos}
    except ConfigError as e:
        fail(str(e))
    return a


def config_for(env: str, algo: str, steps: int, seeds: int):
    # everything else comes from pemjax/configs/<task>.toml (all extend mamujoco.toml)
    return load_config(env, algo, {"total_steps": steps, "seeds": seeds})


def results_table(rows: Sequence[Dict[str, Any]]) -> str:
    lines = ["| task | algo | steps/seed | seeds | final eval return (mean ± 95% CI) | per seed | train env-steps/s "
             "| compile s | wall s |",
             "|---|---|---:|---:|---|---|---:|---:|---:|"]
    for r in rows:
        per_seed = ", ".join(f"{v:.0f}" for v in r["final_per_seed"])
        lines.append(f"| {r['env']} | {_study.label(r['algo'])} | {r['steps_per_seed']:,} | {r['seeds']} | "
                     f"{r['final_mean']:.1f} ± {r['final_ci95']:.1f} | {per_seed} | {r['steps_per_second']:,.0f} | "
                     f"{r['compile_s']:.0f} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def plot_curves(rows: Sequence[Dict[str, Any]], path: Path) -> None:
    tasks = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = _study.panels(len(tasks))
    for ax, task in zip(axes, tasks):
        for r in (r for r in rows if r["env"] == task):
            _study.plot_mean_ci(ax, r, "eval_return")
        ax.set_title(f"{task} (brax generalized), mean ± 95% CI")
        ax.set_xlabel("environment steps per seed")
        ax.set_ylabel("eval team return (1000-step episodes)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    from pemjax.runner import save_figure
    save_figure(fig, path)


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    rows = []
    for (env, algo), cfg in a.configs.items():
        print(f"== {env} / {_study.label(algo)}: {cfg.seeds} seeds x {cfg.num_iterations * cfg.batch_size:,} steps",
              flush=True)
        rows.append(_study.train_row(cfg, runs_root, not a.no_progress, "eval_return"))
        r = rows[-1]
        print(f"   final eval return {r['final_mean']:.1f} ± {r['final_ci95']:.1f}, {r['steps_per_second']:,.0f} "
              f"env-steps/s, compile {r['compile_s']:.0f} s, wall {r['wall_s']:.0f} s", flush=True)
    print()
    print(results_table(rows))
    print(f"reference: {HARL_REFERENCE['source']}: HAPPO ≈ {HARL_REFERENCE['return']} on {HARL_REFERENCE['task']} "
          f"after {HARL_REFERENCE['steps']:,} steps; this study ran {a.steps:,} steps per seed "
          f"({a.steps / HARL_REFERENCE['steps']:.1%} of that)")
    result = {"args": {"steps": a.steps, "seeds": a.seeds, "envs": a.envs, "algos": a.algos},
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "harl_reference": HARL_REFERENCE,
              "config_note": "per-task defaults from pemjax/configs/<task>.toml; only total_steps and seeds set here",
              "machine": {"cpu_count": os.cpu_count()}, "runs": rows}
    _study.write_json(out_dir / "mamujoco_study.json", result)
    plot_curves(rows, out_dir / "mamujoco_study.png")
    print(f"wrote {out_dir / 'mamujoco_study.json'} and {out_dir / 'mamujoco_study.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
