"""``entropy_measure = "minibatch_sum"``: HARL's continuous-action entropy term before its 2024-10
fix, against a numpy transcription of its broadcast formula, and the identities that pin what it
does to an update (the bonus and PEM's input scaled by the minibatch's sample count)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import heterogeneous_actor_set
from pemjax.algorithms import ActorUpdate
from pemjax.algorithms.actor import entropy_scale
from pemjax.algorithms.trpo import TrustRegionUpdate
from pemjax.config import ConfigError, load_config

B, N = 16, 3


def harl_prefix_entropy(ent: np.ndarray, masks: np.ndarray) -> float:
    """HARL's ``(dist_entropy * active_masks).sum() / active_masks.sum()`` with the per-sample
    entropies of shape (B,) and the masks of shape (B, 1), as its continuous branch had them: numpy
    broadcasts the product to (B, B)."""
    assert ent.ndim == 1 and masks.shape == (ent.shape[0], 1)
    return float((ent * masks).sum() / masks.sum())


def _batch(actors, policy, seed=0):
    k_init, k_obs, k_act, k_adv = jax.random.split(jax.random.PRNGKey(seed), 4)
    params = actors.init(k_init)
    # move log_std and the head off their initial values: agents then differ in entropy
    params = jax.tree_util.tree_map(lambda v: v + 0.3 * jax.random.normal(jax.random.PRNGKey(v.size), v.shape),
                                    params)
    obs = jax.random.normal(k_obs, (B, N, 6)) * jnp.asarray(actors.obs_mask)
    out, std = actors.apply_all(params, actors.actor_input(obs))
    amask = jnp.asarray(actors.action_mask)
    actions = policy.sample(k_act, out, std, amask)
    old_logp = policy.log_prob(actions, out, std, amask) - 0.05
    adv = jax.random.normal(k_adv, (B,))
    per_sample_entropy = np.asarray(policy.entropy(out, std, amask))   # [B, N]
    return params, obs, actions, old_logp, adv, per_sample_entropy


def _update(algo, continuous=True, minibatches=1, epochs=1, **over):
    cfg = load_config("spread", algo, {"ppo_epoch": epochs, "num_minibatch": minibatches, "hidden": [16],
                                       "num_envs": 2, "rollout_len": 8, **over})
    policy, actors = heterogeneous_actor_set(continuous, shared=not cfg.sequential)
    tx = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(1e-2, eps=1e-5))
    return cfg, ActorUpdate.from_config(cfg, actors, tx), actors, policy, tx


def _run(upd, actors, tx, batch, key=jax.random.PRNGKey(5)):
    params, obs, actions, old_logp, adv, _ = batch
    opt = tx.init(params) if actors.shared else jax.vmap(tx.init)(params)
    fn = upd.simultaneous if actors.shared else upd.sequential
    return jax.jit(fn)(key, params, opt, upd.init_pem(params), obs, actions, old_logp, adv)


@pytest.mark.parametrize("algo", ["happo", "mappo"])
def test_minibatch_sum_is_harls_broadcast_term(algo):
    """One gradient step per agent at the initial parameters, PEM off: the logged term is
    ``entropy_coef x`` HARL's pre-fix entropy (per agent for separate actors, over agents x samples
    for the shared one) of these heterogeneous (masked) agents; the logged entropy stays the mean."""
    cfg, upd, actors, policy, tx = _update(algo, entropy_measure="minibatch_sum")
    batch = _batch(actors, policy)
    ent = batch[-1]
    _, _, _, met = _run(upd, actors, tx, batch)
    if actors.shared:
        ref = harl_prefix_entropy(ent.reshape(-1), np.ones((B * N, 1)))
        assert upd.entropy_scale == B * N
    else:
        ref = np.mean([harl_prefix_entropy(ent[:, i], np.ones((B, 1))) for i in range(N)])
        assert upd.entropy_scale == B
    assert float(met["pem_term"]) == pytest.approx(cfg.onpolicy.entropy_coef * ref, rel=1e-5)
    # the transcription really is the sum (any active masks with a nonzero total give the same)
    assert harl_prefix_entropy(ent[:, 0], np.ones((B, 1))) == pytest.approx(ent[:, 0].sum(), rel=1e-6)
    assert harl_prefix_entropy(ent[:, 0], (np.arange(B) % 3 > 0)[:, None] * 1.0) == pytest.approx(ent[:, 0].sum(),
                                                                                                   rel=1e-6)
    np.testing.assert_allclose(np.asarray(met["entropy_per_agent"]), ent.mean(0), rtol=1e-5)
    # agent 1's padded action dimension is not counted: its entropy differs
    assert abs(ent[:, 1].mean() - ent[:, 0].mean()) > 0.1


@pytest.mark.parametrize("algo,mode", [("happo", "off"), ("mappo", "off"), ("pem_happo", "scalar"),
                                       ("pem_happo", "gradient")])
def test_minibatch_sum_equals_the_mean_with_scaled_coefficients(algo, mode):
    """Over 2 epochs x 2 minibatches (PEM's clock past its warm start): ``minibatch_sum`` with
    ``entropy_coef = c, pem.coef = k`` updates exactly as ``mean`` with ``c·s, k·s``, ``s`` the
    minibatch's sample count (x agents for MAPPO): the bonus and PEM's input both scale by ``s``.
    The gradient mode's ``pem.coef`` multiplies its warm start ``c·g_0`` too, so there it is
    ``mean`` with ``c, k·s``."""
    over = {"pem": {"mode": mode, "coef": 0.7}, "entropy_coef": 0.03}
    _, summed, actors, policy, tx = _update(algo, minibatches=2, epochs=2, entropy_measure="minibatch_sum", **over)
    s = summed.entropy_scale
    assert s == (B // 2) * (N if actors.shared else 1)
    scaled = dataclasses.replace(summed, entropy_scale=1.0, entropy_coef=0.03 * (1 if mode == "gradient" else s),
                                 pem_coef=0.7 * s)
    batch = _batch(actors, policy, seed=1)
    p_sum, _, st_sum, m_sum = _run(summed, actors, tx, batch)
    p_ref, _, st_ref, m_ref = _run(scaled, actors, tx, batch)
    for a, b in zip(jax.tree_util.tree_leaves(p_sum), jax.tree_util.tree_leaves(p_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m_sum["pem_term"]), float(m_ref["pem_term"]), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(float(m_sum["entropy"]), float(m_ref["entropy"]), rtol=1e-6)


def test_hatrpo_measures_its_whole_batch():
    """PEM+HATRPO's trust-region objective sees the whole batch: ``minibatch_sum`` scales PEM's input
    by ``B`` (plain HATRPO has no entropy term, so nothing changes for it)."""
    cfg = load_config("spread", "pem_hatrpo", {"hidden": [16], "num_envs": 2, "rollout_len": 8,
                                               "entropy_measure": "minibatch_sum", "entropy_coef": 0.02})
    policy, actors = heterogeneous_actor_set(True, shared=False)
    summed = TrustRegionUpdate.from_config(cfg, actors)
    assert summed.entropy_scale == B
    scaled = dataclasses.replace(summed, entropy_scale=1.0, entropy_coef=0.02 * B, pem_coef=cfg.pem.coef * B)
    params, obs, actions, old_logp, adv, ent = _batch(actors, policy, seed=2)
    run = lambda u: jax.jit(u.sequential)(jax.random.PRNGKey(3), params, (), u.init_pem(params), obs, actions,
                                          old_logp, adv)
    p_sum, _, _, m_sum = run(summed)
    p_ref, _, _, m_ref = run(scaled)
    for a, b in zip(jax.tree_util.tree_leaves(p_sum), jax.tree_util.tree_leaves(p_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # warm start: the logged term is c x HARL's sum, averaged over the agents
    ref = np.mean([harl_prefix_entropy(ent[:, i], np.ones((B, 1))) for i in range(N)])
    assert float(m_sum["pem_term"]) == pytest.approx(0.02 * ref, rel=1e-5)
    plain = load_config("spread", "hatrpo", {"entropy_measure": "minibatch_sum"})
    assert plain.onpolicy.entropy_coef == 0.0 and plain.pem.mode == "off"


def test_discrete_actions_keep_the_mean():
    """The factor is the option's only effect on an update, and for discrete actions it is 1."""
    _, upd, actors, policy, tx = _update("happo", continuous=False, entropy_measure="minibatch_sum")
    assert upd.entropy_scale == 1.0 == entropy_scale("minibatch_sum", actors, 16)
    _, mean_upd, _, _, _ = _update("happo", continuous=False)
    assert dataclasses.replace(upd, tx=mean_upd.tx, actors=mean_upd.actors) == mean_upd


def test_the_run_prints_the_effective_coefficient_and_bad_values_fail():
    from pemjax.train import Engine

    notes = lambda algo, **o: Engine(load_config("spread", algo, {"entropy_measure": "minibatch_sum", **o})).algo.notes
    (happo,) = notes("happo")
    assert "4,000 samples" in happo and "0.01 x 4,000 = 40" in happo          # 20 envs x 200 steps per agent
    (mappo,) = notes("mappo")
    assert "12,000 samples" in mappo and "= 120" in mappo                     # x 3 agents: one shared actor
    assert "PEM" in notes("pem_happo")[0]
    assert "per-sample mean" in notes("happo", env_kwargs={"continuous": False})[0]
    assert Engine(load_config("spread", "happo")).algo.notes == ()
    with pytest.raises(ConfigError, match="entropy_measure='sum' is invalid; valid: mean, minibatch_sum"):
        load_config("spread", "happo", {"entropy_measure": "sum"})
    with pytest.raises(ConfigError, match="entropy_measure.*matd3 has none"):
        load_config("spread", "matd3", {"entropy_measure": "minibatch_sum"})


def test_a_sweep_of_entropy_coef_traces_with_minibatch_sum():
    """The swept coefficient is traced: the family built on it must not format it (the start-up
    note is read from the first point's concrete family)."""
    from pemjax.train import make_train
    cfg = load_config("spread", "happo", {"entropy_measure": "minibatch_sum", "total_steps": 32, "num_envs": 2,
                                          "rollout_len": 16, "hidden": [8], "eval_episodes": 2,
                                          "sweep": {"entropy_coef": [0.01, 0.02]}})
    train = make_train(cfg)
    hp = train.engine.hparams()
    keys = jax.random.split(jax.random.PRNGKey(0), cfg.num_runs)
    out = jax.eval_shape(jax.vmap(train), keys, jnp.arange(cfg.num_runs), hp)
    assert out["metrics"]["pem_term"].shape == (2, cfg.num_iterations)
    assert "0.01 x 32 = 0.32" in train.engine.algo.notes[0]
