"""The off-policy family (MATD3, HATD3, MASAC, DDQN, QMIX) against independent references: TD3 /
SAC / double-Q targets against numpy on small batches, the target-smoothing noise's clip, polyak
averaging, HATD3's sequential use of the updated agents' actions against a plain Python loop, QMIX's
monotonicity and its VDN special case, the temperature's direction, the replay buffer's
wrap-around, and the engine's guarantees (determinism, bitwise resume with a filled buffer, bad
configs as one-line errors)."""
import json
import shutil
import signal

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from conftest import nan_learner_entry_before, start_cli
from pemjax.algorithms.agent_nets import polyak
from pemjax.algorithms.offpolicy import OffPolicy
from pemjax.config import ConfigError, load_config
from pemjax.core.networks import QMixer
from pemjax.host.runner import run_training
from pemjax.train import make_env, make_train

TINY = {"total_steps": 240, "num_envs": 4, "train_interval": 10, "buffer_size": 200, "replay_batch_size": 16,
        "warmup_steps": 40, "hidden": [16], "eval_every": 2, "eval_episodes": 2, "checkpoint_every": 0}


def _family(algo, **over):
    disc = algo in ("ddqn", "qmix")
    cfg = load_config("spread", algo, {**TINY, "env_kwargs": {"continuous": not disc}, **over})
    return cfg, OffPolicy(cfg, make_env(cfg))


def _np_mlp(p, x):
    """float64 forward pass of a PlainMLP (no input mask needed: unpadded spread)."""
    p = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float64), p)["params"]
    layers = sorted(p, key=lambda k: int(k.split("_")[1]))
    for name in layers[:-1]:
        x = np.maximum(x @ p[name]["kernel"] + p[name]["bias"], 0.0)
    return x @ p[layers[-1]]["kernel"] + p[layers[-1]]["bias"]


def _batch(fam, key, b=16):
    """A batch shaped like the buffer's transitions, with random contents."""
    like = fam.transition_like()
    keys = jax.random.split(key, len(like))
    out = {}
    for k, (name, v) in zip(keys, like.items()):
        if jnp.issubdtype(v.dtype, jnp.integer):
            out[name] = jax.random.randint(k, (b,) + v.shape, 0, fam.env.action_dim)
        elif name == "terminated":
            out[name] = (jax.random.uniform(k, (b,)) < 0.3).astype(jnp.float32)
        elif name == "action":
            out[name] = jax.random.uniform(k, (b,) + v.shape)
        else:
            out[name] = jax.random.normal(k, (b,) + v.shape)
    return out


def _take(tree, i):
    return jax.tree_util.tree_map(lambda v: v[i], tree)


# ---- TD3 -------------------------------------------------------------------------------------------
def test_td3_target_and_critic_loss_match_numpy():
    cfg, fam = _family("matd3")
    td3, ls = fam.learner, fam.learner.init(jax.random.PRNGKey(0))
    ls = {**ls, "target_actor": jax.tree_util.tree_map(lambda v: v + 0.1, ls["actor"])}   # targets != online
    batch, key = _batch(fam, jax.random.PRNGKey(1)), jax.random.PRNGKey(2)
    new, loss = jax.jit(td3._critic_step)(ls, batch, key)
    # reference: the same noise draw, then everything in numpy float64
    eps = np.asarray(jax.random.normal(key, batch["action"].shape), np.float64)
    b, n = batch["obs"].shape[:2]
    scale = 0.5                                                   # spread's box [0, 1]
    mu = np.stack([0.5 + scale * np.tanh(_np_mlp(_take(ls["target_actor"], i), np.asarray(batch["next_obs"])[:, i]))
                   for i in range(n)], axis=1)
    a_next = np.clip(mu + np.clip(cfg.td3.policy_noise * scale * eps, -cfg.td3.noise_clip * scale, cfg.td3.noise_clip * scale), 0, 1)
    x_next = np.concatenate([np.asarray(batch["next_gs"]), a_next.reshape(b, -1)], axis=1)
    q_next = np.min([_np_mlp(_take(ls["target_critic"], k), x_next)[:, 0] for k in range(2)], axis=0)
    y = np.asarray(batch["reward"]) + cfg.gamma * (1 - np.asarray(batch["terminated"])) * q_next
    x = np.concatenate([np.asarray(batch["gs"]), np.asarray(batch["action"]).reshape(b, -1)], axis=1)
    ref = sum(np.mean((_np_mlp(_take(ls["critic"], k), x)[:, 0] - y) ** 2) for k in range(2))
    assert float(loss) == pytest.approx(ref, rel=1e-4)


def test_td3_target_smoothing_noise_stays_clipped():
    cfg, fam = _family("matd3", policy_noise=5.0, noise_clip=0.05)   # a wide noise, a narrow clip
    td3, ls = fam.learner, fam.learner.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (256, 3, fam.env.obs_dim))
    mu = np.asarray(td3.act(ls["target_actor"], obs))
    a = np.asarray(td3.target_actions(ls["target_actor"], obs, jax.random.PRNGKey(2)))
    moved = np.abs(a - mu)
    assert moved.max() <= cfg.td3.noise_clip * td3.scale + 1e-6             # never beyond the clip...
    inside = (mu > 0.05) & (mu < 0.95)                                  # ...and at it where the box allows
    assert np.mean(np.isclose(moved[inside], cfg.td3.noise_clip * td3.scale, atol=1e-6)) > 0.9
    assert a.min() >= 0.0 and a.max() <= 1.0


