"""PEM (pemjax/core/pem.py) against the identities of its contract (docs/PEM.md, "The contract") and
loops written from the contract's text.

The references below are plain Python written from the contract, not from the implementation:
the scalar references use the closed sums of paper Eq. 12 (and the PNM analogue with beta^2 per
same-parity step), the gradient reference the contract's recursion.
"""
from __future__ import annotations

import importlib.util
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from pemjax import (PEMState, combine_pem_gradient, entropy_term, pem_finite, pem_gradient,
                    pem_init, pem_update)

BETAS = (0.0, 0.5, 0.9, 0.99)
C_ENT = 0.03  # not the default, so a swapped coefficient shows
COEF = 0.7  # not 1, so a missing / misplaced coef shows


def norm(b: float) -> float:
    return math.sqrt((1 + b) ** 2 + b**2)


# ---- independent references ------------------------------------------------------------------
def ref_scalar_terms(H, beta, c, roles, coef):
    """Eq. 11-15 as closed sums: dH_0 = 0, dH_j = H_j - H_{j-1}."""
    H = [float(h) for h in H]
    dH = [0.0] + [H[j] - H[j - 1] for j in range(1, len(H))]
    out = []
    for t in range(len(H)):
        if t == 0:
            out.append(c * H[0])
            continue
        if roles == "paper":
            m_odd = sum((1 - beta) * beta ** (t - j) * dH[j] for j in range(1, t + 1) if j % 2 == 1)
            m_even = sum((1 - beta) * beta ** (t - j) * dH[j] for j in range(1, t + 1) if j % 2 == 0)
            out.append(coef * ((1 + beta) * m_odd - beta * m_even))
        else:
            def buf(q):  # every later update of the same buffer multiplies by beta^2
                last = t if t % 2 == q else t - 1
                return sum((1 - beta**2) * beta ** (last - j) * dH[j] for j in range(1, t + 1) if j % 2 == q)

            p = t % 2
            out.append(coef * ((1 + beta) * buf(p) - beta * buf(1 - p)) / norm(beta))
    return np.array(out)


def ref_gradient(gs, beta, beta0, c, coef):
    """Spec 'gradient' mode on a list of dicts of numpy arrays."""
    m = {0: {k: np.zeros_like(v) for k, v in gs[0].items()}, 1: {k: np.zeros_like(v) for k, v in gs[0].items()}}
    out = []
    for t, g in enumerate(gs):
        p = t % 2
        for k in g:
            m[p][k] = beta**2 * m[p][k] + (1 - beta**2) * g[k]
        if t == 0:
            out.append({k: coef * c * g[k] for k in g})
        else:
            out.append({k: coef * ((1 + beta0) * m[p][k] - beta0 * m[1 - p][k]) / norm(beta0) for k in g})
    return out


def expected_dterm_dh(t, beta, roles):
    if t == 0:
        return C_ENT
    if roles == "paper":
        return COEF * (1 + beta) * (1 - beta) if t % 2 else -COEF * beta * (1 - beta)
    return COEF * (1 + beta) * (1 - beta**2) / norm(beta)


def scan_terms(H, **kw):
    """Terms and d term/dH_t of a whole sequence, computed inside one jitted lax.scan."""

    def step(state, h):
        (term, new), g = jax.value_and_grad(lambda x: pem_update(state, x, **kw), has_aux=True)(h)
        return new, (term, g)

    return jax.jit(lambda H: jax.lax.scan(step, pem_init(), H))(jnp.asarray(H, jnp.float32))


# ---- scalar mode -------------------------------------------------------------------------------
@pytest.mark.parametrize("roles", ["paper", "pnm"])
@pytest.mark.parametrize("beta", BETAS)
def test_scalar_terms_and_gradients_match_spec_in_scan(roles, beta):
    H = np.random.default_rng(int(beta * 100) + len(roles)).normal(1.5, 0.4, size=41)
    final, (terms, grads) = scan_terms(H, beta=beta, c_entropy=C_ENT, roles=roles, coef=COEF)
    np.testing.assert_allclose(np.asarray(terms), ref_scalar_terms(H, beta, C_ENT, roles, COEF), rtol=2e-5, atol=2e-6)
    want = [expected_dterm_dh(t, beta, roles) for t in range(len(H))]
    np.testing.assert_allclose(np.asarray(grads), want, rtol=1e-5, atol=1e-7)
    assert int(final.t) == len(H)
    np.testing.assert_allclose(float(final.h_prev), H[-1], rtol=1e-6)


