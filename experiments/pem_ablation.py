"""PEM ablation on spread: every PEM reading x momentum beta, against plain HAPPO and against the
matched-bonus control of every point, 8 seeds per point, one compile per mode (the points are a sweep).

Modes (HAPPO's update throughout): ``off`` = plain HAPPO, whose entropy bonus is swept over the
default 0.01 and over the *effective entropy gain* (docs/PEM.md) of every PEM reading in ``--modes``
(of all three when ``--modes off`` alone) at every beta of ``--betas``:
``scalar/paper`` pushes the entropy with an alternating sign whose mean is (1 - beta) / 2 (0.05 at
beta 0.9), ``scalar/pnm`` with the constant (1 + beta)(1 - beta^2) / N(beta) (0.1717), ``gradient``
passes slow entropy-gradient components with gain 1 / N(beta) (0.4757), N(b) = sqrt((1+b)^2 + b^2);
gains that coincide are trained once. So a PEM effect can be told from "a bigger bonus" at every
point. The three PEM readings each sweep ``--betas``.

For every point: the final deterministic evaluation (mean ± 95% CI, IQM with bootstrap CI), and
the probability (with bootstrap CI) that it beats plain HAPPO (entropy bonus 0.01) and its own
matched control (the ``off`` point with the reading's gain at that beta). JSON and a figure (final
return vs beta per mode, each mode's matched controls beside it, plain HAPPO as a line).

    python experiments/pem_ablation.py [--steps 1e6] [--seeds 8] [--betas 0,0.5,0.9,0.99]
        [--mpe-version v2|v3] [--modes off,paper,pnm,gradient] [--resume]
        [--out experiments/results/pem_ablation] [--runs runs/pem_ablation] [--no-progress]

Writes ``pem_ablation.json`` / ``.png``; the run directories keep every iteration's per-agent
entropies, which ``experiments/entropy_noise.py`` reads.
"""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

import _study  # the sibling module: this script's directory is first on sys.path

if __name__ == "__main__":
    _study.single_threaded_eigen()

from pemjax.host.atomic import save_figure, write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, comma_list, failer  # noqa: E402
from pemjax.config import ConfigError, load_config  # noqa: E402
from pemjax.analysis.stats import iqm_ci, mean_ci95, probability_of_improvement_ci  # noqa: E402

MODES = ("off", "paper", "pnm", "gradient")
BETA_REF = 0.9
fail = failer("pem_ablation")


def pnm_norm(b: float) -> float:
    return math.sqrt((1 + b) ** 2 + b ** 2)


def effective_gain(mode: str, beta: float) -> float:
    """The entropy gain of a PEM reading (docs/PEM.md; coef = 1): what ``off`` needs as its
    entropy_coef to push the entropy as hard on average."""
    if mode == "paper":
        return (1 - beta) / 2                      # mean of +(1+b)(1-b) and -b(1-b)
    if mode == "pnm":
        return (1 + beta) * (1 - beta ** 2) / pnm_norm(beta)
    if mode == "gradient":
        return 1 / pnm_norm(beta)                  # DC gain of the filter (beta0 = beta)
    raise ValueError(mode)


def matched_gain(mode: str, beta: float) -> float:
    """The ``off`` mode's entropy_coef that matches PEM reading ``mode`` at ``beta`` (4 decimals)."""
    return round(effective_gain(mode, beta), 4)


def control_coefs(modes: Sequence[str], betas: Sequence[float] = (BETA_REF,)) -> List[float]:
    """The ``off`` mode's entropy bonuses: HAPPO's 0.01, then the matched gain of each PEM reading in
    ``modes`` (of every reading when ``modes`` names none) at each of ``betas``, each value once."""
    pem_modes = [m for m in MODES[1:] if m in modes] or list(MODES[1:])
    out = [0.01]
    for m in pem_modes:
        for b in betas:
            g = matched_gain(m, b)
            if g not in out:
                out.append(g)
    return out


def mode_config(mode: str, env: str, steps: int, seeds: int, betas: Sequence[float], version: str,
                modes: Sequence[str] = MODES):
    base = {"total_steps": steps, "seeds": seeds, "env_kwargs": {"continuous": True, "version": version}}
    if mode == "off":
        return load_config(env, "happo", {**base, "sweep": {"entropy_coef": control_coefs(modes, betas)}})
    pem = {"mode": "gradient"} if mode == "gradient" else {"mode": "scalar", "roles": mode}
    return load_config(env, "pem_happo", {**base, "pem": pem, "sweep": {"pem.beta": list(betas)}})


