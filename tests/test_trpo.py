"""HATRPO's trust-region machinery against closed forms and dense references: conjugate gradient
against a dense solve, the Fisher-vector product against ``jax.hessian`` of the KL, the line
search's acceptance rule (KL below the threshold when accepted; parameters bitwise unchanged when
no fraction improves the objective), and the sequential update end to end."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from pemjax.algorithms.trpo import (TrustRegionUpdate, conjugate_gradient, fisher_vector_product, gauss_newton_fvp,
                                   trust_region_step)
from pemjax.config import ConfigError, load_config
from pemjax.core.networks import Actor, Policy
from conftest import heterogeneous_actor_set

STEP = dict(damping=0.1, cg_iters=10, cg_residual_tol=1e-10, ls_step=10, backtrack_coeff=0.8, accept_ratio=0.5)


def test_conjugate_gradient_solves_a_dense_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(8, 8))
    a = m @ m.T + 0.5 * np.eye(8)
    b = rng.normal(size=8)
    with jax.enable_x64(True):
        x = conjugate_gradient(lambda v: jnp.asarray(a) @ v, jnp.asarray(b), iters=20, residual_tol=1e-20)
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
        # the residual tolerance stops it: a huge one means not a single iteration
        np.testing.assert_array_equal(np.asarray(conjugate_gradient(lambda v: jnp.asarray(a) @ v, jnp.asarray(b),
                                                                    iters=20, residual_tol=1e30)), 0.0)


def _tiny_policy(continuous):
    policy = Policy(Actor(action_dim=3, continuous=continuous, hidden=(4,)), continuous)
    params = policy.init(jax.random.PRNGKey(1), 5)
    # move the head and log-std off their initial values so the distribution is not degenerate
    params = jax.tree_util.tree_map(lambda v: v + 0.3 * jax.random.normal(jax.random.PRNGKey(v.size), v.shape),
                                    params)
    obs = jax.random.normal(jax.random.PRNGKey(2), (16, 5))
    return policy, params, obs, jnp.ones((5,), bool), jnp.ones((3,), bool)


@pytest.mark.parametrize("continuous", [True, False])
def test_fisher_vector_product_is_the_hessian_of_the_mean_kl(continuous):
    policy, params, obs, im, am = _tiny_policy(continuous)
    flat0, unravel = ravel_pytree(params)
    out0, std0 = jax.lax.stop_gradient(policy.apply(params, obs, im))

    def mean_kl(flat):
        return jnp.mean(policy.kl(out0, std0, *policy.apply(unravel(flat), obs, im), am))

    h = jax.jit(jax.hessian(mean_kl))(flat0)
    v = jax.random.normal(jax.random.PRNGKey(3), flat0.shape)
    fvp = jax.jit(lambda v: fisher_vector_product(mean_kl, flat0, damping=0.1)(v))
    np.testing.assert_allclose(np.asarray(fvp(v)), np.asarray(h @ v + 0.1 * v), rtol=1e-4, atol=1e-6)
    assert float(jax.jit(mean_kl)(flat0)) == pytest.approx(0.0, abs=1e-6)
    # the Gauss-Newton form the update uses (network linearized once) is the same Hessian at x0
    dist = lambda flat: policy.apply(unravel(flat), obs, im)
    output_kl = lambda outputs: jnp.mean(policy.kl(out0, std0, *outputs, am))
    gn = jax.jit(lambda v: gauss_newton_fvp(dist, output_kl, flat0, damping=0.1)(v))
    np.testing.assert_allclose(np.asarray(gn(v)), np.asarray(h @ v + 0.1 * v), rtol=1e-4, atol=1e-6)


def test_a_step_that_cannot_improve_is_rejected_and_leaves_the_parameters_bitwise():
    """A trust region far too wide for the objective's curvature: every fraction of the full step
    overshoots the maximum and lowers the objective, so no fraction is accepted."""
    x0 = jnp.array([0.3, -0.2, 0.5])
    g = jnp.array([1.0, 2.0, -1.0])
    objective = lambda x: jnp.dot(g, x - x0) - 10.0 * jnp.sum(jnp.square(x - x0))
    mean_kl = lambda x: 1e-8 * jnp.sum(jnp.square(x - x0))      # a very flat KL: a huge step
    x, met = trust_region_step(objective, mean_kl, x0, kl_threshold=1.0, **STEP)
    assert float(met["trpo_accepted"]) == 0.0 and float(met["trpo_expected_improvement"]) > 0
    np.testing.assert_array_equal(np.asarray(x), np.asarray(x0))
    # the same objective with a KL of realistic curvature: a small step, accepted, inside the region
    x, met = trust_region_step(objective, lambda x: jnp.sum(jnp.square(x - x0)), x0, kl_threshold=1e-4, **STEP)
    assert float(met["trpo_accepted"]) == 1.0 and 0 < float(met["trpo_kl"]) < 1e-4
    assert float(objective(x)) > float(objective(x0))


def test_the_line_search_takes_the_first_acceptable_fraction():
    """A KL whose full step lands at 4x the threshold: fractions 0.8^k with 0.8^(2k) * 4 * delta <
    delta, i.e. k >= 4, are inside; the first of them (0.8^4) is taken, with its own KL and gain."""
    x0, g = jnp.zeros(2), jnp.array([1.0, 0.5])
    objective = lambda x: jnp.dot(g, x)                        # linear: every fraction improves
    quad = lambda x: 0.5 * jnp.sum(jnp.square(x - x0))        # F = I, so the full step has KL = delta
    big = lambda x: 4.0 * quad(x)                              # ... but the KL tested is 4x that
    x, met = trust_region_step(objective, big, x0, kl_threshold=1e-3, fvp=lambda v: v, **STEP)
    frac = 0.8 ** 4
    assert float(met["trpo_accepted"]) == 1.0 and float(met["trpo_fraction"]) == pytest.approx(frac, rel=1e-6)
    full = np.sqrt(2e-3) * np.asarray(g) / np.linalg.norm(g)
    np.testing.assert_allclose(np.asarray(x), frac * full, rtol=1e-5)
    assert float(met["trpo_kl"]) == pytest.approx(4.0 * 0.5 * frac ** 2 * 2e-3, rel=1e-4)
    assert float(met["trpo_kl"]) < 1e-3 < 4.0 * 0.5 * (0.8 ** 3) ** 2 * 2e-3   # the fraction before it was out
    assert float(met["trpo_improvement"]) == pytest.approx(float(objective(x)), rel=1e-5)


def _update_inputs(continuous, algo="pem_hatrpo", b=64):
    cfg = load_config("spread", algo, {"hidden": [16], "num_envs": 2, "rollout_len": 8,
                                              "env_kwargs": {"continuous": continuous}})
    policy, actors = heterogeneous_actor_set(continuous, shared=False)
    obs_mask, act_mask = actors.obs_mask, actors.action_mask
    params = actors.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (b,) + obs_mask.shape) * jnp.asarray(obs_mask)
    out, std = actors.apply_all(params, obs)
    actions = policy.sample(jax.random.PRNGKey(2), out, std, jnp.asarray(act_mask))
    logp = policy.log_prob(actions, out, std, jnp.asarray(act_mask))
    adv = jax.random.normal(jax.random.PRNGKey(3), (b,))
    return cfg, TrustRegionUpdate.from_config(cfg, actors), actors, params, obs, actions, logp, adv


@pytest.mark.parametrize("continuous", [True, False])
def test_sequential_update_accepts_steps_inside_the_trust_region(continuous):
    cfg, upd, actors, params, obs, actions, logp, adv = _update_inputs(continuous)
    assert cfg.trust_region.kl_threshold == 0.005   # HARL's tuned MPE value, from the MPE config file
    step = jax.jit(upd.sequential)
    new, opt, pem_state, met = step(jax.random.PRNGKey(4), params, (), upd.init_pem(params), obs, actions, logp, adv)
    assert opt == () and float(met["trpo_accepted"]) == 1.0
    np.testing.assert_array_equal(np.asarray(pem_state.t), [1, 1, 1])   # one step per agent
    policy, am = actors.policy, jnp.asarray(actors.action_mask)
    x = actors.actor_input(obs)
    for i in range(3):   # each agent's own KL(old || new), recomputed here, stays below the threshold
        take = lambda t: jax.tree_util.tree_map(lambda v: v[i], t)
        im = jnp.asarray(actors.input_mask[i])
        old = policy.apply(take(params), x[:, i], im)
        kl = float(jnp.mean(policy.kl(*old, *policy.apply(take(new), x[:, i], im), am[i])))
        assert 0.0 < kl < cfg.trust_region.kl_threshold, (i, kl)
    # plain HATRPO (no entropy term) with no advantage has no direction: nothing is accepted and
    # every parameter stays bitwise the same
    _, upd0, _, _, _, _, _, _ = _update_inputs(continuous, "hatrpo")
    same, _, _, met0 = jax.jit(upd0.sequential)(jax.random.PRNGKey(4), params, (), upd0.init_pem(params), obs,
                                                actions, logp, jnp.zeros_like(adv))
    assert float(met0["trpo_accepted"]) == 0.0
    for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_hatrpo_config_and_bad_input():
    assert load_config("spread", "hatrpo").onpolicy.entropy_coef == 0.0          # HARL's HATRPO has no entropy bonus
    assert load_config("spread", "pem_hatrpo").pem.mode == "scalar"
    assert load_config("sar", "hatrpo").trust_region.kl_threshold == 0.01            # HARL's general default
    with pytest.raises(ConfigError, match="scalar objective"):
        load_config("spread", "hatrpo", {"pem": {"mode": "gradient"}})
    for key, value, needle in (("kl_threshold", 0, "> 0"), ("backtrack_coeff", 1.0, "(0, 1)"), ("ls_step", 0, ">= 1"),
                               ("cg_damping", -1, ">= 0")):
        with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            load_config("spread", "hatrpo", {key: value})
