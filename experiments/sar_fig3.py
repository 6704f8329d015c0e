"""SAR Fig. 3: normalized return against env steps on sar (continuous) and sar_discrete, PEM+MAPPO
beside the paper's baselines (MASAC continuous; DDQN and QMIX discrete) and HAPPO / PEM+HAPPO,
with the env options of the SAR config switched off one at a time (variants), beside the scripted
and random policies.

Every cell (env, algo, variant) is one ``pemjax.host.runner.run_training`` call that trains all seeds at
once (outputs under ``runs/sar_fig3/``) with the env's defaults from ``pemjax/configs/<env>.toml``;
only the budget, the seeds and the variant's env keywords change. Variants: ``default`` (the config
file as it is: nearest-first victim slots and potential-based shaping), ``no-shaping`` (shaping
weights 0), ``fixed-order`` (victim slots in index order), ``plain`` (both off: the env's own
defaults).
Algorithms that do not fit an env's action space (MASAC on discrete actions, DDQN / QMIX on
continuous ones) are skipped with a note. The scripted and random policies are evaluated here too
(256 episodes each).

Outputs (written after every cell; ``--resume`` keeps finished cells): ``sar_fig3.json`` (table,
per-seed finals, curves of the normalized return and of the diagnostics: detected fraction,
reached fraction, collisions, unshaped task return), ``sar_fig3.png`` (normalized return, mean ±
95% CI over seeds, one panel per env, baselines and goals drawn in) and
``sar_fig3_diagnostics.png`` (one row per diagnostic, one column per env).

Goals (issue 16): sar >= 0.8 and sar_discrete >= 0.6 final deterministic-evaluation normalized
return, mean over >= 4 seeds, for PEM+MAPPO or PEM+HAPPO, within 20M steps per seed.

    python experiments/sar_fig3.py [--steps 3e6] [--seeds 4] [--envs sar,sar_discrete]
        [--algos default] [--variants default,no-shaping,fixed-order] [--resume] [--out experiments/results/sar_fig3]
        [--runs runs/sar_fig3] [--baseline-episodes 256] [--no-progress]
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, Sequence

import _study  # the sibling module: this script's directory is first on sys.path

if __name__ == "__main__":
    _study.single_threaded_eigen()

from pemjax.host.atomic import write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, comma_list, failer  # noqa: E402
from pemjax.config import ALGOS, ConfigError, load_config  # noqa: E402
from pemjax.analysis.stats import mean_ci95  # noqa: E402

ENVS = ("sar", "sar_discrete", "sar_swarm")
DEFAULT_ENVS = ("sar", "sar_discrete")
#: Fig. 3's algorithms per action space, plus HAPPO and PEM+HAPPO
DEFAULT_ALGOS = {"continuous": ("pem_mappo", "mappo", "masac", "happo", "pem_happo"),
                 "discrete": ("pem_mappo", "ddqn", "qmix", "happo", "pem_happo")}
#: algorithms tied to one action space
ONLY = {"masac": "continuous", "matd3": "continuous", "hatd3": "continuous", "ddqn": "discrete", "qmix": "discrete"}
SHAPING_KEYS = ("shape_approach", "shape_progress", "shape_coverage")
#: variant -> env keywords set on top of the config file's
VARIANTS = {"default": {}, "no-shaping": {k: 0.0 for k in SHAPING_KEYS}, "fixed-order": {"victim_order": "fixed"},
            "plain": {**{k: 0.0 for k in SHAPING_KEYS}, "victim_order": "fixed"}}
DEFAULT_STEPS = "3e6"
#: the goals: final normalized return, mean over seeds, of the best PEM variant
GOALS = {"sar": 0.8, "sar_discrete": 0.6}
GOAL_ALGOS = ("pem_mappo", "pem_happo")
#: end-of-episode diagnostics the SAR env reports (eval_<name>), kept as curves
DIAGNOSTICS = ("eval_detected_fraction", "eval_reached_fraction", "eval_collisions", "eval_task_return")
fail = failer("sar_fig3")


def action_space(env: str) -> str:
    return "discrete" if env == "sar_discrete" else "continuous"


def parse_args(argv=None):
    p = OneLineParser(prog="sar_fig3", description=__doc__.splitlines()[0])
    p.add_argument("--steps", default=DEFAULT_STEPS, help=f"environment steps per seed (default {DEFAULT_STEPS})")
    p.add_argument("--seeds", type=int, default=4, help="seeds per cell, trained at once (default 4)")
    p.add_argument("--envs", default=",".join(DEFAULT_ENVS), help="comma-separated, from: " + ", ".join(ENVS))
    p.add_argument("--algos", default="default",
                   help="comma-separated, from: " + ", ".join(ALGOS) + "; 'default' = per action space "
                   + "; ".join(f"{k}: {','.join(v)}" for k, v in DEFAULT_ALGOS.items()))
    p.add_argument("--variants", default="default,no-shaping,fixed-order",
                   help="comma-separated, from: " + ", ".join(VARIANTS) + " (default: default,no-shaping,fixed-order)")
    p.add_argument("--resume", action="store_true", help="keep the finished cells of an earlier sar_fig3.json "
                   "made with the same --seeds (whatever their --steps: each row records its budget)")
    p.add_argument("--out", default=str(_study.RESULTS / "sar_fig3"),
                   help="directory for sar_fig3.json / .png (default experiments/results/sar_fig3)")
    p.add_argument("--runs", default=str(_study.ROOT / "runs" / "sar_fig3"),
                   help="root of the per-run output directories (default runs/sar_fig3)")
    p.add_argument("--baseline-episodes", type=int, default=256, help="episodes per baseline policy (default 256)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    a.steps = _study.parse_steps(a.steps, fail, example="3e6")
    _study.check_seeds(a.seeds, fail)
    a.envs = comma_list(a.envs, "--envs", ENVS, fail)
    a.algos = None if a.algos == "default" else comma_list(a.algos, "--algos", ALGOS, fail)
    a.variants = comma_list(a.variants, "--variants", tuple(VARIANTS), fail)
    if a.baseline_episodes < 2:
        fail(f"--baseline-episodes {a.baseline_episodes} must be >= 2 (for a CI)")
    a.skipped, a.configs = [], {}
    try:
        for env in a.envs:
            for algo in (a.algos or DEFAULT_ALGOS[action_space(env)]):
                if ONLY.get(algo, action_space(env)) != action_space(env):
                    a.skipped.append((env, algo))
                    continue
                for variant in a.variants:
                    a.configs[(env, algo, variant)] = config_for(env, algo, a.steps, a.seeds, variant)
    except ConfigError as e:
        fail(str(e))
    if not a.configs:
        fail("no (env, algo) pair fits: MASAC/MATD3/HATD3 need continuous actions (sar, sar_swarm), "
             "DDQN/QMIX discrete ones (sar_discrete)")
    return a


def config_for(env: str, algo: str, steps: int, seeds: int, variant: str = "default"):
    """The env's config file, the budget, and the variant's env keywords."""
    cfg = load_config(env, algo, {"total_steps": steps, "seeds": seeds})
    if VARIANTS[variant]:
        cfg = dataclasses.replace(cfg, env_kwargs={**cfg.env_kwargs, **VARIANTS[variant]})
    return cfg


def shaping_of(cfg) -> str:
    return "on" if any(float(cfg.env_kwargs.get(k, 0.0)) for k in SHAPING_KEYS) else "off"


def variant_of(cfg) -> str:
    """The variant a config is, read from its env keywords (shaping on/off x victim order)."""
    order = cfg.env_kwargs.get("victim_order", "fixed")
    return {("on", "nearest"): "default", ("off", "nearest"): "no-shaping",
            ("on", "fixed"): "fixed-order", ("off", "fixed"): "plain"}[(shaping_of(cfg), order)]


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


def cell_label(row: Dict[str, Any]) -> str:
    return f"{_study.label(row['algo'])}{'' if row['variant'] == 'default' else ' (' + row['variant'] + ')'}"


def goal_verdicts(rows: Sequence[Dict[str, Any]], envs: Sequence[str]) -> Dict[str, str]:
    """Per env with a goal: met / missed by the best PEM variant's final mean."""
    out = {}
    for env in envs:
        if env not in GOALS:
            continue
        cand = [r for r in rows if r["env"] == env and r["algo"] in GOAL_ALGOS]
        if not cand:
            continue
        best = max(cand, key=lambda r: r["final_mean"])
        gap = GOALS[env] - best["final_mean"]
        verdict = "met" if gap <= 0 else f"missed by {gap:.3f}"
        out[env] = f"{verdict} (best: {cell_label(best)} {best['final_mean']:.3f} ± {best['final_ci95']:.3f}, goal {GOALS[env]:g})"
    return out


