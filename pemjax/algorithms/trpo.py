"""HATRPO's actor update (Zhong et al., JMLR 2024; HARL's definition): agents one after another in
a fresh random order, each taking one trust-region step on

    L(theta) = mean(M * ratio * A_hat) + PEM term,     ratio = pi_theta(a|o) / pi_old(a|o),

with ``M`` the product of the already-updated agents' new/old ratios (as in HAPPO). The PEM term is
the same as HAPPO's (``pem.mode`` off: ``entropy_coef * H``, which HARL's HATRPO does not have, so
``hatrpo``'s default ``entropy_coef`` is 0; scalar: the PEM filter). The step:

1. ``g = grad L`` at the old parameters; ``s`` = conjugate gradient (``cg_iters`` iterations,
   stopping early once the squared residual is below ``cg_residual_tol``) on
   ``F v = grad(grad KL . v) + cg_damping * v``, ``KL`` the mean over the batch of the agent's own
   ``KL(pi_old || pi_theta)``;
2. full step ``s * sqrt(2 * kl_threshold / s.F s)``, expected improvement ``g . step``;
3. backtracking line search over fractions ``backtrack_coeff ** k``, k < ``ls_step``: the first
   fraction whose KL is below ``kl_threshold``, whose improvement of L is positive and whose
   improvement / (fraction x expected improvement) exceeds ``accept_ratio`` is taken; if none is,
   the parameters stay exactly the old ones.

The Fisher-vector product is the Gauss-Newton form ``J^T K J`` of the KL's Hessian (exact at the
old parameters, where the KL's gradient in the distribution's outputs vanishes) with the actor
linearized once per step; the line search stops at the first acceptable fraction. Discrete actions use the exact
categorical KL (HARL uses ``sum_a [r_a - 1 - log r_a]`` of the log-probability ratios there).
Everything runs inside the jitted iteration; there is no optimizer (``opt_state`` is ``()``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, Tuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from pemjax.core import pem as P
from pemjax.algorithms.actor import entropy_scale, measured_entropy
from pemjax.core.rollout import ActorSet

Array = jax.Array


def conjugate_gradient(avp: Callable[[Array], Array], b: Array, iters: int, residual_tol: float) -> Array:
    """Approximate ``A^{-1} b`` for a symmetric positive-definite ``A`` given as ``avp(v) = A v``:
    at most ``iters`` iterations, stopping once the squared residual is below ``residual_tol``."""
    def cond(c):
        i, _, _, _, rr = c
        return (i < iters) & (rr >= residual_tol)

    def body(c):
        i, x, r, p, rr = c
        ap = avp(p)
        alpha = rr / jnp.dot(p, ap)
        x, r = x + alpha * p, r - alpha * ap
        rr_new = jnp.dot(r, r)
        return i + 1, x, r, r + (rr_new / rr) * p, rr_new

    init = (jnp.zeros((), jnp.int32), jnp.zeros_like(b), b, b, jnp.dot(b, b))
    return jax.lax.while_loop(cond, body, init)[1]


def fisher_vector_product(mean_kl: Callable[[Array], Array], x0: Array, damping: float) -> Callable[[Array], Array]:
    """``v -> H v + damping * v`` with ``H`` the Hessian of ``mean_kl`` at ``x0`` (the Fisher
    information of the policy there, since the KL and its gradient vanish at ``x0``), by
    forward-over-reverse differentiation: no Hessian is formed."""
    grad_kl = jax.grad(mean_kl)
    return lambda v: jax.jvp(grad_kl, (x0,), (v,))[1] + damping * v


def gauss_newton_fvp(outputs: Callable[[Array], Any], output_kl: Callable[[Any], Array], x0: Array,
                     damping: float) -> Callable[[Array], Array]:
    """The same ``v -> H v + damping * v`` as :func:`fisher_vector_product` for a KL that depends on
    the parameters only through the distribution's outputs, ``mean_kl(x) = output_kl(outputs(x))``
    with ``output_kl`` minimal (zero gradient) at ``outputs(x0)``: there the Hessian is exactly
    ``J^T K J`` (``J`` the Jacobian of ``outputs`` at ``x0``, ``K`` the Hessian of ``output_kl``;
    the term with the outputs' second derivatives is multiplied by the vanishing gradient). The
    network is linearized once, so each product costs one linear forward and one linear backward
    pass instead of differentiating a backward pass again."""
    phi0, jvp = jax.linearize(outputs, x0)
    vjp = jax.linear_transpose(jvp, x0)
    grad_kl = jax.grad(output_kl)

    def fvp(v):
        k_jv = jax.jvp(grad_kl, (phi0,), (jvp(v),))[1]
        return vjp(k_jv)[0] + damping * v
    return fvp


def trust_region_step(objective: Callable[[Array], Array], mean_kl: Callable[[Array], Array], x0: Array, *,
                      kl_threshold: float, damping: float, cg_iters: int, cg_residual_tol: float, ls_step: int,
                      backtrack_coeff: float, accept_ratio: float,
                      fvp: Callable[[Array], Array] | None = None) -> Tuple[Array, Dict[str, Array]]:
    """One trust-region step that maximises ``objective`` from ``x0`` (flat parameters), the
    trust region being ``mean_kl(x) < kl_threshold`` (``mean_kl(x0) = 0``). ``fvp`` is the damped
    Fisher-vector product (default: :func:`fisher_vector_product` of ``mean_kl``). Returns the new
    flat parameters (``x0`` itself, bitwise, when the line search accepts no fraction) and metrics.
    The line search evaluates the fractions one after another and stops at the first acceptable one
    (usually the first), as HARL's does."""
    l0, g = jax.value_and_grad(objective)(x0)
    if fvp is None:
        fvp = fisher_vector_product(mean_kl, x0, damping)
    s = conjugate_gradient(fvp, g, cg_iters, cg_residual_tol)
    shs = 0.5 * jnp.dot(s, fvp(s))
    full = jnp.sqrt(kl_threshold / shs) * s          # = s * sqrt(2 delta / s.F s)
    expected = jnp.dot(g, full)
    fractions = backtrack_coeff ** jnp.arange(ls_step, dtype=x0.dtype)

    def acceptable(k):
        x = x0 + fractions[k] * full
        improve, kl = objective(x) - l0, mean_kl(x)
        ok = (kl < kl_threshold) & (improve / (fractions[k] * expected) > accept_ratio) & (improve > 0)
        return ok & jnp.isfinite(improve) & jnp.isfinite(kl), improve, kl

    def cond(c):
        return (c[0] < ls_step) & ~c[1]

    def body(c):
        k = c[0]
        ok, improve, kl = acceptable(k)
        return jnp.where(ok, k, k + 1), ok, improve, kl

    zero = jnp.zeros((), x0.dtype)
    k, accepted, improve, kl = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), jnp.array(False), zero, zero))
    first = jnp.minimum(k, ls_step - 1)
    x = jnp.where(accepted, x0 + fractions[first] * full, x0)
    metrics = {"actor_objective": l0, "actor_grad_norm": jnp.linalg.norm(g),
               "trpo_accepted": accepted.astype(jnp.float32),
               "trpo_fraction": jnp.where(accepted, fractions[first], 0.0),
               "trpo_kl": jnp.where(accepted, kl, 0.0),
               "trpo_improvement": jnp.where(accepted, improve, 0.0),
               "trpo_expected_improvement": expected}
    return x, metrics


