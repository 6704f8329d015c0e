"""Policy Entropy Manipulation (PEM): the entropy channel of the actor objective.

This module implements the contract stated in docs/PEM.md, "The contract" (paper Sections
4.1-4.3 and Algorithm 1; Xie et al. 2021 for positive-negative momentum). Three modes (config ``pem.mode``):

- ``off``      plain bonus ``c_entropy * H_t`` (paper Eq. 1)             -> :func:`entropy_term`
- ``scalar``   Eq. 11-15: a scalar filter of entropy increments          -> :func:`pem_update`
- ``gradient`` positive-negative momentum on the entropy *gradient*      -> :func:`pem_gradient`

Everything is pure and traceable. Stored values are ``stop_gradient`` constants, so in the scalar
mode the gradient of the term w.r.t. ``H_t`` is a per-step constant (see docs/PEM.md for why that
matters). Static hyper-parameters (``beta``, ``roles``, ``mode``) are checked when the function is
traced and raise ``ValueError``; a traced ``beta`` cannot be checked then, so an invalid one
poisons the state instead, exactly like a non-finite entropy (see :func:`pem_finite`).
"""
from __future__ import annotations

import math
from typing import Any, Optional, Tuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

PEM_MODES = ("off", "scalar", "gradient")
PEM_ROLES = ("paper", "pnm")

Array = jax.Array
sg = jax.lax.stop_gradient


def _pnm_norm(b):
    """``N(b) = sqrt((1+b)^2 + b^2)``: PNM's normaliser that keeps the combined noise scale fixed."""
    return jnp.sqrt((1.0 + b) ** 2 + b**2)


def _concrete_float(x: Any) -> Optional[float]:
    """``float(x)`` when ``x`` is known at trace time, ``None`` when it is a tracer."""
    try:
        return float(x)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def _check_beta(beta: Any, name: str = "beta") -> None:
    b = _concrete_float(beta)
    if b is not None and not (0.0 <= b < 1.0):
        raise ValueError(f"pem: {name}={b!r} is outside [0, 1); choose a momentum in [0, 1), e.g. 0.9")


def _check_finite_number(x: Any, name: str) -> None:
    v = _concrete_float(x)
    if v is not None and not math.isfinite(v):
        raise ValueError(f"pem: {name}={v!r} is not finite; pass a finite number")


def _check_roles(roles: Any) -> None:
    if roles not in PEM_ROLES:
        raise ValueError(f"pem: unknown roles={roles!r}; use one of {PEM_ROLES}")


# --------------------------------------------------------------------------------------------
# scalar mode (and the state the off mode shares)
# --------------------------------------------------------------------------------------------
@flax.struct.dataclass
class PEMState:
    """One agent's (or, with a leading axis, a batch of agents') scalar-mode PEM state.

    ``t`` counts the agent's actor gradient steps; ``h_prev`` is the previous step's minibatch
    entropy; ``m_odd`` / ``m_even`` are the parity buffers. All are constants (stop-gradient).
    """

    t: Array  # int32
    h_prev: Array
    m_odd: Array
    m_even: Array


def pem_init(shape: Tuple[int, ...] = (), dtype: Any = jnp.float32) -> PEMState:
    """Fresh state (all zeros); ``shape=(num_agents,)`` gives one state per agent."""
    shape = tuple(shape)
    zeros = jnp.zeros(shape, dtype)
    return PEMState(t=jnp.zeros(shape, jnp.int32), h_prev=zeros, m_odd=zeros, m_even=zeros)


def pem_finite(state: PEMState) -> Array:
    """False for every agent whose state has seen a non-finite entropy (or a traced invalid beta).

    Such a state stays NaN for good and every later term it produces is NaN, so a jitted loop can
    check ``pem_finite`` (or ``isfinite(term)``) once per iteration instead of per step.
    """
    return jnp.isfinite(state.h_prev) & jnp.isfinite(state.m_odd) & jnp.isfinite(state.m_even)


def _entropy_as_state(state: PEMState, entropy: Any) -> Array:
    entropy = jnp.asarray(entropy)
    if entropy.shape != state.h_prev.shape:
        raise ValueError(
            f"pem: entropy has shape {entropy.shape} but the PEM state has shape {state.h_prev.shape}; "
            "pass the minibatch-mean entropy (one number per agent state)"
        )
    return entropy


def _finish(state: PEMState, entropy: Array, term: Array, h_prev, m_odd, m_even, ok) -> Tuple[Array, PEMState]:
    """Shared tail: poison on non-finite input (sticky), store constants, advance the clock."""
    ok = ok & jnp.isfinite(entropy) & pem_finite(state)
    nan = jnp.asarray(jnp.nan, state.h_prev.dtype)

    def store(x):
        return jnp.where(ok, sg(x).astype(state.h_prev.dtype), nan)

    # Adding a constant NaN (not `where` on the term) keeps d term / d H intact where ok is True.
    term = term + jnp.where(ok, 0.0, jnp.nan).astype(term.dtype)
    new = PEMState(t=state.t + 1, h_prev=store(h_prev), m_odd=store(m_odd), m_even=store(m_even))
    return term, new


