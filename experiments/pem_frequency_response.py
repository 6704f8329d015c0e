"""Measured frequency response of the three PEM modes (off / scalar / gradient).

Each mode is driven with sinusoids at frequencies 0..Nyquist (several phases), and we measure
what comes out:

- *gradient gain*: what reaches the parameters per unit of entropy gradient. For the loss-based
  modes (off, scalar) we model ``H_t(theta) = h_t + s_t * theta`` and take ``d term / d theta``
  with ``jax.grad`` through ``pemjax.entropy_term``; for the gradient mode we feed ``g_t = s_t``
  to ``pemjax.pem_gradient`` and read its output.
- *logged-term gain*: the value of the scalar term per unit of entropy signal ``h_t`` (what a
  training curve of "the entropy bonus" shows).

Both systems are periodic with period 2 (odd/even buffers), so a sinusoid at ``w`` comes out at
``w`` ("in-band") and at its mirror ``pi - w``; we report the total RMS gain and both parts.
All gains are absolute (per unit input); the plain bonus ``off`` has gain ``c_entropy``.

    python experiments/pem_frequency_response.py [--beta 0.9] [--out path.png]
"""
from __future__ import annotations

import math
import sys
from typing import Dict, Optional, Sequence

import numpy as np

import jax
import jax.numpy as jnp

from pemjax import entropy_term, pem_gradient, pem_init
from pemjax.host.atomic import save_figure
from pemjax.cli.util import OneLineParser

SCALAR_MODES = {"off": ("off", "paper"), "paper": ("scalar", "paper"), "pnm": ("scalar", "pnm")}


def _drive(omegas: np.ndarray, n_steps: int, n_phases: int) -> np.ndarray:
    """``[T, W, P]`` sinusoids ``cos(w t + phi)``, phases spread over a full turn."""
    t = np.arange(n_steps)[:, None, None]
    phi = (2.0 * np.pi * np.arange(n_phases) / n_phases)[None, None, :]
    return np.cos(omegas[None, :, None] * t + phi).astype(np.float32)


def _scalar_outputs(x: jnp.ndarray, mode: str, roles: str, beta: float, c_entropy: float, coef: float):
    """Per-step ``(d term / d theta, term)`` for ``H_t = x_t + x_t * theta`` at ``theta = 0``."""

    def step(state, x_t):
        def term_sum(theta):
            term, new = entropy_term(state, x_t + x_t * theta, mode=mode, beta=beta,
                                     c_entropy=c_entropy, roles=roles, coef=coef)
            return term.sum(), (term, new)  # states are independent, so the sum's grad is per state

        grad, (term, new) = jax.grad(term_sum, has_aux=True)(jnp.zeros_like(x_t))
        return new, (grad, term)

    _, (grads, terms) = jax.lax.scan(step, pem_init(x.shape[1:]), x)
    return grads, terms


def _gradient_outputs(x: jnp.ndarray, beta: float, beta0: Optional[float], c_entropy: float, coef: float):
    tx = pem_gradient(beta=beta, beta0=beta0, c_entropy=c_entropy, coef=coef)

    def step(state, g):
        d, state = tx.update(g, state)
        return state, d

    _, d = jax.lax.scan(step, tx.init(x[0]), x)
    return d


def _gains(out: np.ndarray, inp: np.ndarray, omegas: np.ndarray) -> Dict[str, np.ndarray]:
    """RMS, in-band and mirror gains over the window, pooled over phases. ``[T, W, P]`` inputs."""
    t = np.arange(out.shape[0])
    res = {"rms": [], "in_band": [], "mirror": []}
    for w_i, w in enumerate(omegas):
        o, x = out[:, w_i, :].astype(np.float64), inp[:, w_i, :].astype(np.float64)
        in_power = np.sum(x**2)
        res["rms"].append(math.sqrt(np.sum(o**2) / in_power))
        for key, freq in (("in_band", w), ("mirror", np.pi - w)):
            basis = np.stack([np.cos(freq * t), np.sin(freq * t)], axis=1)
            coeffs, *_ = np.linalg.lstsq(basis, o, rcond=1e-9)
            res[key].append(math.sqrt(np.sum((basis @ coeffs) ** 2) / in_power))
    return {k: np.asarray(v) for k, v in res.items()}


