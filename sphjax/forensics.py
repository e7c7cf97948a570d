"""Blow-up forensics: the causes that make a state blown up (non-finite values, a particle
out of the domain, a density far from ρ0), the message that names the step, the member and
the particle, and the deterministic re-run of a chunk that finds its first bad step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .config import Params, Scene
from .scan import simulate_jit
from .state import State

__all__ = ["causes", "blown_up", "locate", "diagnose", "diagnose_members"]


def causes(scene: Scene, x, v, d, xp=np):
    """(cause, bad [..., n]) pairs in order of report: non-finite position or velocity, a
    particle outside the domain (by two supports), density outside 0.5-1.5 ρ0."""
    m = 2.0 * scene.support
    outside = (x[..., 1] < -m) | (x[..., 1] > scene.height + m)
    if not scene.periodic_x:
        outside |= (x[..., 0] < -m) | (x[..., 0] > scene.length + m)
    return (
        (
            "non-finite position or velocity",
            ~xp.all(xp.isfinite(x), axis=-1) | ~xp.all(xp.isfinite(v), axis=-1),
        ),
        ("particle left the domain", outside),
        ("density outside 0.5-1.5 ρ0", ~xp.isfinite(d) | (xp.abs(d) > 0.5)),
    )


def blown_up(scene: Scene, params: Params, s: State) -> dict:
    """Observable: has this member blown up (any cause of :func:`causes`)?"""
    bad = [jnp.any(b) for _, b in causes(scene, s.x, s.v, s.delta, xp=jnp)]
    return {"bad": jnp.any(jnp.stack(bad))}


def locate(scene, params, state, nb, dt, k, done, b, left=None) -> str | None:
    """Re-run a chunk that blew up from its start (deterministic) to find the first bad
    step, and describe the state there. ``left`` [B]: the steps each member of a batch had
    left to take (a member is judged on those only; None: all ``k``)."""
    run_ = functools.partial(simulate_jit, scene, params, dt=dt, batched=b is not None)
    _, _, rec, _ = run_(state, nb, n_steps=k, observe=blown_up, record_every=1)
    bad = np.asarray(rec["bad"]).reshape(-1, k)
    if left is not None:
        bad = bad & (np.arange(k)[None, :] < np.asarray(left)[:, None])
    bad = bad.any(axis=0)
    if not bad.any():
        return None
    j = int(np.argmax(bad)) + 1  # steps into the chunk
    s, *_ = run_(state, nb, n_steps=j, observe=None, record_every=j)
    return diagnose(scene, s, f"at step {done + j}", b)


def diagnose(scene: Scene, state: State, when: str, b) -> str | None:
    """A message when the state has blown up, else None (causes: :func:`causes`)."""
    x, v, d = (np.asarray(a) for a in (state.x, state.v, state.delta))
    for cause, bad in causes(scene, x, v, d):
        if np.any(bad):
            where = np.argwhere(bad)[0]
            member = f"member {where[0]}, " if b else ""
            t = float(np.asarray(state.t)[where[0]] if b else state.t)
            return (
                f"blow-up: {cause} {when} (t = {t:.6g} s): "
                f"{member}particle {where[-1]} at {x[tuple(where)]}"
            )
    return None


def diagnose_members(scene: Scene, state: State, when: str, among) -> dict[int, str]:
    """{member: message} of the members of a batch ``state`` [B, ...] that have blown up
    (:func:`causes`), looked at among ``among`` [B] (bool) only: each message as
    :func:`diagnose` words it, naming the member."""
    x, v, d = (np.asarray(a) for a in (state.x, state.v, state.delta))
    bad = np.zeros(x.shape[0], bool)
    for _, b in causes(scene, x, v, d):
        bad |= np.any(b, axis=-1)
    out = {}
    for i in np.flatnonzero(bad & np.asarray(among, bool)):
        one = jax.tree.map(lambda a, i=i: np.asarray(a)[i], state)
        out[int(i)] = diagnose(scene, one, when, None).replace("): ", f"): member {i}, ", 1)
    return out
