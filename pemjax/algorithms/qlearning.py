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

``RecurrentQLearning`` (``recurrent = true``) is the same pair with PyMARL's RNN agent, trained on
whole episodes with optional TD(lambda) targets (``td_lambda_targets``).

Gradients are clipped to ``max_grad_norm`` before AdamW (``actor_lr`` is the Q networks' rate,
``q_adam_eps`` its epsilon, ``q_weight_decay`` its decoupled weight decay; the default 0 is Adam).
"""
from __future__ import annotations

from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import optax

from pemjax.core import distributions as D
from pemjax.algorithms.agent_nets import AgentMLP, AgentRNN, polyak
from pemjax.core.networks import PlainMLP, QMixer, RecurrentQ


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
        return self._epsilon_greedy(key, self.act(ls["params"], obs, avail), env_steps, avail)

    def _epsilon_greedy(self, key, greedy, env_steps, avail):
        """``greedy`` actions, each replaced by a uniformly random legal one with probability epsilon."""
        k_eps, k_rand = jax.random.split(key)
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

    def _next_value(self, online_next, target_next, legal):
        """Each agent's next-state value in the target, ``[..., N]`` from ``[..., N, A]``: the target
        value of the online argmax over the legal actions (double Q), or with ``target_softmax_beta``
        > 0 the softmax expectation of the target values under the online ones."""
        a_next = jnp.argmax(D.masked_logits(online_next, legal), axis=-1)
        q_next = self._chosen(target_next, a_next)
        beta = self.cfg.qlearning.target_softmax_beta
        if isinstance(beta, jax.Array) or beta > 0:   # traced in a sweep: a select
            w = jax.nn.softmax(jnp.where(legal, beta * online_next, -jnp.inf), axis=-1)
            soft = jnp.sum(jnp.where(legal, w * target_next, 0.0), axis=-1)
            q_next = jnp.where(beta > 0, soft, q_next)
        return q_next

    def update(self, key, ls, batches):
        del key
        cfg = self.cfg
        batch = jax.tree_util.tree_map(lambda v: v[0], batches)      # one batch per update
        target = ls["target"]
        # double Q: the online networks choose a', the target networks value it
        legal = self._legal(batch.get("next_avail"))
        online_next = self.q_net.apply_all(ls["params"]["q"], batch["next_obs"])                   # [B, N, A]
        target_next = self.q_net.apply_all(target["q"], batch["next_obs"])
        q_next = self._next_value(online_next, target_next, legal)                                # [B, N]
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
        met = {"q_loss": l, "q_grad_norm": optax.tree_utils.tree_norm(g), "q_taken": jnp.mean(q_i),
               "td_target": jnp.mean(y)}
        if self.mix:
            # dQ_tot/dQ_i at the batch's values (each Q_tot[b] depends on its own row q_i[b] only)
            _, pull = jax.vjp(lambda qq: self.mixed(ls["params"].get("mixer"), qq, batch["gs"]), q_i)
            met.update(q_tot=jnp.mean(q), mixer_gain=jnp.mean(pull(jnp.ones_like(q))[0]))
        return self._apply(ls, g), met

    def _apply(self, ls, g):
        """One AdamW step on the gradient ``g``, then the targets' update (polyak or a hard copy)."""
        cfg, target = self.cfg, ls["target"]
        updates, opt = self.tx.update(g, ls["opt"], ls["params"])
        params = optax.apply_updates(ls["params"], updates)
        new = {"params": params, "opt": opt}
        if cfg.qlearning.target_update_every > 0:
            count = ls["updates"] + 1
            copy = count % cfg.qlearning.target_update_every == 0
            new["target"] = jax.tree_util.tree_map(lambda t, o: jnp.where(copy, o, t), target, params)
            new["updates"] = count
        else:
            new["target"] = polyak(target, params, cfg.offpolicy.polyak)
        return new

    def export(self, ls) -> Dict[str, Any]:
        return {"actor": ls["params"]}


def td_lambda_targets(reward, not_done, q_next, filled, gamma, lam):
    """TD(lambda) targets along an episode (time on axis 1): ``y_t = r_t + gamma (1 - terminated_t)
    ((1 - lam) Q'_{t+1} + lam G_{t+1})``, ``G_{t+1} = y_{t+1}`` while step ``t + 1`` is part of the
    episode (``filled``), else ``Q'_{t+1}`` (an episode cut by the time limit bootstraps there).
    ``lam = 0``: the one-step targets ``r_t + gamma (1 - terminated_t) Q'_{t+1}``; ``lam = 1``: the
    discounted return to the episode's end (plus the bootstrap of a truncated one).
    ``reward``, ``not_done``, ``filled`` ``[B, T]``; ``q_next [B, T, ...]`` (``Q'_{t+1}``: the
    next-state value of step ``t``, per agent or mixed)."""
    grow = lambda v: v.reshape(v.shape + (1,) * (q_next.ndim - v.ndim))
    filled_next = jnp.concatenate([filled[:, 1:], jnp.zeros_like(filled[:, :1])], axis=1)
    xs = tuple(jnp.swapaxes(v, 0, 1) for v in (grow(reward), grow(not_done), q_next, grow(filled_next)))

    def back(g_next, x):
        r, nd, qn, fn = x
        g = r + gamma * nd * ((1.0 - lam) * qn + lam * jnp.where(fn > 0, g_next, qn))
        return g, g

    _, y = jax.lax.scan(back, jnp.zeros_like(q_next[:, -1]), xs, reverse=True)
    return jnp.swapaxes(y, 0, 1)