def parse_args(argv=None):
    p = OneLineParser(prog="pem_ablation", description=__doc__.splitlines()[0])
    p.add_argument("--steps", default="1e6", help="environment steps per seed (default 1e6)")
    p.add_argument("--seeds", type=int, default=8, help="seeds per point (default 8)")
    p.add_argument("--betas", default="0,0.5,0.9,0.99", help="momentum values of the PEM readings (default 0,0.5,0.9,0.99)")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, from: {', '.join(MODES)}")
    p.add_argument("--mpe-version", choices=("v2", "v3"), default="v2", help="MPE version of spread (default v2)")
    p.add_argument("--resume", action="store_true", help="keep the modes already in pem_ablation.json (same budget)")
    p.add_argument("--out", default=str(_study.RESULTS / "pem_ablation"),
                   help="results directory (default experiments/results/pem_ablation)")
    p.add_argument("--runs", default=str(_study.ROOT / "runs" / "pem_ablation"), help="run-directory root")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    a.steps = _study.parse_steps(a.steps, fail, example="1e6")
    _study.check_seeds(a.seeds, fail)
    a.modes = comma_list(a.modes, "--modes", MODES, fail)
    try:
        a.betas = [float(b) for b in a.betas.split(",") if b.strip()]
    except ValueError:
        fail(f"--betas {a.betas!r} must be comma-separated numbers in [0, 1), e.g. 0,0.5,0.9")
    if not a.betas:
        fail("--betas is empty; give momentum values in [0, 1), e.g. 0,0.5,0.9")
    try:
        a.configs = {m: mode_config(m, "spread", a.steps, a.seeds, a.betas, a.mpe_version, a.modes) for m in a.modes}
    except ConfigError as e:
        fail(str(e))
    return a


def point_rows(mode: str, row: Dict[str, Any], cfg) -> List[Dict[str, Any]]:
    """One row per sweep point of a mode's run: its finals over seeds and their statistics."""
    curve = np.asarray(row["curve_eval_return"], np.float64)      # [points * seeds, evals]
    s, out = cfg.seeds, []
    for p, values in enumerate(cfg.sweep_points()):
        finals = curve[p * s:(p + 1) * s, -1]
        mean, ci = mean_ci95(finals)
        iqm, (lo, hi) = iqm_ci(finals)
        out.append({"mode": mode, **{k.replace("pem.", ""): v for k, v in values.items()},
                    "final_mean": float(mean), "final_ci95": float(ci), "iqm": iqm, "iqm_ci95": [lo, hi],
                    "finals": finals.tolist(), "curve_mean": curve[p * s:(p + 1) * s].mean(axis=0).tolist()})
    return out