@pytest.mark.parametrize("roles", ["paper", "pnm"])
def test_grad_identities_under_jit_vmap_over_a_batch_of_clocks(roles):
    beta = 0.9
    H = np.random.default_rng(3).normal(1.0, 0.3, size=8).astype(np.float32)
    states = [pem_init()]
    for h in H[:-1]:
        states.append(pem_update(states[-1], h, beta=beta, c_entropy=C_ENT, roles=roles, coef=COEF)[1])
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)  # clocks t = 0..7
    f = lambda s, h: pem_update(s, h, beta=beta, c_entropy=C_ENT, roles=roles, coef=COEF)[0]
    grads = jax.jit(jax.vmap(jax.grad(f, argnums=1)))(batch, jnp.asarray(H))
    np.testing.assert_allclose(np.asarray(grads), [expected_dterm_dh(t, beta, roles) for t in range(8)], rtol=1e-5)
    # the stored state is constant: no gradient flows into it
    def stored(s, h):
        new = pem_update(s, h, beta=beta, roles=roles)[1]
        return new.h_prev, new.m_odd, new.m_even

    jac = jax.jit(jax.vmap(jax.jacobian(stored, argnums=1)))(batch, jnp.asarray(H))
    for leaf in jac:
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)


def test_grad_flows_through_a_parametrised_entropy():
    # H(theta) = softplus(theta) * w: d term/d theta = (d term/dH) * dH/dtheta at every step
    w = jnp.float32(1.7)

    def step(state, theta):
        H = lambda th: jax.nn.softplus(th) * w
        (term, new), g = jax.value_and_grad(lambda th: pem_update(state, H(th), beta=0.5, c_entropy=C_ENT,
                                                                  roles="paper", coef=COEF), has_aux=True)(theta)
        return new, g

    thetas = jnp.linspace(-1.0, 1.0, 6)
    _, g = jax.jit(lambda th: jax.lax.scan(step, pem_init(), th))(thetas)
    dh = np.asarray(jax.nn.sigmoid(thetas) * w)
    np.testing.assert_allclose(np.asarray(g), [expected_dterm_dh(t, 0.5, "paper") * dh[t] for t in range(6)], rtol=1e-5)


def test_batched_states_with_happo_style_clocks():
    """Agents advance only when updated (HAPPO); each agent must see its own clean sequence."""
    n, steps, beta = 3, 24, 0.9
    rng = np.random.default_rng(7)
    order = rng.integers(0, n, size=steps)
    H = rng.normal(1.0, 0.5, size=steps).astype(np.float32)

    def step(states, xs):
        i, h = xs
        mine = jax.tree_util.tree_map(lambda x: x[i], states)
        term, new = pem_update(mine, h, beta=beta, c_entropy=C_ENT, roles="pnm", coef=COEF)
        return jax.tree_util.tree_map(lambda s, x: s.at[i].set(x), states, new), term

    final, terms = jax.jit(lambda o, h: jax.lax.scan(step, pem_init((n,)), (o, h)))(jnp.asarray(order), jnp.asarray(H))
    for a in range(n):
        sel = order == a
        np.testing.assert_allclose(np.asarray(terms)[sel], ref_scalar_terms(H[sel], beta, C_ENT, "pnm", COEF),
                                   rtol=2e-5, atol=2e-6)
        assert int(final.t[a]) == sel.sum()


def test_vmap_over_a_leading_batch_of_states_and_entropies():
    n, T, beta = 4, 12, 0.5
    H = np.random.default_rng(11).normal(2.0, 0.5, size=(T, n)).astype(np.float32)
    upd = jax.vmap(lambda s, h: pem_update(s, h, beta=beta, c_entropy=C_ENT, roles="paper", coef=COEF))
    final, terms = jax.jit(lambda H: jax.lax.scan(lambda s, h: upd(s, h)[::-1], pem_init((n,)), H))(jnp.asarray(H))
    for a in range(n):
        np.testing.assert_allclose(np.asarray(terms)[:, a], ref_scalar_terms(H[:, a], beta, C_ENT, "paper", COEF),
                                   rtol=2e-5, atol=2e-6)
    assert isinstance(final, PEMState) and final.t.shape == (n,) and final.t.dtype == jnp.int32


