"""Centralized critic update: ``critic_epoch`` x ``critic_num_minibatch`` steps of HARL's value loss.

Targets are normalised with the running value normaliser, which (as in HARL) is updated with each
minibatch's returns just before that minibatch's loss."""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax

from pemjax.core import valuenorm as VN
from pemjax.algorithms.losses import critic_loss
from pemjax.algorithms.minibatch import shuffled_minibatches
from pemjax.core.networks import Critic


@dataclass(frozen=True)
class CriticUpdate:
    critic: Critic
    tx: optax.GradientTransformation
    epochs: int
    num_minibatch: int
    clip: float
    value_clip: bool
    use_huber: bool
    huber_delta: float
    value_norm: bool
    value_loss_coef: float

    @classmethod
    def from_config(cls, cfg, critic, tx):
        op = cfg.onpolicy
        return cls(critic=critic, tx=tx, epochs=op.critic_epoch, num_minibatch=op.critic_num_minibatch,
                   clip=op.clip, value_clip=op.value_clip, use_huber=op.use_huber, huber_delta=op.huber_delta,
                   value_norm=op.value_norm, value_loss_coef=op.value_loss_coef)

    def __call__(self, key, params, opt_state, vnorm, global_state, old_values, returns):
        """``global_state [B, G]``, ``old_values [B]`` (normalised scale), ``returns [B]`` (raw); for a
        recurrent critic ``global_state`` is a ``Seq`` of chunks and the others ``[B, C]``."""
        batch = {"gs": global_state, "v_old": old_values, "ret": returns}

        def epoch(carry, k):
            mbs = shuffled_minibatches(k, batch, self.num_minibatch)

            def minibatch(carry, mb):
                params, opt_state, vnorm = carry
                if self.value_norm:
                    vnorm = VN.valuenorm_update(vnorm, mb["ret"])
                target = VN.normalize(vnorm, mb["ret"], self.value_norm)

                def loss(p):
                    v = self.critic.values(p, mb["gs"])
                    return self.value_loss_coef * critic_loss(v, mb["v_old"], target, clip=self.clip,
                                                              value_clip=self.value_clip, use_huber=self.use_huber,
                                                              huber_delta=self.huber_delta)

                l, g = jax.value_and_grad(loss)(params)
                updates, opt_state = self.tx.update(g, opt_state, params)
                params = optax.apply_updates(params, updates)
                return (params, opt_state, vnorm), {"critic_loss": l, "critic_grad_norm": optax.tree_utils.tree_norm(g)}

            return jax.lax.scan(minibatch, carry, mbs)

        (params, opt_state, vnorm), met = jax.lax.scan(
            epoch, (params, opt_state, vnorm), jax.random.split(key, self.epochs))
        return params, opt_state, vnorm, jax.tree_util.tree_map(jnp.mean, met)