class RecurrentQLearning(QLearning):
    """DDQN / QMIX with PyMARL's RNN agent (``recurrent = true``): ``fc -> GRU -> fc`` Q networks
    (``pemjax.core.networks.RecurrentQ``; shared with the agent id appended, or one per agent),
    trained on whole episodes (``[B, T + 1]`` observations, ``T`` = the env's ``max_steps``, steps
    past an episode's end masked by ``filled``). The Q values of every step come from one pass of
    the online (and of the target) network over the episode from a zero state; the targets are the
    double-Q next values (or their softmax form), mixed by the target mixer for QMIX, turned into
    TD(``td_lambda``) targets (``td_lambda_targets``; 0 = one-step); the loss is the TD loss
    averaged over the filled steps (and the agents, for DDQN). Acting carries each env's and
    agent's hidden state ``[E, N, L, H]`` through the episode."""

    def __init__(self, cfg, env, mix: bool):
        super().__init__(cfg, env, mix)
        self.q_net = AgentRNN(RecurrentQ(tuple(cfg.hidden), self.adim, cfg.activation, cfg.layer_norm,
                                         cfg.recurrent_layers), self.n, env.obs_mask,
                              shared=cfg.qlearning.share_q_params)

    # ---- acting --------------------------------------------------------------------------------
    def initial_state(self, batch: int):
        return self.q_net.initial_state(batch)

    def act_step(self, params, obs, h, start, avail=None):
        """Greedy legal actions ``[E, N]`` and the new hidden states."""
        q, h = self.q_net.step(params["q"], obs, h, start)
        return jnp.argmax(D.masked_logits(q, self._legal(avail)), axis=-1).astype(jnp.int32), h

    def explore_step(self, key, ls, obs, h, start, env_steps, avail=None):
        greedy, h = self.act_step(ls["params"], obs, h, start, avail)
        return self._epsilon_greedy(key, greedy, env_steps, avail), h

    def act(self, params, obs, avail=None):
        raise TypeError("a recurrent Q network acts with its hidden state: use act_step")

    # ---- learning --------------------------------------------------------------------------------
    def update(self, key, ls, batches):
        del key
        cfg = self.cfg
        ep = jax.tree_util.tree_map(lambda v: v[0], batches)      # one batch of episodes per update
        b, t1 = ep["obs"].shape[:2]
        h0, start = self.q_net.initial_state(b), jnp.zeros((b, t1), bool)   # every episode from a zero state
        legal_next = self._legal(ep["avail"][:, 1:] if "avail" in ep else None)
        target_all, _ = self.q_net.apply_seq(ls["target"]["q"], ep["obs"], h0, start)         # [B, T+1, N, A]
        filled, not_done = ep["filled"], 1.0 - ep["terminated"]
        lam = cfg.qlearning.td_lambda

        def loss(params):
            q_all, _ = self.q_net.apply_seq(params["q"], ep["obs"], h0, start)
            q_next = self._next_value(jax.lax.stop_gradient(q_all[:, 1:]), target_all[:, 1:], legal_next)   # [B, T, N]
            q_i = self._chosen(q_all[:, :-1], ep["action"])                                             # [B, T, N]
            if self.mix:
                q_next = self.mixed(ls["target"].get("mixer"), q_next, ep["gs"][:, 1:])                 # [B, T]
                q = self.mixed(params.get("mixer"), q_i, ep["gs"][:, :-1])
                w = filled
            else:
                q, w = q_i, jnp.broadcast_to(filled[..., None], q_i.shape)
            y = jax.lax.stop_gradient(td_lambda_targets(ep["reward"], not_done, q_next, filled, cfg.gamma, lam))
            err = td_loss(q - y, cfg.qlearning.td_huber_delta)
            return jnp.sum(w * err) / jnp.maximum(jnp.sum(w), 1.0), (q_i, q, y)

        (l, (q_i, q, y)), g = jax.value_and_grad(loss, has_aux=True)(ls["params"])
        steps = jnp.maximum(jnp.sum(filled), 1.0)
        masked_mean = lambda v: jnp.sum(v * filled.reshape(filled.shape + (1,) * (v.ndim - 2))) / (
            steps * (v.size // filled.size))
        met = {"q_loss": l, "q_grad_norm": optax.tree_utils.tree_norm(g), "q_taken": masked_mean(q_i),
               "td_target": masked_mean(y)}
        if self.mix:
            gs = ep["gs"][:, :-1]
            _, pull = jax.vjp(lambda qq: self.mixed(ls["params"].get("mixer"), qq, gs), q_i)
            met.update(q_tot=masked_mean(q), mixer_gain=masked_mean(pull(jnp.ones_like(q))[0]))
        return self._apply(ls, g), met