def test_td3_critic_target_follows_every_critic_step_and_actor_target_every_actor_step():
    """HARL's schedule: with policy_freq 2, one update group = two critic steps, each followed by
    the critic target's polyak step, then one actor step and the actor target's polyak step."""
    cfg, fam = _family("matd3", polyak=0.3)
    td3, ls = fam.learner, fam.learner.init(jax.random.PRNGKey(0))
    batches = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[_batch(fam, jax.random.PRNGKey(i)) for i in (1, 2)])
    key = jax.random.PRNGKey(3)
    new, _ = jax.jit(td3.update)(key, ls, batches)
    keys = jax.random.split(key, 3)
    ref = ls
    for j in range(2):
        ref, _ = td3._critic_step(ref, _take(batches, j), keys[j])
        ref = {**ref, "target_critic": polyak(ref["target_critic"], ref["critic"], 0.3)}
    ref, _ = td3._actor_step(ref, _take(batches, 1), keys[2])
    ref = {**ref, "target_actor": polyak(ref["target_actor"], ref["actor"], 0.3)}
    for name in ("critic", "target_critic", "actor", "target_actor"):
        for x, y in zip(jax.tree_util.tree_leaves(new[name]), jax.tree_util.tree_leaves(ref[name])):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6, err_msg=name)
    # and the targets really moved (not left at their start)
    assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(new["target_critic"])[0]),
                           np.asarray(jax.tree_util.tree_leaves(ls["target_critic"])[0]))


def test_polyak_update():
    t, o = {"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([3.0, -2.0])}
    np.testing.assert_allclose(np.asarray(polyak(t, o, 0.25)["w"]), [1.5, 1.0])


def test_hatd3_actors_see_the_updated_agents_new_actions():
    """HATD3's sequential actor step against a plain Python loop over the same agent order, each
    agent's loss built from the already updated agents' new actions."""
    cfg, fam = _family("hatd3", fixed_order=False)
    td3, ls = fam.learner, fam.learner.init(jax.random.PRNGKey(0))
    batch, key = _batch(fam, jax.random.PRNGKey(1)), jax.random.PRNGKey(5)
    new, _ = jax.jit(td3._actor_step)(ls, batch, key)
    order = np.asarray(jax.random.permutation(key, 3))
    critic_one = _take(ls["critic"], 0)
    actor, opt = ls["actor"], ls["actor_opt"]
    actions = td3.act(actor, batch["obs"])
    tx = optax.adam(cfg.actor_lr)
    for agent in order:
        p_i = _take(actor, agent)

        def loss(p, agent=agent, actions=actions):
            own = 0.5 + 0.5 * jnp.tanh(td3.actor.apply_one(p, batch["obs"], agent))
            return -jnp.mean(td3.q(critic_one, batch["gs"], actions.at[:, agent].set(own)))

        g = jax.grad(loss)(p_i)
        upd, o_i = tx.update(g, _take(opt, agent), p_i)
        p_i = optax.apply_updates(p_i, upd)
        actor = jax.tree_util.tree_map(lambda v, u: v.at[agent].set(u), actor, p_i)
        opt = jax.tree_util.tree_map(lambda v, u: v.at[agent].set(u), opt, o_i)
        actions = actions.at[:, agent].set(0.5 + 0.5 * jnp.tanh(td3.actor.apply_one(p_i, batch["obs"], agent)))
    for a, b in zip(jax.tree_util.tree_leaves(new["actor"]), jax.tree_util.tree_leaves(actor)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # and MATD3's simultaneous step differs from it (it uses the batch's actions for the others)
    _, famm = _family("matd3")
    newm, _ = jax.jit(famm.learner._actor_step)(ls, batch, key)
    assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(newm["actor"])[0]),
                           np.asarray(jax.tree_util.tree_leaves(new["actor"])[0]))