def pem_update(
    state: PEMState,
    entropy: Any,
    beta: Any = 0.9,
    c_entropy: Any = 0.01,
    roles: str = "paper",
    coef: Any = 1.0,
) -> Tuple[Array, PEMState]:
    """One scalar-mode PEM step (docs/PEM.md, "scalar"): returns ``(term, new_state)``.

    ``entropy`` is ``H_t``, the differentiable minibatch-mean entropy, shaped like ``state.t``
    (``()`` for one agent). The actor objective to *maximise* is ``L_clip + term``.

    - ``t == 0``: ``term = c_entropy * H_0``; buffers stay 0; ``h_prev = H_0``.
    - ``t >= 1``: ``dH = H_t - h_prev``;
      ``roles="paper"``: both buffers decay by ``beta``, the one of ``t``'s parity adds
      ``(1-beta)*dH``, ``term = coef*((1+beta)*m_odd - beta*m_even)``;
      ``roles="pnm"``: only the buffer ``m_p`` of ``t``'s parity is updated,
      ``m_p = beta^2*m_p + (1-beta^2)*dH``, ``term = coef*((1+beta)*m_p - beta*m_other)/N(beta)``.

    Non-finite entropy: the term is NaN and the state is NaN from then on (see :func:`pem_finite`).
    """
    _check_beta(beta)
    _check_roles(roles)
    _check_finite_number(c_entropy, "c_entropy")
    _check_finite_number(coef, "coef")
    h = _entropy_as_state(state, entropy)
    # The history is a constant even if a caller differentiates w.r.t. the state by mistake.
    state = jax.tree_util.tree_map(sg, state)

    warm = state.t == 0
    odd = (state.t % 2) == 1
    dh = h - state.h_prev
    if roles == "paper":
        m_odd = beta * state.m_odd + jnp.where(odd, (1.0 - beta) * dh, 0.0)
        m_even = beta * state.m_even + jnp.where(odd, 0.0, (1.0 - beta) * dh)
        filtered = (1.0 + beta) * m_odd - beta * m_even
    else:
        b2 = beta * beta
        m_odd = jnp.where(odd, b2 * state.m_odd + (1.0 - b2) * dh, state.m_odd)
        m_even = jnp.where(odd, state.m_even, b2 * state.m_even + (1.0 - b2) * dh)
        m_p, m_other = jnp.where(odd, m_odd, m_even), jnp.where(odd, m_even, m_odd)
        filtered = ((1.0 + beta) * m_p - beta * m_other) / _pnm_norm(beta)

    term = jnp.where(warm, c_entropy * h, coef * filtered)
    # Warm start (Eq. 11: dH_0 = 0): the buffers are left as they are, i.e. 0.
    m_odd = jnp.where(warm, state.m_odd, m_odd)
    m_even = jnp.where(warm, state.m_even, m_even)
    beta_ok = (jnp.asarray(beta) >= 0) & (jnp.asarray(beta) < 1)
    return _finish(state, h, term, h, m_odd, m_even, beta_ok)


def entropy_term(
    state: PEMState,
    entropy: Any,
    mode: str = "scalar",
    beta: Any = 0.9,
    c_entropy: Any = 0.01,
    roles: str = "paper",
    coef: Any = 1.0,
) -> Tuple[Array, PEMState]:
    """The entropy part of the actor objective for ``mode`` in ``("off", "scalar")``.

    ``off``: ``term = c_entropy * H_t``; the state still advances ``t`` and records ``h_prev``
    (buffers stay 0) so step counts, logs and the non-finite flag behave the same in every mode
    and an ablation can compare states one to one. ``scalar``: :func:`pem_update`.
    ``gradient`` adds no scalar term (the entropy gradient goes through :func:`pem_gradient`), so
    asking for it here raises.
    """
    if mode == "scalar":
        return pem_update(state, entropy, beta=beta, c_entropy=c_entropy, roles=roles, coef=coef)
    if mode == "off":
        _check_finite_number(c_entropy, "c_entropy")
        h = _entropy_as_state(state, entropy)
        return _finish(state, h, c_entropy * h, h, state.m_odd, state.m_even, jnp.asarray(True))
    if mode == "gradient":
        raise ValueError(
            "pem: mode='gradient' adds no scalar entropy term; filter the entropy gradient with "
            "pem_gradient(...) and combine_pem_gradient(...) instead"
        )
    raise ValueError(f"pem: unknown mode={mode!r}; use one of {PEM_MODES}")