def results_table(rows: Sequence[Dict[str, Any]], base: Dict[str, Dict[str, Dict[str, float]]]) -> str:
    lines = ["| env | algo | variant | steps/seed | seeds | final eval normalized return (mean ± 95% CI) | per seed "
             "| detected | reached | collisions/episode | scripted | random | wall s | env-steps/s |",
             "|---|---|---|---:|---:|---|---|---:|---:|---:|---|---|---:|---:|"]
    for r in rows:
        b = base[r["env"]]
        last = {k: float(sum(c[-1] for c in r[f"curve_{k}"]) / len(r[f"curve_{k}"])) for k in DIAGNOSTICS}
        lines.append(f"| {r['env']} | {_study.label(r['algo'])} | {r['variant']} | {r['steps_per_seed']:,} | "
                     f"{r['seeds']} | {r['final_mean']:.3f} ± {r['final_ci95']:.3f} | "
                     f"{', '.join(f'{v:.2f}' for v in r['final_per_seed'])} | "
                     f"{last['eval_detected_fraction']:.2f} | {last['eval_reached_fraction']:.2f} | "
                     f"{last['eval_collisions']:.1f} | "
                     f"{b['scripted']['mean']:.3f} ± {b['scripted']['ci95']:.3f} | "
                     f"{b['random']['mean']:.3f} ± {b['random']['ci95']:.3f} | {r['wall_s']:.0f} | "
                     f"{r['steps_per_second']:,.0f} |")
    return "\n".join(lines)