def measure(beta: float = 0.9, beta0: Optional[float] = None, c_entropy: float = 0.01, coef: float = 1.0,
            omegas: Optional[Sequence[float]] = None, n_steps: int = 4000, n_phases: int = 8) -> Dict:
    """Gains of every mode at ``omegas`` (rad/step), over the second half of ``n_steps``."""
    omegas = np.linspace(0.0, np.pi, 21) if omegas is None else np.asarray(omegas, np.float64)
    x = _drive(omegas, n_steps, n_phases)
    window = slice(n_steps // 2, None)
    result = {"omegas": omegas, "beta": beta, "beta0": beta if beta0 is None else beta0,
              "c_entropy": c_entropy, "coef": coef}
    for name, (mode, roles) in SCALAR_MODES.items():
        fn = jax.jit(lambda x, mode=mode, roles=roles: _scalar_outputs(x, mode, roles, beta, c_entropy, coef))
        grads, terms = (np.asarray(a) for a in fn(jnp.asarray(x)))
        result[f"{name}/grad"] = _gains(grads[window], x[window], omegas)
        result[f"{name}/logged"] = _gains(terms[window], x[window], omegas)
    d = np.asarray(jax.jit(lambda x: _gradient_outputs(x, beta, beta0, c_entropy, coef))(jnp.asarray(x)))
    result["gradient/grad"] = _gains(d[window], x[window], omegas)
    return result


def pnm_transfer(omegas: np.ndarray, beta: float, beta0: float, coef: float) -> np.ndarray:
    """|H(e^{iw})| of the gradient mode: the just-updated buffer obeys m(t) = b^2 m(t-2) + (1-b^2) g(t)
    and the other buffer holds m(t-1), so d = ((1+b0) m(t) - b0 m(t-1)) / N(b0) is time invariant."""
    z = np.exp(1j * np.asarray(omegas))
    m = (1 - beta**2) / (1 - beta**2 * z**-2)
    return np.abs(coef * m * ((1 + beta0) - beta0 / z) / math.hypot(1 + beta0, beta0))


def table(r: Dict) -> str:
    """Markdown table of the measured gains (plus the gradient mode's closed-form |H|)."""
    cols = [("off grad", "off/grad", "rms"),
            ("paper grad rms", "paper/grad", "rms"), ("paper grad in-band", "paper/grad", "in_band"),
            ("paper grad mirror", "paper/grad", "mirror"),
            ("pnm grad", "pnm/grad", "rms"),
            ("gradient rms", "gradient/grad", "rms"), ("gradient in-band", "gradient/grad", "in_band"),
            ("gradient mirror", "gradient/grad", "mirror"),
            ("paper logged", "paper/logged", "rms"), ("pnm logged", "pnm/logged", "rms")]
    formula = pnm_transfer(r["omegas"], r["beta"], r["beta0"], r["coef"])
    lines = ["| w/pi | " + " | ".join(c[0] for c in cols) + " | gradient formula |",
             "|" + "---|" * (len(cols) + 2)]
    for i, w in enumerate(r["omegas"]):
        vals = " | ".join(f"{r[k][g][i]:.4f}" for _, k, g in cols)
        lines.append(f"| {w / np.pi:.2f} | {vals} | {formula[i]:.4f} |")
    return "\n".join(lines)


def closed_form(r: Dict) -> str:
    """The spec's identities for the same hyper-parameters, to read the table against."""
    b, b0, c, k = r["beta"], r["beta0"], r["c_entropy"], r["coef"]
    n, n0 = math.hypot(1 + b, b), math.hypot(1 + b0, b0)
    return (f"closed form (beta={b}, beta0={b0}, c_entropy={c}, coef={k}): off d term/dH = {c:.4f}; "
            f"paper d term/dH = {k * (1 + b) * (1 - b):.4f} at odd t, {-k * b * (1 - b):.4f} at even t; "
            f"pnm d term/dH = {k * (1 + b) * (1 - b * b) / n:.4f} at every t; "
            f"gradient DC gain {k / n0:.4f}, Nyquist gain {k * (1 + 2 * b0) / n0:.4f}")


def plot(r: Dict, path: str, extra_betas: Sequence[float] = (0.0, 0.5, 0.99), n_steps: int = 4000) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = r["omegas"] / np.pi
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    ax = axes[0]
    ax.plot(w, r["off/grad"]["rms"], "k-", label="off (c_entropy)")
    ax.plot(w, r["paper/grad"]["rms"], "C0-", label="scalar/paper rms")
    ax.plot(w, r["paper/grad"]["in_band"], "C0--", label="scalar/paper in-band")
    ax.plot(w, r["pnm/grad"]["rms"], "C1-", label="scalar/pnm")
    ax.plot(w, r["gradient/grad"]["rms"], "C2-", label="gradient rms")
    ax.plot(w, r["gradient/grad"]["in_band"], "C2--", label="gradient in-band")
    ax.set(yscale="log", xlabel="frequency w/pi", ylabel="gain to parameters (per unit grad H)",
           title=f"what reaches the parameters (beta={r['beta']})")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(w, r["off/logged"]["rms"], "k-", label="off: c_entropy * H")
    ax.plot(w, r["paper/logged"]["rms"], "C0-", label="scalar/paper")
    ax.plot(w, r["pnm/logged"]["rms"], "C1-", label="scalar/pnm")
    ax.set(xlabel="frequency w/pi", ylabel="gain of the logged term (per unit H)",
           title="value of the term (changes the log, not the gradient)")
    ax.legend(fontsize=8)
    ax = axes[2]
    for i, b in enumerate((r["beta"],) + tuple(extra_betas)):
        rb = r if i == 0 else measure(beta=b, beta0=None, c_entropy=r["c_entropy"], coef=r["coef"],
                                      omegas=r["omegas"], n_steps=n_steps)
        ax.plot(w, rb["gradient/grad"]["in_band"], f"C{i}-", label=f"beta=beta0={b}")
    ax.set(xlabel="frequency w/pi", ylabel="gain per unit grad H",
           title="gradient mode (PNM filter) vs beta; LTI, so rms = in-band")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.set_dpi(110)
    save_figure(fig, path)


def main(argv: Optional[Sequence[str]] = None) -> Dict:
    p = OneLineParser(prog="pem_frequency_response", description=__doc__.split("\n")[0])
    p.add_argument("--beta", type=float, default=0.9)
    p.add_argument("--beta0", type=float, default=None)
    p.add_argument("--c-entropy", type=float, default=0.01)
    p.add_argument("--coef", type=float, default=1.0)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--freqs", type=int, default=21, help="number of frequencies from 0 to Nyquist")
    p.add_argument("--out", default="experiments/results/pem_frequency_response/pem_frequency_response.png")
    p.add_argument("--no-extra-betas", action="store_true", help="plot only --beta in the third panel")
    a = p.parse_args(argv)
    r = measure(beta=a.beta, beta0=a.beta0, c_entropy=a.c_entropy, coef=a.coef,
                omegas=np.linspace(0.0, np.pi, a.freqs), n_steps=a.steps)
    print(table(r))
    print()
    print(closed_form(r))
    plot(r, a.out, extra_betas=() if a.no_extra_betas else (0.0, 0.5, 0.99), n_steps=a.steps)
    print(f"plot written to {a.out}")
    return r


if __name__ == "__main__":
    main(sys.argv[1:])
