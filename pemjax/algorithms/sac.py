"""MASAC: multi-agent soft actor-critic with squashed Gaussian per-agent actors, twin centralized
critics on the global state and the joint action, and an automatically tuned temperature per agent.

One update (``policy_freq`` = 1):

- critic: ``y = r + gamma (1 - terminated) (min_k Q'_k(s', a') - sum_i alpha_i log pi_i(a'_i|o'_i))``
  with ``a'_i ~ pi_i(.|o'_i)``; loss ``mse(Q_1, y) + mse(Q_2, y)``;
- actors, every agent at once (the MA scheme: the others' actions from the batch): agent i
  minimises ``mean(alpha_i log pi_i(a_i|o_i) - min_k Q_k(s, a))`` with its own action
  reparameterised;
- temperatures: ``log alpha_i`` minimises ``-mean(log alpha_i (log pi_i + target_i))`` with the
  target entropy ``target_i = -|A_i|`` (the number of the agent's real action dimensions);
- critic targets: polyak averaging.

The policy: ``u ~ N(mu(o), sigma(o))`` per real action dimension (``log sigma`` clipped to
[-20, 2]), ``a = mid + scale * tanh(u)``, ``log pi(a) = log N(u) - sum log(scale (1 - tanh(u)^2))``;
the deterministic action is ``mid + scale * tanh(mu)``.
"""
from __future__ import annotations

import math
from typing import Any, Dict

import jax
import jax.numpy as jnp
import optax

from pemjax.algorithms.agent_nets import ContinuousActorCritic, polyak

_LOG_2PI = math.log(2.0 * math.pi)


class SAC(ContinuousActorCritic):
    guarded = ("critic_loss", "actor_loss", "alpha_loss")

    def __init__(self, cfg, env):
        super().__init__(cfg, env, heads=2)                                     # mean and log std
        self.target_entropy = -jnp.sum(self.amask, axis=1)                      # [N]: -|A_i|
        self.actor_tx, self.critic_tx = optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)
        self.alpha_tx = optax.adam(cfg.sac.alpha_lr)

    def init(self, key) -> Dict[str, Any]:
        k_a, k_c = jax.random.split(key)
        actor = self.actor.init(k_a)
        critic = self.init_critics(k_c)
        log_alpha = jnp.full((self.n,), math.log(self.cfg.sac.alpha))
        return {"actor": actor, "critic": critic, "target_critic": critic, "log_alpha": log_alpha,
                "actor_opt": jax.vmap(self.actor_tx.init)(actor), "critic_opt": self.critic_tx.init(critic),
                "alpha_opt": self.alpha_tx.init(log_alpha)}

    # ---- the squashed Gaussian -----------------------------------------------------------------
    def _heads(self, out):
        mu, log_std = out[..., :self.adim], jnp.clip(out[..., self.adim:], -20.0, 2.0)
        return mu, log_std

    def _sample(self, key, out, amask):
        """Reparameterised action and its log-probability over the real dimensions."""
        mu, log_std = self._heads(out)
        u = mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
        t = jnp.tanh(u)
        lp = -0.5 * jnp.square((u - mu) / jnp.exp(log_std)) - log_std - 0.5 * _LOG_2PI
        lp = lp - jnp.log(self.scale * (1.0 - jnp.square(t)) + 1e-6)
        return (self.mid + self.scale * t) * amask, jnp.sum(lp * amask, axis=-1)   # = squash(u), t reused

    def act(self, actor_params, obs):
        mu, _ = self._heads(self.actor.apply_all(actor_params, obs))
        return self.squash(mu, self.amask)

    def explore(self, key, ls, obs, env_steps):
        a, _ = self._sample(key, self.actor.apply_all(ls["actor"], obs), self.amask)
        return a

    # ---- learning --------------------------------------------------------------------------------
    def update(self, key, ls, batches):
        cfg = self.cfg
        batch = jax.tree_util.tree_map(lambda v: v[0], batches)      # policy_freq = 1
        k_next, k_act = jax.random.split(key)
        alpha = jnp.exp(ls["log_alpha"])
        twin = self.twin_q

        a_next, lp_next = self._sample(k_next, self.actor.apply_all(ls["actor"], batch["next_obs"]), self.amask)
        q_next = jnp.min(twin(ls["target_critic"], batch["next_gs"], a_next), axis=0)
        y = batch["reward"] + cfg.gamma * (1.0 - batch["terminated"]) * (q_next - jnp.sum(alpha * lp_next, axis=-1))
        y = jax.lax.stop_gradient(y)

        def critic_loss(critic):
            return jnp.sum(jnp.mean(jnp.square(twin(critic, batch["gs"], batch["action"]) - y[None]), axis=1))

        c_loss, g = jax.value_and_grad(critic_loss)(ls["critic"])
        upd, c_opt = self.critic_tx.update(g, ls["critic_opt"], ls["critic"])
        critic = optax.apply_updates(ls["critic"], upd)

        keys = jax.random.split(k_act, self.n)

        def agent_loss(p_i, agent, k):
            out = self.actor.apply_one(p_i, batch["obs"], agent)
            a_i, lp_i = self._sample(k, out, self.amask[agent])
            joint = batch["action"].at[:, agent].set(a_i)
            q = jnp.min(twin(critic, batch["gs"], joint), axis=0)
            return jnp.mean(alpha[agent] * lp_i - q), jax.lax.stop_gradient(lp_i)

        def agent_step(agent, opt_i, k):
            p_i = jax.tree_util.tree_map(lambda v: v[agent], ls["actor"])
            (l, lp_i), g = jax.value_and_grad(agent_loss, has_aux=True)(p_i, agent, k)
            upd, opt_i = self.actor_tx.update(g, opt_i, p_i)
            return optax.apply_updates(p_i, upd), opt_i, l, jnp.mean(lp_i)

        actor, a_opt, a_losses, lps = jax.vmap(agent_step)(jnp.arange(self.n), ls["actor_opt"], keys)

        def alpha_loss(log_alpha):
            return -jnp.mean(log_alpha * (lps + self.target_entropy))

        al_loss, g = jax.value_and_grad(alpha_loss)(ls["log_alpha"])
        upd, al_opt = self.alpha_tx.update(g, ls["alpha_opt"], ls["log_alpha"])
        log_alpha = optax.apply_updates(ls["log_alpha"], upd) if cfg.sac.auto_alpha else ls["log_alpha"]
        ls = {**ls, "actor": actor, "critic": critic, "actor_opt": a_opt, "critic_opt": c_opt,
              "log_alpha": log_alpha, "alpha_opt": al_opt,
              "target_critic": polyak(ls["target_critic"], critic, cfg.offpolicy.polyak)}
        return ls, {"critic_loss": c_loss, "actor_loss": jnp.mean(a_losses), "alpha_loss": al_loss,
                    "alpha": jnp.mean(jnp.exp(log_alpha)), "entropy": -jnp.mean(lps)}

    def export(self, ls) -> Dict[str, Any]:
        return {"actor": ls["actor"], "critic": ls["critic"], "log_alpha": ls["log_alpha"]}