def pem_comparisons(rows: Sequence[Dict[str, Any]]):
    """P(PEM+X's final normalized return > X's) with its bootstrap 95% CI and the difference of the
    mean finals, per env, over the ``default`` variant's cells."""
    import numpy as np
    finals = {(r["env"], r["algo"]): np.asarray(r["final_per_seed"], np.float64)
              for r in rows if r["variant"] == "default"}
    return _study.pem_comparisons(finals, list(dict.fromkeys(r["env"] for r in rows)))


def comparison_lines(comps) -> list:
    return [f"P({_study.label(c['pem'])} > {_study.label(c['base'])}) on {c['env']}: {c['p']:.2f} "
            f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}], final difference {c['final_diff']:+.3f} ({c['seeds']} seeds each)"
            for c in comps]


def plot_curves(rows, base, path: Path) -> None:
    def decorate(ax, env):
        for name, style in (("scripted", "--"), ("random", ":")):
            ax.axhline(base[env][name]["mean"], color="k", ls=style, lw=1,
                       label=f"{name} {base[env][name]['mean']:.3f}")
        if env in GOALS:
            ax.axhline(GOALS[env], color="tab:red", ls="-.", lw=1, label=f"goal {GOALS[env]:g}")
        ax.set_title(f"{env}, mean ± 95% CI over seeds")
        ax.set_ylabel("eval normalized return (rescued / victims)")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(loc="upper left", fontsize=7)

    _study.plot_panels([dict(r, algo=cell_label(r)) for r in rows], "eval_normalized_return", decorate, path)