@dataclass(frozen=True)
class TrustRegionUpdate:
    """HATRPO's sequential actor update; same call signature as ``ActorUpdate.sequential``."""
    actors: ActorSet
    kl_threshold: float
    ls_step: int
    backtrack_coeff: float
    accept_ratio: float
    cg_iters: int
    cg_damping: float
    cg_residual_tol: float
    entropy_coef: float
    pem_mode: str
    pem_roles: str
    pem_beta: float
    pem_coef: float
    #: the objective's entropy = this x the batch's per-sample mean (``actor.entropy_scale``; the
    #: step sees the whole batch)
    entropy_scale: float = 1.0

    @classmethod
    def from_config(cls, cfg, actors: ActorSet):
        tr = cfg.trust_region
        return cls(actors=actors, kl_threshold=tr.kl_threshold, ls_step=tr.ls_step,
                   backtrack_coeff=tr.backtrack_coeff, accept_ratio=tr.accept_ratio, cg_iters=tr.cg_iters,
                   cg_damping=tr.cg_damping, cg_residual_tol=tr.cg_residual_tol, entropy_coef=cfg.onpolicy.entropy_coef,
                   pem_mode=cfg.pem.mode, pem_roles=cfg.pem.roles, pem_beta=cfg.pem.beta, pem_coef=cfg.pem.coef,
                   entropy_scale=entropy_scale(cfg.onpolicy.entropy_measure, actors, cfg.batch_size))

    def init_pem(self, actor_params):
        return P.pem_init((self.actors.num_agents,))

    def sequential(self, key, params, opt_state, pem_state, obs, actions, old_logp, adv, avail=None):
        """``obs [B, N, D]``, ``actions [B, N, ...]``, ``old_logp [B, N]``, ``adv [B]``, ``avail [B, N, A]``
        legal actions or None; ``opt_state`` is passed through (HATRPO has no optimizer)."""
        actors, policy = self.actors, self.actors.policy
        n = actors.num_agents
        in_mask, a_mask = jnp.asarray(actors.input_mask), jnp.asarray(actors.action_mask)
        order = jax.random.permutation(key, n)
        x_all = actors.actor_input(obs)
        take = lambda tree, i: jax.tree_util.tree_map(lambda v: v[i], tree)
        ax = adv.ndim   # the agent axis: 1, or 2 for recurrent chunks (``obs`` a ``Seq``, ``adv [B, C]``)

        def agent_body(carry, agent):
            params, pem_state, factor = carry
            p_i, s_i = take(params, agent), take(pem_state, agent)
            x_i, a_i = actors.agent_input(x_all, agent), jnp.take(actions, agent, axis=ax)
            lp_i = jnp.take(old_logp, agent, axis=ax)
            im, am = in_mask[agent], a_mask[agent]
            if avail is not None:
                am = jnp.logical_and(am, jnp.take(avail, agent, axis=ax))
            flat0, unravel = ravel_pytree(p_i)
            dist = lambda flat: policy.apply(unravel(flat), x_i, im)
            out0, std0 = jax.lax.stop_gradient(dist(flat0))

            def entropy(flat):
                return jnp.mean(policy.entropy(*dist(flat), am))

            def objective(flat):
                out, std = dist(flat)
                ratio = jnp.exp(policy.log_prob(a_i, out, std, am) - lp_i)
                h = measured_entropy(jnp.mean(policy.entropy(out, std, am)), self.entropy_scale)
                term, _ = P.entropy_term(s_i, h, mode=self.pem_mode,
                                         beta=self.pem_beta, c_entropy=self.entropy_coef, roles=self.pem_roles,
                                         coef=self.pem_coef)
                return jnp.mean(factor * ratio * adv) + term

            def output_kl(outputs):
                return jnp.mean(policy.kl(out0, std0, *outputs, am))

            mean_kl = lambda flat: output_kl(dist(flat))
            flat, met = trust_region_step(objective, mean_kl, flat0, kl_threshold=self.kl_threshold,
                                          damping=self.cg_damping, cg_iters=self.cg_iters,
                                          cg_residual_tol=self.cg_residual_tol, ls_step=self.ls_step,
                                          backtrack_coeff=self.backtrack_coeff, accept_ratio=self.accept_ratio,
                                          fvp=gauss_newton_fvp(dist, output_kl, flat0, self.cg_damping))
            h0 = entropy(flat0)
            term0, s_i = P.entropy_term(s_i, measured_entropy(h0, self.entropy_scale), mode=self.pem_mode,
                                        beta=self.pem_beta, c_entropy=self.entropy_coef, roles=self.pem_roles,
                                        coef=self.pem_coef)
            p_i = unravel(flat)
            out, std = policy.apply(p_i, x_i, im)
            factor = jax.lax.stop_gradient(factor * jnp.exp(policy.log_prob(a_i, out, std, am) - lp_i))
            put = lambda tree, leaf: jax.tree_util.tree_map(lambda v, u: v.at[agent].set(u), tree, leaf)
            met = {**met, "entropy": h0, "pem_term": term0}
            return (put(params, p_i), put(pem_state, s_i), factor), (agent, met)

        (params, pem_state, _), (agents, met) = jax.lax.scan(agent_body, (params, pem_state, jnp.ones_like(adv)),
                                                            order)
        inv = jnp.argsort(agents)
        met = jax.tree_util.tree_map(lambda v: v[inv], met)
        out = {k: jnp.mean(v) for k, v in met.items()}
        out["entropy_per_agent"] = met["entropy"]
        return params, opt_state, pem_state, out
