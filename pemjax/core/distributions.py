"""Masked action distributions.

Heterogeneous agents share padded arrays: a Gaussian's log-prob and entropy are summed over the
agent's valid action dimensions only, a categorical's are over its valid actions only. With an
all-True mask these are the ordinary distributions.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)
# Logit given to invalid actions: large enough to carry zero probability in float32, finite so
# that gradients and entropies stay NaN-free.
_MASKED_LOGIT = -1e9


def gaussian_sample(key, mean, std, mask):
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.where(mask, mean + std * eps, 0.0)


def gaussian_log_prob(x, mean, std, mask):
    z = (x - mean) / std
    lp = -0.5 * z * z - jnp.log(std) - 0.5 * _LOG_2PI
    return jnp.sum(jnp.where(mask, lp, 0.0), axis=-1)


def gaussian_entropy(std, mask):
    ent = 0.5 + 0.5 * _LOG_2PI + jnp.log(std)
    return jnp.sum(jnp.where(mask, ent, 0.0), axis=-1)


def masked_logits(logits, mask):
    return jnp.where(mask, logits, _MASKED_LOGIT)


def categorical_sample(key, logits, mask):
    return jax.random.categorical(key, masked_logits(logits, mask), axis=-1)


def categorical_log_prob(action, logits, mask):
    logp = jax.nn.log_softmax(masked_logits(logits, mask), axis=-1)
    return jnp.take_along_axis(logp, action[..., None].astype(jnp.int32), axis=-1)[..., 0]


def categorical_entropy(logits, mask):
    logp = jax.nn.log_softmax(masked_logits(logits, mask), axis=-1)
    p = jnp.exp(logp)
    return -jnp.sum(jnp.where(mask, p * logp, 0.0), axis=-1)


def categorical_mode(logits, mask):
    return jnp.argmax(masked_logits(logits, mask), axis=-1)


def gaussian_kl(mean0, std0, mean1, std1, mask):
    """``KL(N(mean0, std0) || N(mean1, std1))`` summed over the valid action dimensions."""
    var_ratio = jnp.square(std0 / std1)
    t = jnp.square((mean0 - mean1) / std1)
    kl = 0.5 * (var_ratio + t - 1.0 - jnp.log(var_ratio))
    return jnp.sum(jnp.where(mask, kl, 0.0), axis=-1)


def categorical_kl(logits0, logits1, mask):
    """``KL(p0 || p1)`` of two categoricals over the valid actions."""
    logp0 = jax.nn.log_softmax(masked_logits(logits0, mask), axis=-1)
    logp1 = jax.nn.log_softmax(masked_logits(logits1, mask), axis=-1)
    return jnp.sum(jnp.where(mask, jnp.exp(logp0) * (logp0 - logp1), 0.0), axis=-1)
