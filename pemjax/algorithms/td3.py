"""MATD3 and HATD3 (HARL's definitions): deterministic per-agent actors, twin centralized critics
``Q_k(s, a_1..a_N)`` on the global state and the joint action, clipped double-Q targets with
target-policy smoothing, delayed actor updates and polyak-averaged targets.

One update group = ``policy_freq`` critic updates (each on its own sampled batch, each followed by
the critic targets' soft update), then one actor update on the last batch and the actor targets'
soft update (HARL updates the actors and their targets on every ``policy_freq``-th critic update,
with that update's batch, and the critic targets after every critic update):

- critic: ``y = r + gamma (1 - terminated) min_k Q'_k(s', a')``, ``a'_i = clip(mu'_i(o'_i) +
  clip(eps, -c, c), low, high)``, ``eps ~ N(0, (sigma * scale)^2)``, ``c = noise_clip * scale``,
  ``scale = (high - low) / 2``; loss ``mse(Q_1, y) + mse(Q_2, y)``, one Adam over both critics;
- actors, MATD3: every agent at once, each maximising ``Q_1(s, a)`` with its own action from its
  actor and the others' actions from the batch;
- actors, HATD3: agents one after another (a fresh random order, or ``fixed_order``), starting
  from every actor's current action; each maximises ``Q_1(s, a)`` with the already updated
  agents' *new* actions, then its own action is recomputed with its new parameters;
- targets: ``theta' <- (1 - polyak) theta' + polyak theta`` (critics: every critic update;
  actors: every actor update).

Actors: a plain MLP with a tanh output scaled to the action box (``mean + scale * tanh``); acting
adds ``N(0, (expl_noise * scale)^2)`` and clips. Padded action dimensions are zero throughout.
"""
from __future__ import annotations

from typing import Any, Dict

import jax
import jax.numpy as jnp
import optax

from pemjax.algorithms.agent_nets import ContinuousActorCritic, polyak