# ---- SAC -------------------------------------------------------------------------------------------
def test_sac_critic_target_matches_numpy_and_temperature_moves_the_right_way():
    cfg, fam = _family("masac", alpha=0.3)
    sac = fam.learner
    ls = sac.init(jax.random.PRNGKey(0))
    batch, key = _batch(fam, jax.random.PRNGKey(1)), jax.random.PRNGKey(2)
    k_next, _ = jax.random.split(key)
    a_next, lp_next = sac._sample(k_next, sac.actor.apply_all(ls["actor"], batch["next_obs"]), sac.amask)
    # the squashed Gaussian's log-probability against numpy
    out = np.asarray(sac.actor.apply_all(ls["actor"], batch["next_obs"]), np.float64)
    mu, log_std = out[..., :5], np.clip(out[..., 5:], -20, 2)
    u = mu + np.exp(log_std) * np.asarray(jax.random.normal(k_next, mu.shape), np.float64)
    ref_lp = np.sum(-0.5 * ((u - mu) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
                    - np.log(0.5 * (1 - np.tanh(u) ** 2) + 1e-6), axis=-1)
    np.testing.assert_allclose(np.asarray(lp_next), ref_lp, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(a_next), 0.5 + 0.5 * np.tanh(u), rtol=1e-5, atol=1e-6)
    new, met = jax.jit(sac.update)(key, ls, jax.tree_util.tree_map(lambda v: v[None], batch))
    b = batch["obs"].shape[0]
    x_next = np.concatenate([np.asarray(batch["next_gs"]), np.asarray(a_next).reshape(b, -1)], axis=1)
    q_next = np.min([_np_mlp(_take(ls["target_critic"], k), x_next)[:, 0] for k in range(2)], axis=0)
    y = np.asarray(batch["reward"]) + cfg.gamma * (1 - np.asarray(batch["terminated"])) * (
        q_next - np.sum(0.3 * np.asarray(lp_next), axis=-1))
    x = np.concatenate([np.asarray(batch["gs"]), np.asarray(batch["action"]).reshape(b, -1)], axis=1)
    ref = sum(np.mean((_np_mlp(_take(ls["critic"], k), x)[:, 0] - y) ** 2) for k in range(2))
    assert float(met["critic_loss"]) == pytest.approx(ref, rel=1e-4)
    # temperature: with the policy's entropy above the target (-|A| = -5), alpha must fall
    assert float(met["entropy"]) > -5.0 and np.all(np.asarray(new["log_alpha"]) < np.asarray(ls["log_alpha"]))


# ---- DDQN / QMIX --------------------------------------------------------------------------------------
def _np_td_loss(err, delta):
    """The squared TD error, or Huber's (quadratic within delta, 2 delta |e| - delta^2 beyond)."""
    if delta <= 0:
        return err ** 2
    return np.where(np.abs(err) <= delta, err ** 2, 2 * delta * np.abs(err) - delta ** 2)


@pytest.mark.parametrize("delta", [0.0, 0.5])
def test_double_q_target_matches_numpy(delta):
    cfg, fam = _family("ddqn", share_q_params=False, td_huber_delta=delta)
    q = fam.learner
    ls = q.init(jax.random.PRNGKey(0))
    ls = {**ls, "target": jax.tree_util.tree_map(lambda v: v * 0.7, ls["params"])}
    batch = _batch(fam, jax.random.PRNGKey(1))
    _, met = jax.jit(q.update)(jax.random.PRNGKey(2), ls, jax.tree_util.tree_map(lambda v: v[None], batch))
    b, n = batch["obs"].shape[:2]
    loss, errs = 0.0, []
    for i in range(n):
        online = _np_mlp(_take(ls["params"]["q"], i), np.asarray(batch["next_obs"])[:, i])
        target = _np_mlp(_take(ls["target"]["q"], i), np.asarray(batch["next_obs"])[:, i])
        a_star = np.argmax(online, axis=1)                        # the online net chooses...
        y = np.asarray(batch["reward"]) + cfg.gamma * (1 - np.asarray(batch["terminated"])) * target[np.arange(b), a_star]
        q_sa = _np_mlp(_take(ls["params"]["q"], i), np.asarray(batch["obs"])[:, i])[np.arange(b),
                                                                                      np.asarray(batch["action"])[:, i]]
        loss += np.mean(_np_td_loss(q_sa - y, delta)) / n         # ...the target net values it
        errs.append(np.abs(q_sa - y))
    if delta > 0:   # both of Huber's pieces are exercised
        assert np.any(np.concatenate(errs) < delta) and np.any(np.concatenate(errs) > delta)
    assert float(met["q_loss"]) == pytest.approx(loss, rel=1e-4)


def test_softmax_target_matches_numpy_respects_the_action_mask_and_tends_to_double_q():
    """``target_softmax_beta``: each agent's next value is sum_a softmax(beta Q_i(o', .))_a Q'_i(o', a)
    over its legal actions (an action masked out gets no weight), against a numpy loop; a very
    large beta gives the double-Q target's loss."""
    mask = np.ones((3, 5), bool)
    mask[0, 1] = mask[2, 4] = False                                 # two actions made illegal
    losses = {}
    for beta in (0.0, 2.0, 1e5):
        cfg, fam = _family("ddqn", share_q_params=False, target_softmax_beta=beta)
        q = fam.learner
        q.amask = jnp.asarray(mask)
        ls = q.init(jax.random.PRNGKey(0))
        ls = {**ls, "target": jax.tree_util.tree_map(lambda v: v * 0.7, ls["params"])}
        batch = _batch(fam, jax.random.PRNGKey(1))
        _, met = jax.jit(q.update)(jax.random.PRNGKey(2), ls, jax.tree_util.tree_map(lambda v: v[None], batch))
        losses[beta] = float(met["q_loss"])
        if beta != 2.0:
            continue
        b, n = batch["obs"].shape[:2]
        loss = 0.0
        for i in range(n):
            online = _np_mlp(_take(ls["params"]["q"], i), np.asarray(batch["next_obs"])[:, i])[:, mask[i]]
            target = _np_mlp(_take(ls["target"]["q"], i), np.asarray(batch["next_obs"])[:, i])[:, mask[i]]
            w = np.exp(beta * (online - online.max(1, keepdims=True)))
            w /= w.sum(1, keepdims=True)
            y = np.asarray(batch["reward"]) + cfg.gamma * (1 - np.asarray(batch["terminated"])) * (w * target).sum(1)
            q_sa = _np_mlp(_take(ls["params"]["q"], i), np.asarray(batch["obs"])[:, i])[
                np.arange(b), np.asarray(batch["action"])[:, i]]
            loss += np.mean((q_sa - y) ** 2) / n
        assert losses[beta] == pytest.approx(loss, rel=1e-4)
    assert losses[1e5] == pytest.approx(losses[0.0], rel=1e-5) and abs(losses[2.0] - losses[0.0]) > 1e-3
    # traced (as in a sweep), beta picks the same target: a select between the two
    from pemjax.algorithms.qlearning import QLearning

    def traced(beta):
        learner = QLearning(cfg.replace(target_softmax_beta=beta), fam.env, mix=False)
        learner.amask = jnp.asarray(mask)
        return learner.update(jax.random.PRNGKey(2), ls, jax.tree_util.tree_map(lambda v: v[None], batch))[1]["q_loss"]

    for beta in (0.0, 2.0):
        assert float(jax.jit(traced)(jnp.float32(beta))) == pytest.approx(losses[beta], rel=1e-6)


def test_vdn_mixer_target_loss_and_diagnostics_match_numpy():
    """``mixer = "vdn"``: Q_tot = sum_i Q_i(o_i, a_i), the target r + gamma (1 - d) sum_i Q'_i(o'_i,
    argmax_a Q_i(o'_i, a)) (double Q per agent, then summed), the squared error's mean; the update's
    diagnostics are the same means and a mixer gain of exactly 1."""
    cfg, fam = _family("qmix", share_q_params=False, mixer="vdn")
    q = fam.learner
    ls = q.init(jax.random.PRNGKey(0))
    assert set(ls["params"]) == {"q"}                                # no mixer parameters
    ls = {**ls, "target": jax.tree_util.tree_map(lambda v: v * 0.7, ls["params"])}
    batch = _batch(fam, jax.random.PRNGKey(1))
    _, met = jax.jit(q.update)(jax.random.PRNGKey(2), ls, jax.tree_util.tree_map(lambda v: v[None], batch))
    b, n = batch["obs"].shape[:2]
    q_sa, q_next = np.zeros((b, n)), np.zeros((b, n))
    for i in range(n):
        online = _np_mlp(_take(ls["params"]["q"], i), np.asarray(batch["next_obs"])[:, i])
        target = _np_mlp(_take(ls["target"]["q"], i), np.asarray(batch["next_obs"])[:, i])
        q_next[:, i] = target[np.arange(b), np.argmax(online, axis=1)]
        q_sa[:, i] = _np_mlp(_take(ls["params"]["q"], i), np.asarray(batch["obs"])[:, i])[
            np.arange(b), np.asarray(batch["action"])[:, i]]
    y = np.asarray(batch["reward"]) + cfg.gamma * (1 - np.asarray(batch["terminated"])) * q_next.sum(1)
    assert float(met["q_loss"]) == pytest.approx(np.mean((q_sa.sum(1) - y) ** 2), rel=1e-4)
    assert float(met["q_tot"]) == pytest.approx(q_sa.sum(1).mean(), rel=1e-4, abs=1e-5)
    assert float(met["q_taken"]) == pytest.approx(q_sa.mean(), rel=1e-4, abs=1e-5)
    assert float(met["td_target"]) == pytest.approx(y.mean(), rel=1e-4, abs=1e-5)
    assert float(met["mixer_gain"]) == 1.0


def test_qmix_mixer_gain_is_the_mean_derivative_of_q_tot_by_finite_differences():
    _, fam = _family("qmix")
    q = fam.learner
    ls = q.init(jax.random.PRNGKey(0))
    batch = _batch(fam, jax.random.PRNGKey(1))
    _, met = jax.jit(q.update)(None, ls, jax.tree_util.tree_map(lambda v: v[None], batch))
    q_i = np.asarray(jax.jit(q._chosen)(q.q_net.apply_all(ls["params"]["q"], batch["obs"]), batch["action"]), np.float64)
    mixed = jax.jit(q.mixed)
    mix = lambda v: np.asarray(mixed(ls["params"]["mixer"], jnp.asarray(v, jnp.float32), batch["gs"]), np.float64)
    h, fd = 1e-2, []
    for i in range(q_i.shape[1]):
        e = np.zeros_like(q_i)
        e[:, i] = h
        fd.append((mix(q_i + e) - mix(q_i - e)) / (2 * h))
    assert float(met["mixer_gain"]) == pytest.approx(np.mean(fd), rel=2e-2)
    assert float(met["mixer_gain"]) > 0 and float(met["mixer_gain"]) != pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("algo", ["ddqn", "qmix"])
def test_hard_target_updates_copy_the_online_networks_every_k_updates(algo):
    """``target_update_every`` = 3: the targets stay at their start for updates 1-2, equal the online
    networks right after update 3, stay there through 4-5 and are copied again at 6 (no polyak)."""
    _, fam = _family(algo, target_update_every=3, polyak=0.5)
    q = fam.learner
    ls = q.init(jax.random.PRNGKey(0))
    ls = {**ls, "target": jax.tree_util.tree_map(lambda v: v * 0.5, ls["params"])}
    start = ls["target"]
    step = jax.jit(q.update)
    same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                            zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    copied = None
    for k in range(1, 7):
        ls, _ = step(None, ls, jax.tree_util.tree_map(lambda v: v[None], _batch(fam, jax.random.PRNGKey(k))))
        assert int(ls["updates"]) == k
        if k % 3 == 0:
            assert same(ls["target"], ls["params"]) and not same(ls["target"], start)
            copied = ls["params"]
        else:
            assert same(ls["target"], start if copied is None else copied)
            assert not same(ls["target"], ls["params"])


def test_q_adam_eps_and_weight_decay_make_the_first_step_adamw_written_out():
    """One DDQN update from a fresh optimiser state: Adam's bias-corrected moments are g and g^2
    there, so the step is exactly ``-lr (g / (|g| + eps) + wd p)``; the gradient g comes from the
    same update with the optimiser replaced by the identity (``p + g``)."""
    big = {"max_grad_norm": 1e6, "share_q_params": False}           # no clipping: the step sees g itself
    _, fam = _family("ddqn", **big)
    ls = fam.learner.init(jax.random.PRNGKey(0))
    batch = jax.tree_util.tree_map(lambda v: v[None], _batch(fam, jax.random.PRNGKey(1)))
    fam.learner.tx = optax.identity()
    plus_g, _ = fam.learner.update(None, {**ls, "opt": optax.identity().init(ls["params"])}, batch)
    g = jax.tree_util.tree_map(lambda a, b: np.asarray(a, np.float64) - np.asarray(b, np.float64),
                               plus_g["params"], ls["params"])
    lr, eps, wd = 1e-2, 1e-3, 0.1
    _, fam = _family("ddqn", actor_lr=lr, q_adam_eps=eps, q_weight_decay=wd, **big)
    new, _ = jax.jit(fam.learner.update)(None, fam.learner.init(jax.random.PRNGKey(0)), batch)
    expect = jax.tree_util.tree_map(lambda p, gg: np.asarray(p, np.float64) - lr * (gg / (np.abs(gg) + eps)
                                                                                      + wd * np.asarray(p, np.float64)),
                                    ls["params"], g)
    assert any(np.any((np.abs(x) > 0) & (np.abs(x) < eps)) for x in jax.tree_util.tree_leaves(g))   # eps matters
    for a, b in zip(jax.tree_util.tree_leaves(new["params"]), jax.tree_util.tree_leaves(expect)):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-6)


