"""DDQN and QMIX for discrete actions: per-agent Q networks ``Q_i(o_i, .)`` (one parameter set per
agent, or shared with the agent's one-hot id appended: ``share_q_params``), double-Q targets and
polyak-averaged target networks, epsilon-greedy acting with a linear schedule. Only valid actions
are ever chosen, taken a maximum over or explored: each agent's static ``action_mask`` (padded
actions of heterogeneous agents) and, for environments that have them, the per-step legal actions.

- DDQN (independent learners on the team reward): ``y_i = r + gamma (1 - terminated)
  Q'_i(o'_i, argmax_a Q_i(o'_i, a))``; loss ``mean_i mse(Q_i(o_i, a_i), y_i)``.
- QMIX (Rashid et al., 2018): ``Q_tot = mixer(Q_1(o_1, a_1), ..., Q_N(o_N, a_N); s)``, monotonic
  in every ``Q_i`` (``pemjax.core.networks.QMixer``); ``y = r + gamma (1 - terminated) Q'_tot(s',
  [Q'_i(o'_i, argmax_a Q_i(o'_i, a))]_i)``; loss ``mse(Q_tot, y)``. The mixer has a target too.
  With ``mixer = "vdn"`` the mixer is the sum ``Q_tot = sum_i Q_i`` (VDN, Sunehag et al., 2018).

With ``target_softmax_beta`` = beta > 0 the target's per-agent next value is the softmax
expectation ``sum_a softmax(beta Q_i(o'_i, .))_a Q'_i(o'_i, a)`` over the legal actions instead of
``Q'_i(o'_i, argmax_a Q_i(o'_i, a))`` (the Boltzmann softmax operator of Song et al., 2019, per
agent; Pan et al., 2021 use a joint-action form of it against QMIX's overestimation): it tends to
the double-Q value as beta grows and to the uniform mean as beta falls, so it leans less on the
maximum of noisy values.

The targets follow the online networks by polyak (``(1 - polyak) target + polyak online`` after every
update), or, with ``target_update_every`` = K > 0, are copied from them after every K-th update.

Besides the loss and gradient norm, an update reports ``q_taken`` (the mean chosen-action value of
the agents, ``Q_i(o_i, a_i)``) and ``td_target`` (the mean target ``y``); QMIX also ``q_tot`` (the
mean mixed value) and ``mixer_gain`` (the mean ``dQ_tot / dQ_i`` over the batch and the agents, 1 for
VDN): what tells a mixer that amplifies the agents' values from one that passes them through.

With ``td_huber_delta`` = d > 0 the squared TD error ``e^2`` becomes Huber's: ``e^2`` for ``|e| <= d``,
``2 d |e| - d^2`` beyond (twice optax's ``huber_loss``, so that it equals the squared error where the
two agree); 0 (the default) keeps the squared error.

Gradients are clipped to ``max_grad_norm`` before AdamW (``actor_lr`` is the Q networks' rate,
``q_adam_eps`` its epsilon, ``q_weight_decay`` its decoupled weight decay; the default 0 is Adam).
"""
from __future__ import annotations

from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import optax

from pemjax.core import distributions as D
from pemjax.algorithms.agent_nets import AgentMLP, polyak
from pemjax.core.networks import PlainMLP, QMixer


def td_loss(err, delta):
    """``err^2`` where ``delta <= 0``, else Huber's ``err^2`` / ``2 delta |err| - delta^2`` (quadratic
    within ``delta``, linear beyond; a select, so ``delta`` may be traced, as in a sweep)."""
    delta = jnp.asarray(delta, err.dtype)
    safe = jnp.where(delta > 0, delta, 1.0)
    return jnp.where(delta > 0, 2.0 * optax.huber_loss(err, delta=safe), jnp.square(err))