# --------------------------------------------------------------------------------------------
# gradient mode
# --------------------------------------------------------------------------------------------
@flax.struct.dataclass
class PEMGradientState:
    """Gradient-mode state: the clock and parameter-shaped parity buffers."""

    t: Array  # int32 scalar (vmap ``init`` over stacked agents for one clock per agent)
    m_odd: Any
    m_even: Any


def pem_gradient(
    beta: float = 0.9,
    beta0: Optional[float] = None,
    c_entropy: float = 0.01,
    coef: float = 1.0,
) -> optax.GradientTransformation:
    """Positive-negative momentum on the entropy-gradient channel (docs/PEM.md, "gradient").

    ``update(g_t, state)`` takes ``g_t = grad_theta H_t`` (any pytree) and returns
    ``coef * d_t`` where, with ``p`` the buffer of ``t``'s parity (updated at every ``t``,
    including ``t = 0``): ``m_p = beta^2*m_p + (1-beta^2)*g_t``,
    ``d_t = ((1+beta0)*m_p - beta0*m_other)/N(beta0)`` for ``t >= 1`` and ``d_0 = c_entropy*g_0``.
    ``beta0=None`` means ``beta0 = beta``.

    The map ``g -> d`` is linear, so feeding the entropy *loss* gradient ``grad(-H)`` yields
    ``-coef*d_t``: it composes with either sign convention. It is not meant to be chained in
    front of the total gradient; add its output to the clip-objective gradient first
    (:func:`combine_pem_gradient`), then run the usual ``clip_by_global_norm`` + ``adam`` chain.
    """
    _check_beta(beta)
    beta0 = beta if beta0 is None else beta0
    b0 = _concrete_float(beta0)
    if b0 is not None and not (math.isfinite(b0) and b0 >= 0.0):
        raise ValueError(f"pem: beta0={beta0!r} must be a finite number >= 0 (PNM's default is 1.0; None uses beta)")
    _check_finite_number(c_entropy, "c_entropy")
    _check_finite_number(coef, "coef")
    # concrete momenta are folded in as Python constants; traced ones (a sweep) stay arrays
    b = _concrete_float(beta)
    b2 = b**2 if b is not None else jnp.square(beta)
    if b0 is not None:
        norm = math.sqrt((1.0 + b0) ** 2 + b0**2)
    else:
        b0 = beta0
        norm = jnp.sqrt(jnp.square(1.0 + b0) + jnp.square(b0))

    def init_fn(params):
        zeros = lambda: jax.tree_util.tree_map(jnp.zeros_like, params)
        return PEMGradientState(t=jnp.zeros((), jnp.int32), m_odd=zeros(), m_even=zeros())

    def update_fn(updates, state, params=None):
        del params
        odd = (state.t % 2) == 1
        warm = state.t == 0
        gs, treedef = jax.tree_util.tree_flatten(updates)
        mos, mes = treedef.flatten_up_to(state.m_odd), treedef.flatten_up_to(state.m_even)
        ds, new_mo, new_me = [], [], []
        for g, mo, me in zip(gs, mos, mes):
            mo_new = jnp.where(odd, b2 * mo + (1.0 - b2) * g, mo)
            me_new = jnp.where(odd, me, b2 * me + (1.0 - b2) * g)
            m_p, m_other = jnp.where(odd, mo_new, me_new), jnp.where(odd, me_new, mo_new)
            d = jnp.where(warm, c_entropy * g, ((1.0 + b0) * m_p - b0 * m_other) / norm)
            ds.append((coef * d).astype(g.dtype))
            new_mo.append(sg(mo_new).astype(mo.dtype))
            new_me.append(sg(me_new).astype(me.dtype))
        unflat = lambda xs: jax.tree_util.tree_unflatten(treedef, xs)
        return unflat(ds), PEMGradientState(t=state.t + 1, m_odd=unflat(new_mo), m_even=unflat(new_me))

    return optax.GradientTransformation(init_fn, update_fn)


def combine_pem_gradient(
    clip_grad: Any,
    entropy_grad: Any,
    pem_state: PEMGradientState,
    tx: optax.GradientTransformation,
) -> Tuple[Any, PEMGradientState]:
    """``clip_grad + tx.update(entropy_grad)``: the actor direction before clipping and Adam.

    Use one sign convention for both: ascent (``grad L_clip``, ``grad H``) gives the ascent
    direction (negate it before an optax minimiser); descent (``grad(-L_clip)``, ``grad(-H)``)
    gives the loss gradient to feed the chain directly.
    """
    d, pem_state = tx.update(entropy_grad, pem_state)
    return jax.tree_util.tree_map(jnp.add, clip_grad, d), pem_state