def test_huber_td_loss_is_the_squared_error_within_delta_and_linear_beyond():
    from pemjax.algorithms.qlearning import td_loss
    err = jnp.linspace(-5.0, 5.0, 101)
    np.testing.assert_allclose(np.asarray(td_loss(err, 0.0)), np.asarray(err) ** 2, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(td_loss(err, 2.0)), _np_td_loss(np.asarray(err), 2.0), rtol=1e-5, atol=1e-6)
    # the gradient is bounded by 2 delta (the point of it: a large TD error cannot blow up a step)
    g = jax.vmap(jax.grad(lambda e: td_loss(e, 2.0)))(err)
    assert float(jnp.max(jnp.abs(g))) == pytest.approx(4.0) and abs(float(g[50])) < 1e-5


def test_qmix_is_monotonic_and_reduces_to_vdn_with_unit_weights():
    mixer = QMixer(num_agents=3, embed=8)
    params = mixer.init(jax.random.PRNGKey(0), jnp.zeros((3,)), jnp.zeros((6,)))
    q = jax.random.normal(jax.random.PRNGKey(1), (64, 3)) * 5
    s = jax.random.normal(jax.random.PRNGKey(2), (64, 6))
    grads = jax.vmap(jax.grad(lambda q, s: mixer.apply(params, q, s)))(q, s)
    assert float(jnp.min(grads)) >= 0.0
    # hypernetworks that output W1 = I (embed = N), b1 = c > |q| (elu is the identity there), w2 = 1,
    # b2 = -N c: then Q_tot = sum_i Q_i, i.e. VDN
    vdn = QMixer(num_agents=3, embed=3)
    p = jax.tree_util.tree_map(jnp.zeros_like, vdn.init(jax.random.PRNGKey(0), jnp.zeros((3,)), jnp.zeros((6,))))
    pp = jax.tree_util.tree_map(lambda x: x, p)["params"]
    c = 100.0
    pp["hyper_w1"]["bias"] = jnp.eye(3).reshape(-1)          # hyper_w1 output -> W1 = I
    pp["hyper_b1"]["bias"] = jnp.full((3,), c)                # b1 = c
    pp["hyper_w2"]["bias"] = jnp.ones((3,))                   # hyper_w2 output -> w2 = 1
    pp["hyper_b2"]["bias"] = jnp.array([-3 * c])              # b2 = -N c
    np.testing.assert_allclose(np.asarray(vdn.apply({"params": pp}, q, s)), np.asarray(q.sum(-1)), rtol=1e-5, atol=1e-3)


