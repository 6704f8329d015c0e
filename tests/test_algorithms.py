"""Losses, GAE, distributions and the sequential HAPPO machinery against independent references."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import heterogeneous_actor_set
from pemjax.core import distributions as D
from pemjax.algorithms import ActorUpdate, critic_loss, haa2c_actor_objective, happo_actor_objective
from pemjax.config import load_config
from pemjax.core.rollout import gae


def test_happo_objective_matches_loop():
    rng = np.random.default_rng(0)
    logp, old, adv, fac = rng.normal(size=(4, 50)) * [[0.3], [0.3], [1.0], [0.2]] + [[0], [0], [0], [1]]
    got = float(happo_actor_objective(jnp.array(logp), jnp.array(old), jnp.array(adv), jnp.array(fac), 0.2))
    ref = 0.0
    for lp, o, a, f in zip(logp, old, adv, fac):
        r = math.exp(lp - o)
        rc = min(max(r, 0.8), 1.2)
        ref += min(r * a * f, rc * a * f)
    assert got == pytest.approx(ref / 50, rel=1e-5)
    got2 = float(haa2c_actor_objective(jnp.array(logp), jnp.array(old), jnp.array(adv), jnp.array(fac)))
    assert got2 == pytest.approx(np.mean(np.exp(logp - old) * adv * fac), rel=1e-5)


def test_critic_loss_huber_and_clip():
    rng = np.random.default_rng(1)
    v, v_old, tgt = rng.normal(size=(3, 40)) * 20
    got = float(critic_loss(jnp.array(v), jnp.array(v_old), jnp.array(tgt), clip=0.2, huber_delta=10.0))

    def hub(e):
        return 0.5 * e * e if abs(e) <= 10 else 10 * (abs(e) - 5)

    ref = np.mean([max(hub(t - a), hub(t - (b + min(max(a - b, -0.2), 0.2)))) for a, b, t in zip(v, v_old, tgt)])
    assert got == pytest.approx(ref, rel=1e-5)
    mse = float(critic_loss(jnp.array(v), jnp.array(v_old), jnp.array(tgt), clip=0.2, value_clip=False, use_huber=False))
    assert mse == pytest.approx(np.mean(0.5 * (tgt - v) ** 2), rel=1e-5)


def test_gae_bootstraps_truncation_not_termination():
    rng = np.random.default_rng(2)
    T, E, g, lam = 12, 3, 0.9, 0.8
    values, rewards, next_values = rng.normal(size=(3, T, E))
    term = rng.random((T, E)) < 0.15
    trunc = (rng.random((T, E)) < 0.15) & ~term
    adv, ret = gae(jnp.array(values), jnp.array(rewards), jnp.array(next_values), jnp.array(term, jnp.float32),
                   jnp.array(trunc), g, lam)
    ref = np.zeros((T, E))
    for e in range(E):
        acc = 0.0
        for t in reversed(range(T)):
            boot = 0.0 if term[t, e] else next_values[t, e]
            delta = rewards[t, e] + g * boot - values[t, e]
            acc = delta + (0.0 if (term[t, e] or trunc[t, e]) else g * lam * acc)
            ref[t, e] = acc
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ref + values, rtol=1e-5, atol=1e-5)


def test_padding_changes_nothing_in_distributions():
    rng = np.random.default_rng(3)
    # Gaussian: agent with 2 valid dims inside a padded 5-dim array
    mean, std, x = rng.normal(size=(3, 7, 2)).astype(np.float32)
    std = np.abs(std) + 0.1
    pad = lambda a, v: np.concatenate([a, np.full((7, 3), v, np.float32)], axis=1)
    mask = np.array([True, True, False, False, False])
    lp_pad = D.gaussian_log_prob(pad(x, 9.0), pad(mean, -3.0), pad(std, 7.0), mask)
    lp = D.gaussian_log_prob(x, mean, std, np.ones(2, bool))
    ref = np.sum(-0.5 * ((x - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), axis=1)
    np.testing.assert_allclose(lp_pad, lp, rtol=1e-6)
    np.testing.assert_allclose(lp, ref, rtol=1e-5)
    np.testing.assert_allclose(D.gaussian_entropy(pad(std, 7.0), mask), D.gaussian_entropy(std, np.ones(2, bool)),
                               rtol=1e-6)
    # Categorical: 4 valid actions inside 6 logits
    logits = rng.normal(size=(7, 4)).astype(np.float32)
    padded = np.concatenate([logits, np.full((7, 2), 5.0, np.float32)], axis=1)
    cmask = np.array([True] * 4 + [False] * 2)
    a = rng.integers(0, 4, size=7)
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    np.testing.assert_allclose(D.categorical_log_prob(jnp.array(a), padded, cmask), np.log(p[np.arange(7), a]),
                               rtol=1e-5)
    np.testing.assert_allclose(D.categorical_entropy(padded, cmask), -(p * np.log(p)).sum(1), rtol=1e-5)
    samples = D.categorical_sample(jax.random.PRNGKey(0), jnp.tile(padded[:1], (2000, 1)), cmask)
    assert int(samples.max()) < 4


def _tiny_actor_update(algo="happo", epochs=1, minibatches=1, continuous=True):
    cfg = load_config("spread", algo, {"ppo_epoch": epochs, "num_minibatch": minibatches, "hidden": [16],
                                       "num_envs": 2, "rollout_len": 8})
    policy, actors = heterogeneous_actor_set(continuous, shared=not cfg.sequential)
    tx = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(1e-2, eps=1e-5))
    return cfg, ActorUpdate.from_config(cfg, actors, tx), actors, policy, tx


def test_sequential_update_matches_python_loop():
    cfg, upd, actors, policy, tx = _tiny_actor_update()
    n, B = 3, 16
    key = jax.random.PRNGKey(7)
    k_init, k_obs, k_act, k_upd = jax.random.split(key, 4)
    params = actors.init(k_init)
    opt = jax.vmap(tx.init)(params)
    obs = jax.random.normal(k_obs, (B, n, 6)) * jnp.asarray(actors.obs_mask)
    out, std = actors.apply_all(params, obs)
    actions = policy.sample(k_act, out, std, jnp.asarray(actors.action_mask))
    old_logp = policy.log_prob(actions, out, std, jnp.asarray(actors.action_mask)) - 0.05  # off-policy-ish
    adv = jax.random.normal(jax.random.PRNGKey(3), (B,))
    new_params, _, pem_state, met = jax.jit(upd.sequential)(k_upd, params, opt, upd.init_pem(params), obs,
                                                           actions, old_logp, adv)

    # reference: plain Python loop over the same agent order; one agent's step written out by hand
    # (jitted once: every agent's padded inputs have the same shapes)
    @jax.jit
    def agent_step(p, o, x, a, old, im, am, factor):
        def loss(p):
            out, std = policy.apply(p, x, im)
            lp = policy.log_prob(a, out, std, am)
            r = jnp.exp(lp - old)
            l_clip = jnp.mean(factor * jnp.minimum(r * adv, jnp.clip(r, 0.8, 1.2) * adv))
            return -(l_clip + cfg.onpolicy.entropy_coef * jnp.mean(policy.entropy(out, std, am)))

        u, _ = tx.update(jax.grad(loss)(p), o, p)
        p = optax.apply_updates(p, u)
        out, std = policy.apply(p, x, im)
        return p, factor * jnp.exp(policy.log_prob(a, out, std, am) - old)

    order = np.asarray(jax.random.permutation(jax.random.split(k_upd)[0], n))
    ref = jax.tree_util.tree_map(np.array, params)
    factor = jnp.ones((B,))
    for agent in order:
        p = jax.tree_util.tree_map(lambda v: jnp.asarray(v[agent]), ref)
        o = jax.tree_util.tree_map(lambda v: v[agent], opt)
        p, factor = agent_step(p, o, obs[:, agent], actions[:, agent], old_logp[:, agent],
                               jnp.asarray(actors.obs_mask[agent]), jnp.asarray(actors.action_mask[agent]), factor)
        for leaf_ref, leaf_new in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(p)):
            leaf_ref[agent] = np.asarray(leaf_new)
    for a, b in zip(jax.tree_util.tree_leaves(new_params), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), b, rtol=2e-5, atol=2e-6)
    # every agent's PEM clock advanced by its own steps only
    np.testing.assert_array_equal(np.asarray(pem_state.t), [1, 1, 1])
    assert met["entropy_per_agent"].shape == (3,)


def test_pem_clock_counts_each_agents_gradient_steps():
    cfg, upd, actors, policy, tx = _tiny_actor_update("pem_happo", epochs=3, minibatches=2)
    n, B = 3, 16
    params = actors.init(jax.random.PRNGKey(0))
    opt = jax.vmap(tx.init)(params)
    obs = jax.random.normal(jax.random.PRNGKey(1), (B, n, 6))
    out, std = actors.apply_all(params, obs)
    actions = policy.sample(jax.random.PRNGKey(2), out, std, jnp.asarray(actors.action_mask))
    logp = policy.log_prob(actions, out, std, jnp.asarray(actors.action_mask))
    adv = jax.random.normal(jax.random.PRNGKey(3), (B,))
    step = jax.jit(upd.sequential)
    state = upd.init_pem(params)
    for k in range(2):
        params, opt, state, met = step(jax.random.PRNGKey(10 + k), params, opt, state, obs, actions, logp, adv)
        np.testing.assert_array_equal(np.asarray(state.t), [6 * (k + 1)] * 3)
        assert np.all(np.isfinite(np.asarray(state.h_prev)))
    # scalar-mode term after warm start is the filtered increment: small compared to the bonus
    assert np.isfinite(float(met["pem_term"]))


def test_orthogonal_init_is_sign_corrected_qr_without_lapack():
    from pemjax.core.networks import orthogonal
    for shape in [(18, 128), (128, 128), (128, 5)]:
        key = jax.random.PRNGKey(shape[0] + shape[1])
        w = np.asarray(orthogonal(2.0)(key, shape))
        rows, cols = shape
        m, n = (rows, cols) if rows >= cols else (cols, rows)
        a = np.asarray(jax.random.normal(key, (m, n)), np.float64)
        q, r = np.linalg.qr(a)
        q = q * np.sign(np.diag(r))
        ref = 2.0 * (q if rows >= cols else q.T)
        np.testing.assert_allclose(w, ref, atol=2e-5)
    # the whole training program must not call LAPACK: batched QR custom calls can deadlock a
    # 2-thread CPU pool when two run at once
    from pemjax.train import make_train
    cfg = load_config("spread", "happo", {"total_steps": 40, "num_envs": 2, "rollout_len": 20, "hidden": [8],
                                          "eval_every": 1, "eval_episodes": 1})
    hlo = jax.jit(jax.vmap(make_train(cfg))).lower(jax.random.split(jax.random.PRNGKey(0), 2)).as_text()
    assert "lapack" not in hlo.lower()


def test_value_norm_is_debiased_ema():
    from pemjax.core import valuenorm as VN
    rng = np.random.default_rng(5)
    s = VN.valuenorm_init()
    m = sq = d = 0.0
    beta = 0.99999
    for _ in range(4):
        x = rng.normal(3.0, 2.0, size=200)
        s = VN.valuenorm_update(s, jnp.asarray(x, jnp.float32))
        m, sq, d = beta * m + (1 - beta) * x.mean(), beta * sq + (1 - beta) * (x * x).mean(), beta * d + (1 - beta)
    mean, var = m / d, max(sq / d - (m / d) ** 2, 1e-2)
    y = np.array([-1.0, 0.5, 7.0])
    np.testing.assert_allclose(VN.normalize(s, jnp.asarray(y)), (y - mean) / np.sqrt(var), rtol=1e-4)
    np.testing.assert_allclose(VN.denormalize(s, VN.normalize(s, jnp.asarray(y))), y, rtol=1e-4)
    np.testing.assert_array_equal(VN.normalize(s, jnp.asarray(y), enabled=False), y)