def test_traced_beta_matches_static_and_flags_invalid():
    H = jnp.asarray([1.0, 1.3, 0.8, 1.1], jnp.float32)

    def run(beta):
        return jax.lax.scan(lambda s, h: pem_update(s, h, beta=beta, c_entropy=C_ENT, roles="paper")[::-1],
                            pem_init(), H)

    finals, terms = jax.jit(jax.vmap(run))(jnp.asarray([0.9, 1.2], jnp.float32))
    np.testing.assert_allclose(np.asarray(terms[0]), ref_scalar_terms(np.asarray(H), 0.9, C_ENT, "paper", 1.0),
                               rtol=2e-5)
    assert np.all(np.isnan(np.asarray(terms[1])))
    np.testing.assert_array_equal(np.asarray(pem_finite(finals)), [True, False])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_entropy_is_flagged_and_sticky(bad):
    H = np.array([1.0, 1.2, 0.9, bad, 1.0, 1.1], np.float32)

    def step(state, h):
        term, new = pem_update(state, h, beta=0.9, c_entropy=C_ENT, roles="pnm", coef=COEF)
        return new, (term, pem_finite(new))

    _, (terms, ok) = jax.jit(lambda H: jax.lax.scan(step, pem_init(), H))(jnp.asarray(H))
    terms, ok = np.asarray(terms), np.asarray(ok)
    np.testing.assert_allclose(terms[:3], ref_scalar_terms(H[:3], 0.9, C_ENT, "pnm", COEF), rtol=2e-5)
    assert np.all(np.isnan(terms[3:])), terms  # NaN, also for +-inf, and for good
    np.testing.assert_array_equal(ok, [True, True, True, False, False, False])


def test_non_finite_entropy_at_warm_start_and_in_off_mode():
    term, s = jax.jit(lambda h: pem_update(pem_init(), h))(jnp.float32(np.nan))
    assert np.isnan(float(term)) and not bool(pem_finite(s))
    term, s = jax.jit(lambda h: entropy_term(pem_init(), h, mode="off"))(jnp.float32(np.inf))
    assert np.isnan(float(term)) and not bool(pem_finite(s))
    term, _ = entropy_term(s, 1.0, mode="off")
    assert np.isnan(float(term))


def test_off_mode_is_the_plain_bonus_and_advances_the_clock():
    def step(state, h):
        (term, new), g = jax.value_and_grad(lambda x: entropy_term(state, x, mode="off", c_entropy=C_ENT,
                                                                   beta=0.9, coef=COEF), has_aux=True)(h)
        return new, (term, g)

    H = jnp.asarray([1.0, 2.0, 0.5, 1.5], jnp.float32)
    final, (terms, grads) = jax.jit(lambda H: jax.lax.scan(step, pem_init(), H))(H)
    np.testing.assert_allclose(np.asarray(terms), C_ENT * np.asarray(H), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(grads), C_ENT, rtol=1e-6)
    assert int(final.t) == 4 and float(final.h_prev) == 1.5
    assert float(final.m_odd) == 0.0 and float(final.m_even) == 0.0


def test_entropy_term_scalar_dispatches_to_pem_update():
    H = np.random.default_rng(5).normal(1.0, 0.2, size=7).astype(np.float32)
    s, got = pem_init(), []
    for h in H:
        term, s = entropy_term(s, h, mode="scalar", beta=0.5, c_entropy=C_ENT, roles="pnm", coef=COEF)
        got.append(float(term))
    np.testing.assert_allclose(got, ref_scalar_terms(H, 0.5, C_ENT, "pnm", COEF), rtol=2e-5, atol=2e-6)


@pytest.mark.parametrize("beta", [-0.1, 1.0, 1.5, float("nan")])
def test_bad_beta_raises_at_trace_time(beta):
    with pytest.raises(ValueError, match="beta"):
        jax.jit(lambda h: pem_update(pem_init(), h, beta=beta))(1.0)
    with pytest.raises(ValueError, match="beta"):
        pem_gradient(beta=beta)


def test_bad_arguments_raise_with_a_named_problem():
    with pytest.raises(ValueError, match="roles"):
        jax.jit(lambda h: pem_update(pem_init(), h, roles="xie"))(1.0)
    with pytest.raises(ValueError, match="mode"):
        entropy_term(pem_init(), 1.0, mode="scalr")
    with pytest.raises(ValueError, match="pem_gradient"):
        entropy_term(pem_init(), 1.0, mode="gradient")
    with pytest.raises(ValueError, match="shape"):
        pem_update(pem_init(), jnp.ones(64))  # per-sample entropies instead of the minibatch mean
    with pytest.raises(ValueError, match="c_entropy"):
        pem_update(pem_init(), 1.0, c_entropy=float("inf"))
    with pytest.raises(ValueError, match="beta0"):
        pem_gradient(beta=0.9, beta0=-1.0)
    # beta = 0 is valid (spec: beta in [0, 1))
    pem_update(pem_init(), 1.0, beta=0.0)