def test_qmix_mixer_init_scale_scales_only_the_weight_outputs():
    """``init_scale`` multiplies the initial kernels of hyper_w1 / hyper_w2 exactly (same key), leaves
    every other parameter as flax's default initialisation gives it, and keeps the mixer monotonic;
    at large negative agent values (spread's are ~ -130) the default mixer's ELU saturates (no
    gradient reaches the agents), the small-scale one's does not."""
    args = (jax.random.PRNGKey(0), jnp.zeros((3,)), jnp.zeros((6,)))
    base = QMixer(num_agents=3, embed=8).init(*args)["params"]
    small = QMixer(num_agents=3, embed=8, init_scale=0.01).init(*args)["params"]
    # the default is flax's LeCun normal: variance 1 / fan_in (64 hidden units in)
    assert np.var(np.asarray(base["hyper_w1"]["kernel"])) == pytest.approx(1 / 64, rel=0.15)
    for name in base:
        for leaf in base[name]:
            want = base[name][leaf] * (0.01 if name in ("hyper_w1", "hyper_w2") and leaf == "kernel" else 1.0)
            np.testing.assert_allclose(np.asarray(small[name][leaf]), np.asarray(want), rtol=1e-6)
    q = -130.0 + jax.random.normal(jax.random.PRNGKey(1), (64, 3))
    s = jax.random.normal(jax.random.PRNGKey(2), (64, 6))

    def grads(params, scale):
        mixer = QMixer(num_agents=3, embed=8, init_scale=scale)
        return jax.vmap(jax.grad(lambda q, s: mixer.apply({"params": params}, q, s)))(q, s)

    g_base, g_small = grads(base, 1.0), grads(small, 0.01)
    assert float(jnp.min(g_small)) >= 0.0
    assert float(jnp.max(g_base)) < 1e-6 < float(jnp.min(g_small))


