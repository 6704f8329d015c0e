"""Surrogate objectives (to be *maximised*) and the critic loss, as HARL defines them."""
from __future__ import annotations

import jax.numpy as jnp


def happo_actor_objective(logp, old_logp, adv, factor, clip):
    """HAPPO: ``E[min(r·Â·M, clip(r, 1±ε)·Â·M)]`` with ``r`` the agent's own ratio and ``M`` the
    (stop-gradient) product of the previously updated agents' ratios. MAPPO is ``M = 1``."""
    r = jnp.exp(logp - old_logp)
    return jnp.mean(factor * jnp.minimum(r * adv, jnp.clip(r, 1.0 - clip, 1.0 + clip) * adv))


def haa2c_actor_objective(logp, old_logp, adv, factor, clip=None):
    """HAA2C: ``E[M·r·Â]`` without clipping (``clip`` is accepted and ignored)."""
    del clip
    return jnp.mean(factor * jnp.exp(logp - old_logp) * adv)


def huber(x, delta):
    """Huber loss of the error ``x``. Not ``optax.huber_loss``: the same function, but its gradient
    is computed differently in the linear regime (|x| > delta) and differs in the last bits there,
    which would change training results."""
    a = jnp.abs(x)
    return jnp.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def critic_loss(values, old_values, targets, *, clip, value_clip=True, use_huber=True, huber_delta=10.0):
    """HARL's value loss on normalised targets: clipped (max of clipped/unclipped) Huber or MSE."""
    err = targets - values
    loss = huber(err, huber_delta) if use_huber else 0.5 * err * err
    if value_clip:
        clipped = old_values + jnp.clip(values - old_values, -clip, clip)
        err_c = targets - clipped
        loss_c = huber(err_c, huber_delta) if use_huber else 0.5 * err_c * err_c
        loss = jnp.maximum(loss, loss_c)
    return jnp.mean(loss)


#: the registry's on-policy ``AlgoSpec.learner`` -> its actor objective (HAPPO's and MAPPO's is the clip)
OBJECTIVES = {"clip": happo_actor_objective, "unclipped": haa2c_actor_objective}