# ---- gradient mode -----------------------------------------------------------------------------
def _grads_sequence(T, seed):
    rng = np.random.default_rng(seed)
    return [{"w": rng.normal(size=(3, 2)).astype(np.float32), "b": rng.normal(size=(2,)).astype(np.float32)}
            for _ in range(T)]


def _run_tx(tx, gs):
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *gs)
    step = lambda s, g: tx.update(g, s)[::-1]
    return jax.jit(lambda xs: jax.lax.scan(step, tx.init(gs[0]), xs))(stacked)


@pytest.mark.parametrize("beta,beta0", [(0.0, None), (0.5, None), (0.9, None), (0.99, None), (0.9, 1.0)])
def test_gradient_mode_matches_reference_on_a_pytree(beta, beta0):
    gs = _grads_sequence(30, seed=int(beta * 100))
    final, out = _run_tx(pem_gradient(beta=beta, beta0=beta0, c_entropy=C_ENT, coef=COEF), gs)
    ref = ref_gradient(gs, beta, beta if beta0 is None else beta0, C_ENT, COEF)
    for k in ("w", "b"):
        np.testing.assert_allclose(np.asarray(out[k]), np.stack([r[k] for r in ref]), rtol=2e-5, atol=1e-6)
    assert int(final.t) == 30


@pytest.mark.parametrize("beta,beta0", [(0.0, None), (0.5, None), (0.99, None), (0.9, 1.0), (0.9, 0.0)])
def test_gradient_mode_dc_and_nyquist_gains(beta, beta0):
    b0 = beta if beta0 is None else beta0
    T = 3000  # beta = 0.99: the transient 0.99^T is ~1e-13
    g = np.array([0.5, -2.0], np.float32)
    tx = pem_gradient(beta=beta, beta0=beta0, c_entropy=C_ENT, coef=1.0)
    for sign, gain in ((np.ones(T), 1 / norm(b0)), ((-1.0) ** np.arange(T), (1 + 2 * b0) / norm(b0))):
        xs = jnp.asarray(sign[:, None] * g[None, :], jnp.float32)
        _, d = jax.jit(lambda xs: jax.lax.scan(lambda s, x: tx.update(x, s)[::-1], tx.init(xs[0]), xs))(xs)
        np.testing.assert_allclose(np.abs(np.asarray(d[-1])), gain * np.abs(g), rtol=1e-4)
        np.testing.assert_allclose(np.abs(np.asarray(d[-2])), gain * np.abs(g), rtol=1e-4)


def test_gradient_mode_is_linear_time_invariant_in_between():
    """At w = pi/3 the steady-state gain equals |H| of the filter written out from the spec:
    the current buffer m(t) = b^2 m(t-2) + (1-b^2) g(t), the other holds m(t-1)."""
    beta, b0, w, T = 0.9, 0.9, np.pi / 3, 3000
    z = np.exp(1j * w)
    H = abs((1 - beta**2) / (1 - beta**2 / z**2) * ((1 + b0) - b0 / z) / norm(b0))
    t = np.arange(T)
    xs = np.stack([np.cos(w * t), np.sin(w * t)], axis=1).astype(np.float32)
    tx = pem_gradient(beta=beta)
    _, d = jax.jit(lambda xs: jax.lax.scan(lambda s, x: tx.update(x, s)[::-1], tx.init(xs[0]), xs))(jnp.asarray(xs))
    amp = np.linalg.norm(np.asarray(d)[T // 2:], axis=1)  # |cos|^2 + |sin|^2 response is constant for an LTI filter
    np.testing.assert_allclose(amp, H, rtol=1e-4)


def test_gradient_mode_vmaps_over_stacked_agents():
    gs = _grads_sequence(6, seed=1)
    n = 3
    stacked_params = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), gs[0])
    tx = pem_gradient(beta=0.5, c_entropy=C_ENT, coef=COEF)
    state = jax.vmap(tx.init)(stacked_params)
    assert state.t.shape == (n,)
    scale = jnp.arange(1.0, n + 1.0)
    upd = jax.jit(jax.vmap(tx.update))
    outs = []
    for g in gs:
        d, state = upd(jax.tree_util.tree_map(lambda x: scale.reshape((n,) + (1,) * x.ndim) * x, g), state)
        outs.append(d)
    ref = ref_gradient(gs, 0.5, 0.5, C_ENT, COEF)
    for t in range(len(gs)):
        for k in ("w", "b"):
            for a in range(n):
                np.testing.assert_allclose(np.asarray(outs[t][k][a]), (a + 1) * ref[t][k], rtol=2e-5, atol=1e-6)