def test_qmix_learns_a_one_step_additive_game():
    """A one-step cooperative game whose answer is known: every agent i is paid 1 for action i + 1
    (team reward = the count, minus 4), joint actions uniformly random, every step terminal. QMIX's
    update alone must fit Q_tot (loss -> 0) and its greedy joint action must be (1, 2, 3)."""
    _, fam = _family("qmix", hidden=[64, 64])
    q, n = fam.learner, fam.env.num_agents
    like = fam.transition_like()
    b = 256

    def batch(key):
        a = jax.random.randint(key, (b, n), 0, fam.env.action_dim)
        obs, gs = jnp.full((b,) + like["obs"].shape, 0.5), jnp.full((b,) + like["gs"].shape, 0.5)
        r = jnp.sum(a == jnp.arange(1, n + 1), axis=1).astype(jnp.float32) - 4.0
        return {"obs": obs, "gs": gs, "action": a, "reward": r, "terminated": jnp.ones((b,)),
                "next_obs": obs, "next_gs": gs}

    @jax.jit
    def train(ls):
        def one(ls, key):
            ls, met = q.update(key, ls, jax.tree_util.tree_map(lambda v: v[None], batch(key)))
            return ls, met["q_loss"]
        return jax.lax.scan(one, ls, jax.random.split(jax.random.PRNGKey(1), 1500))

    ls, losses = train(q.init(jax.random.PRNGKey(0)))
    greedy = q.act(ls["params"], jnp.full(like["obs"].shape, 0.5))
    assert np.asarray(greedy).tolist() == [1, 2, 3], (np.asarray(greedy), float(losses[-1]))
    assert float(losses[0]) > 1.0 and float(jnp.mean(losses[-100:])) < 1e-2, (float(losses[0]), float(losses[-1]))


def test_epsilon_greedy_only_picks_valid_actions_and_anneals():
    _, fam = _family("ddqn", epsilon_anneal_steps=1000)
    q = fam.learner
    ls = q.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (512, 3, fam.env.obs_dim))
    avail = jnp.zeros((512, 3, 5), bool).at[..., 1].set(True).at[..., 3].set(True)   # only 1 and 3 legal
    a = q.explore(jax.random.PRNGKey(2), ls, obs, 0, avail=avail)
    assert set(np.unique(np.asarray(a))) <= {1, 3} and len(np.unique(np.asarray(a))) == 2
    assert float(q.epsilon(0)) == 1.0 and float(q.epsilon(500)) == pytest.approx(0.525)
    assert float(q.epsilon(10 ** 6)) == pytest.approx(0.05)


# ---- the replay buffer -----------------------------------------------------------------------------
def test_buffer_wraps_around_and_samples_only_filled_slots():
    import flashbax as fbx
    buf = fbx.make_item_buffer(max_length=8, min_length=2, sample_batch_size=8, add_batches=True)
    draw = lambda st, seed: np.concatenate([np.asarray(buf.sample(st, k).experience["x"])
                                            for k in jax.random.split(jax.random.PRNGKey(seed), 64)])
    st = buf.init({"x": jnp.zeros(())})
    st = buf.add(st, {"x": jnp.array([1.0, 2.0, 3.0])})
    assert set(np.unique(draw(st, 0))) == {1.0, 2.0, 3.0}      # never the empty slots
    for k in range(4):
        st = buf.add(st, {"x": jnp.array([10.0, 11.0, 12.0]) + 10 * k})
    got = set(np.unique(draw(st, 1)).tolist())
    assert got == {21.0, 22.0, 30.0, 31.0, 32.0, 40.0, 41.0, 42.0}   # the newest 8 of 15: the oldest were overwritten