def plot_diagnostics(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pemjax.host.atomic import save_figure

    env_names = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = plt.subplots(len(DIAGNOSTICS), len(env_names), figsize=(5.5 * len(env_names), 2.6 * len(DIAGNOSTICS)),
                             dpi=100, squeeze=False, sharex="col")
    for col, env in enumerate(env_names):
        for row_i, key in enumerate(DIAGNOSTICS):
            ax = axes[row_i][col]
            for r in (r for r in rows if r["env"] == env):
                _study.plot_mean_ci(ax, dict(r, algo=cell_label(r)), key)
            ax.set_ylabel(key.removeprefix("eval_").replace("_", " "))
            ax.grid(alpha=0.3)
            if row_i == 0:
                ax.set_title(f"{env}: deterministic evaluation, per episode")
                ax.legend(fontsize=6)
        axes[-1][col].set_xlabel("environment steps per seed")
    fig.tight_layout()
    save_figure(fig, path)


def run_one(cfg, runs_root: Path, progress: bool) -> Dict[str, Any]:
    row = _study.train_row(cfg, runs_root, progress, "eval_normalized_return", extra_curves=DIAGNOSTICS)
    row["variant"], row["shaping"] = variant_of(cfg), shaping_of(cfg)
    row["victim_order"] = cfg.env_kwargs.get("victim_order", "fixed")
    row["env_kwargs"] = dict(cfg.env_kwargs)
    return row


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    json_path = out_dir / "sar_fig3.json"
    for env, algo in a.skipped:
        print(f"== {env} / {_study.label(algo)}: skipped ({algo} needs {ONLY[algo]} actions)", flush=True)
    base = {}
    for env in a.envs:
        base[env] = baselines(env, a.baseline_episodes)
        print(f"== {env} baselines ({a.baseline_episodes} episodes): "
              + ", ".join(f"{k} {v['mean']:.3f} ± {v['ci95']:.3f}" for k, v in base[env].items()), flush=True)
    # cells of other budgets may stay (each row records its steps per seed); the seed count must match
    rows = _study.previous_rows(json_path, a, fail, keys=("seeds",)) if a.resume else []
    if rows:  # the kept rows' envs keep their baselines (measured by the earlier run) for the figures
        base = {**json.loads(json_path.read_text()).get("baselines", {}), **base}

    def save(rows, complete):
        result = {"goals": {"min_normalized_return": GOALS, "algos": list(GOAL_ALGOS),
                            "verdicts": goal_verdicts(rows, a.envs)},
                  "complete": complete,
                  "args": {"steps": a.steps, "seeds": a.seeds, "envs": a.envs, "algos": a.algos,
                           "variants": a.variants, "baseline_episodes": a.baseline_episodes},
                  "xla_flags": os.environ.get("XLA_FLAGS", ""),
                  "config_note": "per-env defaults from pemjax/configs/<env>.toml; total_steps and seeds set "
                                 "here, and each variant's env keywords: " + json.dumps(VARIANTS),
                  "baselines": base, "runs": rows, "pem_comparisons": pem_comparisons(rows)}
        write_json(json_path, result)
        plot_curves(rows, base, out_dir / "sar_fig3.png")
        plot_diagnostics(rows, out_dir / "sar_fig3_diagnostics.png")

    rows = _study.run_cells(a, json_path, rows, lambda cfg: run_one(cfg, runs_root, not a.no_progress),
                            lambda r: f"final {r['final_mean']:.3f} ± {r['final_ci95']:.3f} "
                                      f"({r['variant']}, {r['wall_s']:.0f} s)",
                            save, key=lambda r: (r["env"], r["algo"], r["variant"]))
    print()
    print(results_table(rows, base))
    for env, verdict in goal_verdicts(rows, a.envs).items():
        print(f"goal {env}: {verdict}")
    for line in comparison_lines(pem_comparisons(rows)):
        print(line)
    print(f"wrote {json_path}, {out_dir / 'sar_fig3.png'} and {out_dir / 'sar_fig3_diagnostics.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