class TD3(ContinuousActorCritic):
    guarded = ("critic_loss", "actor_loss")

    def __init__(self, cfg, env, sequential: bool):
        super().__init__(cfg, env)
        self.sequential = sequential
        self.actor_tx = optax.adam(cfg.actor_lr)
        self.critic_tx = optax.adam(cfg.critic_lr)

    # ---- state ---------------------------------------------------------------------------------
    def init(self, key) -> Dict[str, Any]:
        k_a, k_c = jax.random.split(key)
        actor = self.actor.init(k_a)
        critic = self.init_critics(k_c)
        return {"actor": actor, "critic": critic, "target_actor": actor, "target_critic": critic,
                "actor_opt": jax.vmap(self.actor_tx.init)(actor), "critic_opt": self.critic_tx.init(critic)}

    # ---- acting --------------------------------------------------------------------------------
    def act(self, actor_params, obs):
        """Deterministic actions ``[..., N, A]`` in the action box (zero in padded dimensions)."""
        out = self.actor.apply_all(actor_params, obs)
        return self.squash(out, self.amask)

    def explore(self, key, ls, obs, env_steps):
        a = self.act(ls["actor"], obs)
        a = a + self.cfg.td3.expl_noise * self.scale * jax.random.normal(key, a.shape)
        return jnp.clip(a, self.low, self.high) * self.amask

    # ---- learning --------------------------------------------------------------------------------
    def target_actions(self, target_actor, next_obs, key):
        """Target-policy smoothing: the target actors' actions plus Gaussian noise of
        ``policy_noise`` (in units of the action box's half-width), clipped at ``noise_clip``,
        the sum clipped to the box."""
        cfg = self.cfg
        a_next = self.act(target_actor, next_obs)
        noise = jnp.clip(cfg.td3.policy_noise * self.scale * jax.random.normal(key, a_next.shape),
                         -cfg.td3.noise_clip * self.scale, cfg.td3.noise_clip * self.scale)
        return jnp.clip(a_next + noise, self.low, self.high) * self.amask

    def _critic_step(self, ls, batch, key):
        cfg = self.cfg
        a_next = self.target_actions(ls["target_actor"], batch["next_obs"], key)
        q_next = self.twin_q(ls["target_critic"], batch["next_gs"], a_next)
        y = batch["reward"] + cfg.gamma * (1.0 - batch["terminated"]) * jnp.min(q_next, axis=0)
        y = jax.lax.stop_gradient(y)

        def loss(critic):
            q = self.twin_q(critic, batch["gs"], batch["action"])   # [2, B]
            return jnp.sum(jnp.mean(jnp.square(q - y[None]), axis=1))

        l, g = jax.value_and_grad(loss)(ls["critic"])
        updates, opt = self.critic_tx.update(g, ls["critic_opt"], ls["critic"])
        return {**ls, "critic": optax.apply_updates(ls["critic"], updates), "critic_opt": opt}, l

    def _agent_step(self, ls_actor, opt_i, agent, critic_one, batch, actions):
        """Agent ``agent``'s actor step maximising ``Q_1`` with the joint action ``actions`` in which
        its own entry comes from its actor. Returns its new params slice and optimizer state."""
        take = lambda t: jax.tree_util.tree_map(lambda v: v[agent], t)
        p_i = take(ls_actor)

        def loss(p):
            own = self.squash(self.actor.apply_one(p, batch["obs"], agent), self.amask[agent])
            return -jnp.mean(self.q(critic_one, batch["gs"], actions.at[:, agent].set(own)))

        l, g = jax.value_and_grad(loss)(p_i)
        updates, opt_i = self.actor_tx.update(g, opt_i, p_i)
        return optax.apply_updates(p_i, updates), opt_i, l

    def _actor_step(self, ls, batch, key):
        critic_one = jax.tree_util.tree_map(lambda v: v[0], ls["critic"])
        put = lambda tree, i, leaf: jax.tree_util.tree_map(lambda v, u: v.at[i].set(u), tree, leaf)
        take = lambda t, i: jax.tree_util.tree_map(lambda v: v[i], t)
        if not self.sequential:   # MATD3: all agents at once, the others' actions from the batch
            new, opt, losses = jax.vmap(
                lambda i, o: self._agent_step(ls["actor"], o, i, critic_one, batch, batch["action"]),
                in_axes=(0, 0))(jnp.arange(self.n), ls["actor_opt"])
            return {**ls, "actor": new, "actor_opt": opt}, jnp.mean(losses)
        order = jnp.arange(self.n) if self.cfg.td3.fixed_order else jax.random.permutation(key, self.n)
        actions = jax.lax.stop_gradient(self.act(ls["actor"], batch["obs"]))

        def body(carry, agent):   # HATD3: each agent sees the already updated agents' new actions
            actor, opt, actions = carry
            p_i, o_i, l = self._agent_step(actor, take(opt, agent), agent, critic_one, batch, actions)
            actor, opt = put(actor, agent, p_i), put(opt, agent, o_i)
            own = self.squash(self.actor.apply_one(p_i, batch["obs"], agent), self.amask[agent])
            return (actor, opt, actions.at[:, agent].set(jax.lax.stop_gradient(own))), l

        (actor, opt, _), losses = jax.lax.scan(body, (ls["actor"], ls["actor_opt"], actions), order)
        return {**ls, "actor": actor, "actor_opt": opt}, jnp.mean(losses)

    def update(self, key, ls, batches):
        """One update group on ``batches`` (``[policy_freq, B, ...]``)."""
        keys = jax.random.split(key, self.cfg.offpolicy.policy_freq + 1)

        tau = self.cfg.offpolicy.polyak

        def critic_body(ls, xs):   # HARL: the critic's target follows after every critic step
            batch, k = xs
            ls, loss = self._critic_step(ls, batch, k)
            return {**ls, "target_critic": polyak(ls["target_critic"], ls["critic"], tau)}, loss

        with jax.named_scope("critic_update"):
            ls, critic_losses = jax.lax.scan(critic_body, ls, (batches, keys[:-1]))
        last = jax.tree_util.tree_map(lambda v: v[-1], batches)
        with jax.named_scope("actor_update"):
            ls, actor_loss = self._actor_step(ls, last, keys[-1])   # the actors' targets only after theirs
            ls = {**ls, "target_actor": polyak(ls["target_actor"], ls["actor"], tau)}
        return ls, {"critic_loss": jnp.mean(critic_losses), "actor_loss": actor_loss}

    def export(self, ls) -> Dict[str, Any]:
        return {"actor": ls["actor"], "critic": ls["critic"]}