def test_reward_scale_and_bootstrap_truncated_change_only_the_stored_reward_and_terminal_flag():
    """Random warm-up actions for 30 steps of 4 spread envs (which never terminate and truncate at
    step 25), default against reward_scale 0.25 with bootstrap_truncated = false (one compile each):
    the second stores exactly a quarter of the team rewards, the 25th step of every env as terminal
    (the default: none), and everything else the same."""
    out = {}
    for over in ({}, {"reward_scale": 0.25, "bootstrap_truncated": False}):
        _, fam = _family("qmix", warmup_steps=200, **over)
        st = fam.init(jax.random.PRNGKey(4))
        it = jax.jit(fam.iteration)
        for _ in range(3):                                          # 3 x 10 steps of 4 envs
            st, _ = it(st)
        out[bool(over)] = {k: np.asarray(v)[0, :120] for k, v in jax.device_get(st.buffer.experience).items()}
    base, changed = out[False], out[True]
    assert np.any(base["reward"] != 0)
    np.testing.assert_array_equal(changed["reward"], 0.25 * base["reward"])
    assert not base["terminated"].any()
    expect = np.zeros((30, 4))
    expect[24] = 1.0
    np.testing.assert_array_equal(changed["terminated"].reshape(30, 4), expect)
    for k in base:
        if k not in ("reward", "terminated"):
            np.testing.assert_array_equal(changed[k], base[k], err_msg=k)


# ---- through the engine ----------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["matd3", "hatd3", "masac", "ddqn", "qmix"])
def test_every_off_policy_algorithm_trains_deterministically(algo):
    cfg, _ = _family(algo)
    train = jax.jit(jax.vmap(make_train(cfg)))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    out, again = train(keys), train(keys)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    met = jax.device_get(out["metrics"])
    assert cfg.num_iterations == 6 and met["env_steps"][0, -1] == 240
    np.testing.assert_array_equal(met["updating"][0], [0, 1, 1, 1, 1, 1])   # warm-up: the first 40 steps
    for k in fam_losses(algo):
        assert np.all(np.isfinite(met[k])) and np.all(met[k][:, 0] == 0) and np.any(met[k][:, 1:] != 0), k
    assert np.all(np.isfinite(np.asarray(out["eval"]["eval_return"])))


def fam_losses(algo):
    return {"matd3": ("critic_loss", "actor_loss"), "hatd3": ("critic_loss", "actor_loss"),
            "masac": ("critic_loss", "actor_loss", "alpha_loss"), "ddqn": ("q_loss",), "qmix": ("q_loss",)}[algo]


def test_an_off_policy_sweep_point_equals_a_separate_run_with_that_value():
    """MATD3 with polyak swept (traced) against a separate run with the last point's value baked in."""
    cfg, _ = _family("matd3", sweep={"polyak": [0.005, 0.5]})
    train = make_train(cfg)
    n = len(cfg.sweep_points())
    out = jax.jit(jax.vmap(train))(jnp.tile(jax.random.PRNGKey(0)[None], (n, 1)), jnp.zeros(n, jnp.int32),
                                   train.engine.hparams())
    for p, point in list(enumerate(cfg.sweep_points()))[-1:]:
        alone = jax.jit(make_train(cfg.at_point(point)))(jax.random.PRNGKey(0))
        for k, v in alone["metrics"].items():
            np.testing.assert_allclose(np.asarray(out["metrics"][k])[p], np.asarray(v), rtol=1e-4, atol=1e-5,
                                       err_msg=f"{point} {k}")
    losses = np.asarray(out["metrics"]["critic_loss"])[:, -1]
    assert len(set(losses.tolist())) == n                     # every point trained differently


def test_resume_with_a_filled_buffer_is_bitwise(tmp_path):
    """In process: a HATD3 run whose buffer has wrapped, resumed from its second-to-last checkpoint,
    ends with the same parameters and metrics bytes (the buffer is part of the checkpointed state).
    The SIGKILL version in its own processes is the slow test below."""
    cfg = load_config("spread", "hatd3", {**TINY, "seeds": 2, "total_steps": 480, "checkpoint_every": 4})
    res = run_training(cfg, out_root=tmp_path / "runs", progress=False, plot=False)
    run = res["run_dir"]
    again = tmp_path / "again"
    shutil.copytree(run, again)
    last = max(int(p.name) for p in (again / "checkpoints").iterdir() if p.is_dir())
    shutil.rmtree(again / "checkpoints" / str(last))
    (again / "checkpoints" / f"{last}.manifest.json").unlink()
    res2 = run_training(cfg, progress=False, plot=False, resume=again)
    assert res2["summary"]["resumed_from_iteration"] == 8
    assert (again / "params.msgpack").read_bytes() == (run / "params.msgpack").read_bytes()
    assert (again / "metrics.jsonl").read_bytes() == (run / "metrics.jsonl").read_bytes()
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert max(r["buffer_fill"] for r in rows) == 1.0       # the 200-slot buffer filled up and wrapped