def test_combine_pem_gradient_then_the_usual_optax_chain():
    gs = _grads_sequence(4, seed=2)
    clip = _grads_sequence(4, seed=3)
    tx = pem_gradient(beta=0.9, c_entropy=C_ENT, coef=COEF)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.sgd(1.0))
    params = jax.tree_util.tree_map(jnp.zeros_like, gs[0])
    pem_state, opt_state = tx.init(params), opt.init(params)
    ref = ref_gradient(gs, 0.9, 0.9, C_ENT, COEF)

    @jax.jit
    def step(params, pem_state, opt_state, g_clip, g_ent):
        ascent, pem_state = combine_pem_gradient(g_clip, g_ent, pem_state, tx)
        updates, opt_state = opt.update(jax.tree_util.tree_map(jnp.negative, ascent), opt_state, params)
        return optax.apply_updates(params, updates), pem_state, opt_state, ascent

    for t in range(4):
        new_params, pem_state, opt_state, ascent = step(params, pem_state, opt_state, clip[t], gs[t])
        want = {k: clip[t][k] + ref[t][k] for k in ("w", "b")}
        for k in want:
            np.testing.assert_allclose(np.asarray(ascent[k]), want[k], rtol=2e-5, atol=1e-6)
        # clip_by_global_norm(1) + sgd(1): the step is the ascent direction rescaled to norm <= 1
        norm_ = math.sqrt(sum(float(np.sum(want[k] ** 2)) for k in want))
        for k in want:
            np.testing.assert_allclose(np.asarray(new_params[k] - params[k]), want[k] / max(1.0, norm_), rtol=1e-4,
                                       atol=1e-6)
        params = new_params


# ---- the frequency-response study stays runnable ----------------------------------------------
def test_frequency_response_script_measures_the_spec_gains(tmp_path):
    path = os.path.join(os.path.dirname(__file__), "..", "experiments", "pem_frequency_response.py")
    spec = importlib.util.spec_from_file_location("pem_frequency_response", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    beta = 0.5
    r = mod.measure(beta=beta, c_entropy=C_ENT, coef=COEF, omegas=[0.0, np.pi / 3, np.pi], n_steps=480)
    np.testing.assert_allclose(r["off/grad"]["rms"], C_ENT, rtol=1e-5)
    np.testing.assert_allclose(r["pnm/grad"]["rms"], COEF * (1 + beta) * (1 - beta**2) / norm(beta), rtol=1e-5)
    k_odd, k_even = COEF * (1 + beta) * (1 - beta), -COEF * beta * (1 - beta)
    np.testing.assert_allclose(r["paper/grad"]["rms"], math.sqrt((k_odd**2 + k_even**2) / 2), rtol=1e-4)
    np.testing.assert_allclose(r["paper/grad"]["in_band"], abs(k_odd + k_even) / 2, rtol=1e-4)
    np.testing.assert_allclose(r["gradient/grad"]["rms"][[0, 2]], [COEF / norm(beta), COEF * (1 + 2 * beta) / norm(beta)],
                               rtol=1e-4)
    np.testing.assert_allclose(r["paper/logged"]["rms"][0], 0.0, atol=1e-6)  # a constant entropy has no increments
    out = tmp_path / "fr.png"
    mod.plot(r, str(out), extra_betas=(), n_steps=480)
    assert out.stat().st_size > 1000


@pytest.mark.parametrize("beta0", [None, 0.7])
def test_gradient_mode_takes_traced_momenta(beta0):
    """A sweep traces ``pem.beta`` (and ``pem.beta0``): the gradient mode must accept tracers and give
    what the same values give as Python floats."""
    gs = [{"w": jnp.asarray(np.random.default_rng(t).normal(size=(3,)), jnp.float32)} for t in range(6)]

    def run(beta, b0):
        tx = pem_gradient(beta=beta, beta0=b0, c_entropy=C_ENT, coef=COEF)
        state, outs = tx.init(gs[0]), []
        for g in gs:
            d, state = tx.update(g, state)
            outs.append(d["w"])
        return jnp.stack(outs)

    concrete = run(0.9, beta0)
    traced = jax.jit(lambda b, b0: run(b, None if beta0 is None else b0))(jnp.float32(0.9), jnp.float32(0.7))
    np.testing.assert_allclose(np.asarray(traced), np.asarray(concrete), rtol=1e-6, atol=1e-7)