class QLearning:
    guarded = ("q_loss",)

    def __init__(self, cfg, env, mix: bool):
        self.cfg, self.mix = cfg, mix
        self.n, self.adim = env.num_agents, env.action_dim
        self.amask = jnp.asarray(env.action_mask)                                # [N, A] valid actions
        self.q_net = AgentMLP(PlainMLP(tuple(cfg.hidden), self.adim, cfg.activation, cfg.layer_norm), self.n,
                              env.obs_mask, shared=cfg.qlearning.share_q_params)
        q = cfg.qlearning
        self.mixer = (QMixer(self.n, embed=q.mixer_embed, hyper_hidden=q.hypernet_hidden,
                             init_scale=q.mixer_init_scale) if mix and q.mixer == "qmix" else None)
        self.gs_dim = env.global_state_dim
        self.tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                              optax.adamw(cfg.actor_lr, eps=q.q_adam_eps, weight_decay=q.q_weight_decay))

    def init(self, key) -> Dict[str, Any]:
        k_q, k_m = jax.random.split(key)
        params = {"q": self.q_net.init(k_q)}
        if self.mixer is not None:
            params["mixer"] = self.mixer.init(k_m, jnp.zeros((self.n,)), jnp.zeros((self.gs_dim,)))
        ls = {"params": params, "target": params, "opt": self.tx.init(params)}
        if self.cfg.qlearning.target_update_every > 0:   # the updates taken, for the hard target copies
            ls["updates"] = jnp.zeros((), jnp.int32)
        return ls

    # ---- acting --------------------------------------------------------------------------------
    def _legal(self, avail: Optional[jax.Array]):
        return self.amask if avail is None else jnp.logical_and(self.amask, avail)

    def values(self, q_params, obs, avail=None):
        """``[..., N, A]`` Q values, illegal actions at the masked logit (never the argmax)."""
        return D.masked_logits(self.q_net.apply_all(q_params, obs), self._legal(avail))

    def act(self, params, obs, avail=None):
        return jnp.argmax(self.values(params["q"], obs, avail), axis=-1).astype(jnp.int32)

    def epsilon(self, env_steps):
        cfg = self.cfg
        frac = jnp.clip(env_steps / max(cfg.qlearning.epsilon_anneal_steps, 1), 0.0, 1.0)
        return cfg.qlearning.epsilon_start + frac * (cfg.qlearning.epsilon_finish - cfg.qlearning.epsilon_start)

    def explore(self, key, ls, obs, env_steps, avail=None):
        k_eps, k_rand = jax.random.split(key)
        greedy = self.act(ls["params"], obs, avail)
        legal = jnp.broadcast_to(self._legal(avail), greedy.shape + (self.adim,))
        random = jax.random.categorical(k_rand, jnp.where(legal, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)
        explore = jax.random.uniform(k_eps, greedy.shape) < self.epsilon(env_steps)
        return jnp.where(explore, random, greedy)

    # ---- learning --------------------------------------------------------------------------------
    def mixed(self, mixer_params, q, gs):
        """``Q_tot [B]`` from the agents' values ``q [B, N]`` and the global state ``gs [B, G]``."""
        if self.mixer is None:   # VDN
            return jnp.sum(q, axis=-1)
        return self.mixer.apply(mixer_params, q, gs)

    def _chosen(self, q_all, actions):
        return jnp.take_along_axis(q_all, actions[..., None].astype(jnp.int32), axis=-1)[..., 0]

    def update(self, key, ls, batches):
        del key
        cfg = self.cfg
        batch = jax.tree_util.tree_map(lambda v: v[0], batches)      # one batch per update
        target = ls["target"]
        # double Q: the online networks choose a', the target networks value it
        legal = self._legal(batch.get("next_avail"))
        online_next = self.q_net.apply_all(ls["params"]["q"], batch["next_obs"])                   # [B, N, A]
        target_next = self.q_net.apply_all(target["q"], batch["next_obs"])
        a_next = jnp.argmax(D.masked_logits(online_next, legal), axis=-1)
        q_next = self._chosen(target_next, a_next)                                                # [B, N]
        beta = cfg.qlearning.target_softmax_beta
        if isinstance(beta, jax.Array) or beta > 0:   # traced in a sweep: a select
            w = jax.nn.softmax(jnp.where(legal, beta * online_next, -jnp.inf), axis=-1)
            soft = jnp.sum(jnp.where(legal, w * target_next, 0.0), axis=-1)
            q_next = jnp.where(beta > 0, soft, q_next)
        not_done = 1.0 - batch["terminated"]

        if self.mix:
            y = batch["reward"] + cfg.gamma * not_done * self.mixed(target.get("mixer"), q_next, batch["next_gs"])
        else:
            y = batch["reward"][:, None] + cfg.gamma * not_done[:, None] * q_next
        y = jax.lax.stop_gradient(y)

        def loss(params):
            q_i = self._chosen(self.q_net.apply_all(params["q"], batch["obs"]), batch["action"])   # [B, N]
            q = self.mixed(params.get("mixer"), q_i, batch["gs"]) if self.mix else q_i
            return jnp.mean(td_loss(q - y, cfg.qlearning.td_huber_delta)), (q_i, q)

        (l, (q_i, q)), g = jax.value_and_grad(loss, has_aux=True)(ls["params"])
        updates, opt = self.tx.update(g, ls["opt"], ls["params"])
        params = optax.apply_updates(ls["params"], updates)
        met = {"q_loss": l, "q_grad_norm": optax.tree_utils.tree_norm(g), "q_taken": jnp.mean(q_i),
               "td_target": jnp.mean(y)}
        if self.mix:
            # dQ_tot/dQ_i at the batch's values (each Q_tot[b] depends on its own row q_i[b] only)
            _, pull = jax.vjp(lambda qq: self.mixed(ls["params"].get("mixer"), qq, batch["gs"]), q_i)
            met.update(q_tot=jnp.mean(q), mixer_gain=jnp.mean(pull(jnp.ones_like(q))[0]))
        new = {"params": params, "opt": opt}
        if cfg.qlearning.target_update_every > 0:
            count = ls["updates"] + 1
            copy = count % cfg.qlearning.target_update_every == 0
            new["target"] = jax.tree_util.tree_map(lambda t, o: jnp.where(copy, o, t), target, params)
            new["updates"] = count
        else:
            new["target"] = polyak(target, params, cfg.offpolicy.polyak)
        return new, met

    def export(self, ls) -> Dict[str, Any]:
        return {"actor": ls["params"]}