@pytest.mark.slow   # three processes; the in-process resume above is in the default suite
def test_sigkilled_with_a_filled_buffer_and_resumed_is_bitwise(tmp_path):
    """A real SIGKILL (own process) after chunk 3's metrics, before its checkpoint, then resume:
    params and metrics byte-identical to an uninterrupted run; the buffer had wrapped by then (200
    slots, 40 transitions per iteration). The processes compile at the suite's fast XLA settings:
    what this adds to tests/test_reliability.py's production-settings chain is the replay buffer's
    state surviving the kill."""
    over = {**TINY, "checkpoint_every": 2}
    over.pop("total_steps")
    argv = ["train", "--env", "spread", "--algo", "hatd3", "--seeds", "2", "--steps", "480", "--no-progress",
            "--no-plot", *[f"--set={k}={json.dumps(v)}" for k, v in over.items()]]
    cache = tmp_path / "cache"
    done = {}
    for name, kill in (("a", ""), ("k", "metrics:3")):
        out, err = (p := start_cli(argv + ["--out", tmp_path / name], cache, kill=kill,
                                   production=False)).communicate(timeout=900)
        assert p.returncode == (-signal.SIGKILL if kill else 0), err[-3000:]
        (done[name],) = [d for d in (tmp_path / name).iterdir() if d.is_dir()]
    k = done["k"]
    killed_at = sorted({json.loads(l)["iteration"] for l in (k / "metrics.jsonl").read_text().splitlines()})
    assert killed_at == [1, 2, 3, 4, 5, 6] and not (k / "params.msgpack").exists()
    out, err = (p := start_cli(argv + ["--resume", k], cache, production=False)).communicate(timeout=900)
    assert p.returncode == 0 and "resumed at iteration 4" in out, err[-3000:]
    a = done["a"]
    assert (a / "params.msgpack").read_bytes() == (k / "params.msgpack").read_bytes()
    assert (a / "metrics.jsonl").read_bytes() == (k / "metrics.jsonl").read_bytes()
    rows = [json.loads(l) for l in (a / "metrics.jsonl").read_text().splitlines()]
    assert [r["buffer_fill"] for r in rows if r["seed"] == 0][4:] == [1.0] * 8


def test_nan_guard_stops_an_off_policy_run_with_the_last_good_checkpoint(tmp_path, capsys):
    """A ``wrap_step`` makes seed 1's critics NaN just before iteration 5: the guard names the
    critic loss at iteration 5, seed 1; the checkpoints up to iteration 4 stay and nothing final is written."""
    from pemjax.host import checkpoint as ckpt
    from pemjax.cli import main as cli_main

    wrap = nan_learner_entry_before("critic", iteration=5, seed=1)
    over = {**TINY, "checkpoint_every": 2}
    over.pop("total_steps")
    rc = cli_main(["train", "--env", "spread", "--algo", "matd3", "--seeds", "2", "--steps", "240", "--no-progress",
                   "--no-plot", "--out", str(tmp_path), *[f"--set={k}={json.dumps(v)}" for k, v in over.items()]],
                  wrap_step=wrap)
    err = capsys.readouterr().err.strip()
    assert rc == 3 and len(err.splitlines()) == 1 and "non-finite critic_loss at iteration 5, seed 1" in err, err
    (run,) = list(tmp_path.iterdir())
    assert ckpt.valid_iterations(run / "checkpoints") == [2, 4]     # the newest two kept
    assert not (run / "summary.json").exists() and not (run / "params.msgpack").exists()


@pytest.mark.parametrize("over,needle", [
    ({"algo": "matd3", "env_kwargs": {"continuous": False}}, "needs continuous actions"),
    ({"algo": "qmix"}, "needs discrete actions"),
    ({"algo": "matd3", "replay_batch_size": 500}, "must not exceed buffer_size"),
    ({"algo": "matd3", "policy_freq": 3}, "must divide update_per_train x train_interval"),
    ({"algo": "matd3", "buffer_size": 0}, "positive"),
    ({"algo": "ddqn", "env_kwargs": {"continuous": False}, "epsilon_finish": 1.5}, "[0, 1]"),
    ({"algo": "matd3", "pem": {"mode": "scalar"}}, "no PEM variant"),
    ({"algo": "qmix", "env_kwargs": {"continuous": False}, "mixer_init_scale": 0.0}, "mixer_init_scale"),
    ({"algo": "qmix", "env_kwargs": {"continuous": False}, "td_huber_delta": -1.0}, "td_huber_delta"),
    ({"algo": "matd3", "reward_scale": 0.0}, "reward_scale"),
    ({"algo": "ddqn", "env_kwargs": {"continuous": False}, "q_adam_eps": 0.0}, "q_adam_eps"),
    ({"algo": "qmix", "env_kwargs": {"continuous": False}, "q_weight_decay": -0.1}, "q_weight_decay"),
    ({"algo": "qmix", "env_kwargs": {"continuous": False}, "mixer": "sum"}, "mixer='sum'"),
    ({"algo": "ddqn", "env_kwargs": {"continuous": False}, "target_update_every": -1}, "target_update_every"),
    ({"algo": "ddqn", "env_kwargs": {"continuous": False}, "mixer": "vdn"}, "has no mixer"),
    ({"algo": "matd3", "target_update_every": 100}, "DDQN / QMIX only"),
    ({"algo": "masac", "target_softmax_beta": 1.0}, "DDQN / QMIX only"),
    ({"algo": "qmix", "env_kwargs": {"continuous": False}, "target_softmax_beta": -1.0}, "target_softmax_beta"),
])
def test_bad_off_policy_configs_are_one_line_errors(over, needle):
    algo = over.pop("algo")
    with pytest.raises(ConfigError) as e:
        load_config("spread", algo, {**TINY, **over})
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_a_buffer_that_does_not_fit_in_memory_is_refused(tmp_path, capsys):
    from pemjax.cli import main as cli_main
    rc = cli_main(["train", "--env", "spread", "--algo", "matd3", "--seeds", "64", "--set", "buffer_size=100000000",
                   "--out", str(tmp_path / "x"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "GiB are available" in err[-1] and not (tmp_path / "x").exists()