def comparisons(points: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """P(point beats plain HAPPO) and P(point beats its matched control), with bootstrap CIs."""
    off = {round(p["entropy_coef"], 4): np.asarray(p["finals"]) for p in points if p["mode"] == "off"}
    plain = off.get(0.01)
    out = []
    for p in (p for p in points if p["mode"] != "off"):
        x = np.asarray(p["finals"])
        row = {"mode": p["mode"], "beta": p["beta"]}
        if plain is not None:
            row["p_vs_happo"], row["p_vs_happo_ci95"] = probability_of_improvement_ci(x, plain)
        gain = matched_gain(p["mode"], p["beta"])
        control = off.get(gain)
        if control is not None:
            row["control_entropy_coef"] = gain
            row["p_vs_control"], row["p_vs_control_ci95"] = probability_of_improvement_ci(x, control)
        out.append(row)
    return out


def table(points, comps) -> str:
    comp = {(c["mode"], c["beta"]): c for c in comps}
    lines = ["| mode | beta / entropy_coef | final eval return (mean ± 95% CI) | IQM [95% CI] | "
             "P(> HAPPO) [CI] | P(> matched control) [CI] |", "|---|---|---|---|---|---|"]
    for p in points:
        c = comp.get((p["mode"], p.get("beta")), {})
        vs = (f"{c['p_vs_happo']:.2f} [{c['p_vs_happo_ci95'][0]:.2f}, {c['p_vs_happo_ci95'][1]:.2f}]"
              if "p_vs_happo" in c else "—")
        ctl = (f"{c['p_vs_control']:.2f} [{c['p_vs_control_ci95'][0]:.2f}, {c['p_vs_control_ci95'][1]:.2f}]"
               f" (entropy_coef {c['control_entropy_coef']:g})" if "p_vs_control" in c else "—")
        knob = f"entropy_coef={p['entropy_coef']:g}" if p["mode"] == "off" else f"beta={p['beta']:g}"
        lines.append(f"| {p['mode']} | {knob} | {p['final_mean']:.2f} ± {p['final_ci95']:.2f} | "
                     f"{p['iqm']:.2f} [{p['iqm_ci95'][0]:.2f}, {p['iqm_ci95'][1]:.2f}] | {vs} | {ctl} |")
    return "\n".join(lines)


def plot(points, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    off = {round(p["entropy_coef"], 4): p for p in points if p["mode"] == "off"}
    for i, mode in enumerate(m for m in MODES[1:] if any(p["mode"] == m for p in points)):
        ps = sorted((p for p in points if p["mode"] == mode), key=lambda p: p["beta"])
        b = [p["beta"] for p in ps]
        ax.errorbar(b, [p["final_mean"] for p in ps], yerr=[p["final_ci95"] for p in ps], marker="o", capsize=3,
                    color=f"C{i}", label=f"scalar/{mode}" if mode != "gradient" else "gradient")
        ctl = [(p["beta"], off[matched_gain(mode, p["beta"])]) for p in ps if matched_gain(mode, p["beta"]) in off]
        if ctl:
            ax.errorbar([c[0] + 0.01 for c in ctl], [c[1]["final_mean"] for c in ctl],
                        yerr=[c[1]["final_ci95"] for c in ctl], marker="s", mfc="none", ls=":", capsize=2,
                        color=f"C{i}", alpha=0.7, label=f"matched controls of {'gradient' if mode == 'gradient' else 'scalar/' + mode}")
    if 0.01 in off:
        ax.axhline(off[0.01]["final_mean"], ls="--", lw=1, color="k", label="HAPPO, entropy_coef=0.01")
    ax.set_xlabel("beta")
    ax.set_ylabel("final eval team return (mean ± 95% CI)")
    ax.set_title("PEM ablation on spread")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    json_path = out_dir / "pem_ablation.json"
    keys = ("steps", "seeds", "betas", "mpe_version")
    previous = _study.previous_rows(json_path, a, fail, keys=keys) if a.resume else []
    runs = {r["mode"]: r for r in previous}
    for mode, cfg in a.configs.items():
        if mode == "off" and mode in runs and not set(cfg.sweep["entropy_coef"]) <= \
                {p["entropy_coef"] for p in runs[mode]["points"]}:
            print(f"== off: the kept run swept entropy_coef {[p['entropy_coef'] for p in runs[mode]['points']]}, "
                  f"these modes need {list(cfg.sweep['entropy_coef'])}: trained again", flush=True)
            del runs[mode]
        if mode in runs:
            print(f"== {mode}: kept from {json_path}", flush=True)
            continue
        print(f"== {mode}: {len(cfg.sweep_points())} points x {cfg.seeds} seeds x {a.steps:,} steps, one compile",
              flush=True)
        row = _study.train_row(cfg, runs_root, not a.no_progress, "eval_return")
        row["mode"], row["points"] = mode, point_rows(mode, row, cfg)
        runs[mode] = row
        write_json(json_path, result(a, runs))      # after every mode: --resume continues
    res = result(a, runs)
    print(table(res["points"], res["comparisons"]))
    write_json(json_path, res)
    plot(res["points"], out_dir / "pem_ablation.png")
    print(f"wrote {json_path} and {out_dir / 'pem_ablation.png'}")
    return 0


def result(a, runs: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    points = [p for m in MODES if m in runs for p in runs[m]["points"]]
    return {"args": {"steps": a.steps, "seeds": a.seeds, "betas": a.betas, "modes": a.modes,
                     "mpe_version": a.mpe_version},
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "matched_gains": {m: {str(b): matched_gain(m, b) for b in a.betas} for m in MODES[1:]},
            "runs": [runs[m] for m in MODES if m in runs], "points": points, "comparisons": comparisons(points)}


if __name__ == "__main__":
    sys.exit(main())
