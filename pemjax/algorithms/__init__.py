"""HAPPO / HAA2C (sequential, per-agent parameters) and MAPPO (shared actor), PEM on any of them."""
from pemjax.algorithms.actor import ActorUpdate
from pemjax.algorithms.critic import CriticUpdate
from pemjax.algorithms.losses import critic_loss, haa2c_actor_objective, happo_actor_objective

__all__ = ["ActorUpdate", "CriticUpdate", "critic_loss", "haa2c_actor_objective", "happo_actor_objective"]
