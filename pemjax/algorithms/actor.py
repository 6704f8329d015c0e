"""Actor updates: HAPPO/HAA2C's sequential agent-by-agent scheme and MAPPO's simultaneous one.

Both run ``ppo_epoch`` epochs x ``num_minibatch`` minibatches of gradient steps; the entropy
channel goes through PEM (``pem.mode``): ``off``/``scalar`` add a scalar term to the objective,
``gradient`` filters the entropy gradient with positive-negative momentum before the optimizer.
Each agent's PEM clock advances only on that agent's own gradient steps.

The entropy that enters the objective (the bonus and PEM's input) is the per-sample mean over the
minibatch (``entropy_measure = "mean"``), or, with ``"minibatch_sum"`` and continuous actions, the
sum over the minibatch's samples (per agent; over agents x samples for MAPPO's shared actor):
HARL's continuous-action term before its 2024-10 fix, whose ``(B,) * (B, 1)`` broadcast with the
active masks summed the per-sample entropies instead of averaging them. Both are the mean times a
static factor (``entropy_scale``); logged entropies are per-sample means either way.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict

import jax
import jax.numpy as jnp
import optax

from pemjax.core import pem as P
from pemjax.algorithms.losses import OBJECTIVES
from pemjax.algorithms.minibatch import shuffled_minibatches
from pemjax.algorithms.registry import spec
from pemjax.core.rollout import ActorSet

#: how the objective's entropy is measured over a minibatch (``Config.entropy_measure``)
ENTROPY_MEASURES = ("mean", "minibatch_sum")


def entropy_scale(measure: str, actors: ActorSet, samples: int) -> float:
    """The factor from the per-sample mean entropy to the objective's entropy: 1 for ``mean`` and
    for discrete actions (HARL's discrete term was a mean), else the samples the sum runs over:
    ``samples`` per agent, times the agents for a shared actor."""
    if measure not in ENTROPY_MEASURES:
        raise ValueError(f"entropy_measure={measure!r}; valid: {', '.join(ENTROPY_MEASURES)}")
    if measure == "mean" or not actors.policy.continuous:
        return 1.0
    return float(samples * (actors.num_agents if actors.shared else 1))


def measured_entropy(h, scale: float):
    """The objective's entropy from the per-sample mean ``h`` (no multiply for ``mean``: bitwise as before)."""
    return h if scale == 1.0 else scale * h


def entropy_note(measure: str, scale: float, entropy_coef: float, pem_on: bool) -> str | None:
    """One start-up line saying what ``minibatch_sum`` does to the entropy term (None for ``mean``)."""
    if measure == "mean":
        return None
    if scale == 1.0:
        return "entropy_measure minibatch_sum: discrete actions keep the per-sample mean (as HARL's term did)"
    return (f"entropy_measure minibatch_sum: the objective's entropy is summed over {scale:,.0f} samples per "
            f"minibatch{' (the input of PEM too)' if pem_on else ''}; effective entropy_coef "
            f"{entropy_coef:g} x {scale:,.0f} = {entropy_coef * scale:g}")


@dataclass(frozen=True)
class ActorUpdate:
    actors: ActorSet
    tx: optax.GradientTransformation
    objective: Callable
    clip: float
    ppo_epoch: int
    num_minibatch: int
    entropy_coef: float
    pem_mode: str
    pem_roles: str
    pem_beta: float
    pem_beta0: Any
    pem_coef: float
    #: the objective's entropy = this x the minibatch's per-sample mean (``entropy_scale``)
    entropy_scale: float = 1.0

    @classmethod
    def from_config(cls, cfg, actors: ActorSet, tx):
        op = cfg.onpolicy
        return cls(actors=actors, tx=tx, objective=OBJECTIVES[spec(cfg.algo).learner], clip=op.clip,
                   ppo_epoch=op.ppo_epoch, num_minibatch=op.num_minibatch, entropy_coef=op.entropy_coef,
                   pem_mode=cfg.pem.mode, pem_roles=cfg.pem.roles, pem_beta=cfg.pem.beta,
                   pem_beta0=cfg.pem.beta0, pem_coef=cfg.pem.coef,
                   entropy_scale=entropy_scale(op.entropy_measure, actors, cfg.batch_size // op.num_minibatch))

    # ---- PEM state ---------------------------------------------------------------------------
    @property
    def pem_tx(self):
        return P.pem_gradient(beta=self.pem_beta, beta0=self.pem_beta0, c_entropy=self.entropy_coef,
                              coef=self.pem_coef)

    def init_pem(self, actor_params):
        """Gradient mode: parameter-shaped buffers (one clock per agent); else scalar states [N]."""
        n = self.actors.num_agents
        if self.pem_mode == "gradient":
            if self.actors.shared:
                return self.pem_tx.init(actor_params)
            return jax.vmap(self.pem_tx.init)(actor_params)
        return P.pem_init((n,))

    def _entropy_term(self, state, h):
        return P.entropy_term(state, h, mode=self.pem_mode, beta=self.pem_beta, c_entropy=self.entropy_coef,
                              roles=self.pem_roles, coef=self.pem_coef)

    # ---- one gradient step ---------------------------------------------------------------------
    def _step(self, params, opt_state, pem_state, objective_fn):
        """``objective_fn(params) -> (L_clip, H, aux)`` with ``H`` (per-sample means) shaped like the
        scalar PEM state; the objective's entropy is ``entropy_scale * H``."""
        scale = self.entropy_scale
        if self.pem_mode == "gradient":
            (l_clip, h, aux), vjp = jax.vjp(objective_fn, params)
            zero_l, zero_h = jnp.zeros_like(l_clip), jnp.zeros_like(h)
            g_clip = vjp((jnp.ones_like(l_clip), zero_h, jax.tree_util.tree_map(jnp.zeros_like, aux)))[0]
            # mean over agents of H (one state for a shared actor, H is that agent's for sequential)
            g_ent = vjp((zero_l, jnp.full_like(h, scale / h.size), jax.tree_util.tree_map(jnp.zeros_like, aux)))[0]
            ascent, pem_state = P.combine_pem_gradient(g_clip, g_ent, pem_state, self.pem_tx)
            grads = jax.tree_util.tree_map(jnp.negative, ascent)
            term = jnp.zeros(())
        else:
            def loss(p):
                l_clip, h, aux = objective_fn(p)
                term, new_state = self._entropy_term(pem_state, measured_entropy(h, scale))
                return -(l_clip + jnp.mean(term)), (l_clip, h, aux, jnp.mean(term), new_state)

            grads, (l_clip, h, aux, term, pem_state) = jax.grad(loss, has_aux=True)(params)
        updates, opt_state = self.tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics = {"actor_objective": l_clip, "entropy": jnp.mean(h), "pem_term": term,
                   "actor_grad_norm": optax.tree_utils.tree_norm(grads), **aux}
        return params, opt_state, pem_state, metrics

    def _epochs(self, key, params, opt_state, pem_state, batch: Dict[str, jax.Array], make_objective):
        """``ppo_epoch`` x ``num_minibatch`` steps over ``batch`` (leading axis = samples)."""
        def epoch(carry, k):
            params, opt_state, pem_state = carry
            shuffled = shuffled_minibatches(k, batch, self.num_minibatch)

            def minibatch(carry, mb):
                params, opt_state, pem_state = carry
                params, opt_state, pem_state, met = self._step(params, opt_state, pem_state, make_objective(mb))
                return (params, opt_state, pem_state), met

            return jax.lax.scan(minibatch, (params, opt_state, pem_state), shuffled)

        (params, opt_state, pem_state), met = jax.lax.scan(
            epoch, (params, opt_state, pem_state), jax.random.split(key, self.ppo_epoch))
        return params, opt_state, pem_state, jax.tree_util.tree_map(lambda v: jnp.mean(v, axis=(0, 1)), met)

    # ---- HAPPO / HAA2C ---------------------------------------------------------------------------
    def sequential(self, key, params, opt_state, pem_state, obs, actions, old_logp, adv, avail=None):
        """Agents in a fresh random order, each updated with ``M`` = product of the already
        updated agents' new/old ratios (recomputed over the whole batch after each agent).

        ``obs [B, N, D]``, ``actions [B, N, ...]``, ``old_logp [B, N]``, ``adv [B]``; ``avail [B, N, A]``
        the legal actions of each sample (None: only the static masks). Recurrent: ``obs`` a ``Seq``
        of ``B`` chunks, the others ``[B, C, N, ...]`` / ``adv [B, C]``; minibatches are whole chunks."""
        actors, policy = self.actors, self.actors.policy
        n = actors.num_agents
        in_mask, a_mask = jnp.asarray(actors.input_mask), jnp.asarray(actors.action_mask)
        k_perm, k_upd = jax.random.split(key)
        order = jax.random.permutation(k_perm, n)
        x_all = actors.actor_input(obs)
        take = lambda tree, i: jax.tree_util.tree_map(lambda v: v[i], tree)
        ax = adv.ndim   # the agent axis of actions / log-probs / avail: 1, or 2 for recurrent chunks [B, C, N, ...]

        def agent_body(carry, inputs):
            params, opt_state, pem_state, factor = carry
            agent, k = inputs
            p_i, o_i, s_i = take(params, agent), take(opt_state, agent), take(pem_state, agent)
            x_i, a_i = actors.agent_input(x_all, agent), jnp.take(actions, agent, axis=ax)
            lp_i = jnp.take(old_logp, agent, axis=ax)
            im, am = in_mask[agent], a_mask[agent]
            if avail is not None:   # [B, A]: this agent's legal actions per sample
                am = jnp.logical_and(am, jnp.take(avail, agent, axis=ax))

            def make_objective(mb):
                am = mb["am"] if "am" in mb else a_mask[agent]

                def objective(p):
                    out, std = policy.apply(p, mb["x"], im)
                    logp = policy.log_prob(mb["a"], out, std, am)
                    h = jnp.mean(policy.entropy(out, std, am))
                    l_clip = self.objective(logp, mb["old_logp"], mb["adv"], mb["factor"], self.clip)
                    ratio = jnp.exp(logp - mb["old_logp"])
                    aux = {"approx_kl": jnp.mean((ratio - 1.0) - (logp - mb["old_logp"])),
                           "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > self.clip).astype(jnp.float32))}
                    return l_clip, h, aux
                return objective

            batch = {"x": x_i, "a": a_i, "old_logp": lp_i, "adv": adv, "factor": factor}
            if avail is not None:
                batch["am"] = am
            p_i, o_i, s_i, met = self._epochs(k, p_i, o_i, s_i, batch, make_objective)
            out, std = policy.apply(p_i, x_i, im)
            new_logp = policy.log_prob(a_i, out, std, am)
            factor = jax.lax.stop_gradient(factor * jnp.exp(new_logp - lp_i))
            put = lambda tree, leaf: jax.tree_util.tree_map(lambda v, u: v.at[agent].set(u), tree, leaf)
            carry = (put(params, p_i), put(opt_state, o_i), put(pem_state, s_i), factor)
            return carry, (agent, met)

        init = (params, opt_state, pem_state, jnp.ones_like(adv))
        (params, opt_state, pem_state, _), (agents, met) = jax.lax.scan(
            agent_body, init, (order, jax.random.split(k_upd, n)))
        # per-agent metrics back in agent order, then averaged for the log
        inv = jnp.argsort(agents)
        met = jax.tree_util.tree_map(lambda v: v[inv], met)
        out = {k: jnp.mean(v) for k, v in met.items()}
        out["entropy_per_agent"] = met["entropy"]
        return params, opt_state, pem_state, out

    # ---- MAPPO ------------------------------------------------------------------------------------
    def simultaneous(self, key, params, opt_state, pem_state, obs, actions, old_logp, adv, avail=None):
        """One shared actor, all agents at once, no ``M`` factor. PEM: one scalar state per agent
        (the objective adds their mean, Alg. 1's E_i[m_t^i]); gradient mode filters the gradient of
        the agents' mean entropy with one state."""
        actors, policy = self.actors, self.actors.policy
        a_mask = jnp.asarray(actors.action_mask)
        x = actors.actor_input(obs)

        def make_objective(mb):
            am = mb["am"] if "am" in mb else a_mask

            def objective(p):
                out, std = actors.apply_all(p, mb["x"])
                logp = policy.log_prob(mb["a"], out, std, am)              # [b, N] (recurrent [b, C, N])
                samples = tuple(range(mb["adv"].ndim))
                h = jnp.mean(policy.entropy(out, std, am), axis=samples)     # [N]
                l_clip = self.objective(logp, mb["old_logp"], mb["adv"][..., None], 1.0, self.clip)
                ratio = jnp.exp(logp - mb["old_logp"])
                aux = {"approx_kl": jnp.mean((ratio - 1.0) - (logp - mb["old_logp"])),
                       "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > self.clip).astype(jnp.float32)),
                       "entropy_per_agent": h}
                return l_clip, h, aux
            return objective

        batch = {"x": x, "a": actions, "old_logp": old_logp, "adv": adv}
        if avail is not None:
            batch["am"] = actors.legal(avail)
        params, opt_state, pem_state, met = self._epochs(key, params, opt_state, pem_state, batch, make_objective)
        return params, opt_state, pem_state, met
