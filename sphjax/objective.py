"""What a fit asks of an objective: one evaluation at parameter values, returned whole.

The fit loop (:mod:`sphjax.fit`) steps the parameters by the objectives of
:mod:`sphjax.grad` (the exact gradient of one run) and :mod:`sphjax.ensemble` (estimates
over perturbed starts) through one protocol, :class:`FitObjective`: ``evaluate(values)``
returns an :class:`Evaluation` holding the loss, the gradient, the runs' records and what the
evaluation cost (list overflows re-run, rebuilds), so that nothing is read back from the
objective afterwards.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import numpy as np

__all__ = ["Evaluation", "FitObjective"]


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One evaluation of an objective at parameter values.

    ``value``: the loss; ``grad``: name → its derivative (an estimate for an ensemble; None
    for a forward evaluation); ``records``: the runs' records (numpy), with a leading axis
    over the runs (one for the exact objective; an ensemble's runs in its order, the first
    member first); ``at_values``: whether the runs are at the values themselves (False for
    the perturbation estimator's runs at θ·e^(±σξ)). What it cost: ``reruns``, the list
    enlargements after an overflow (each re-ran a run or a chunk of one); ``rerun_steps``,
    the steps advanced again (None: not counted); ``rebuilds``, the neighbour-list rebuilds
    of the runs (None: not counted). ``lists``: the sizes of one run's list as the objective
    holds it after the evaluation (:func:`sphjax.neighbours.list_sizes`; None: the objective
    allocates its own), which a resumed fit starts from. An ensemble's ``losses`` [runs]
    (the runs' own), ``rows`` [runs, d] (their parameters) and ``grads`` [M, d] (the
    members' estimates), and ``spread``: what a history entry says of the estimate's noise.
    ``dropped``: {member: the blow-up's message} of an ensemble's members (pairs) left out
    because a run of theirs blew up; ``records``, ``losses``, ``rows`` and ``grads`` then
    hold the members left alone, and ``value`` and ``grad`` are theirs.
    """

    value: float
    records: dict
    grad: dict | None = None
    at_values: bool = True
    reruns: int = 0
    rerun_steps: int | None = None
    rebuilds: int | None = None
    lists: dict | None = None
    losses: np.ndarray | None = None
    rows: np.ndarray | None = None
    grads: np.ndarray | None = None
    spread: dict = dataclasses.field(default_factory=dict)
    dropped: dict = dataclasses.field(default_factory=dict)

    def notes(self) -> dict:
        """What a fit's history entry adds: ``reruns`` (and ``rerun_steps`` where counted)
        when a list overflowed, ``rebuilds`` where counted, the ``spread``, and where members
        were left out after a blow-up, ``dropped`` (how many), ``dropped_members`` (which)
        and ``blowups`` (the blow-ups' messages)."""
        out = {}
        if self.reruns:
            out["reruns"] = self.reruns
            if self.rerun_steps is not None:
                out["rerun_steps"] = self.rerun_steps
        if self.rebuilds is not None:
            out["rebuilds"] = self.rebuilds
        out.update(self.spread)
        if self.dropped:
            out["dropped"] = len(self.dropped)
            out["dropped_members"] = sorted(self.dropped)
            out["blowups"] = [self.dropped[i] for i in sorted(self.dropped)]
        return out


class FitObjective(Protocol):
    """A loss of runs as a function of the scalar parameters ``names``, run at the fixed
    step ``dt`` [s]: :class:`sphjax.grad.Objective`, :class:`sphjax.ensemble.
    EnsembleObjective`."""

    names: Sequence[str]
    dt: float

    def evaluate(self, values=None, gradient: bool = True) -> Evaluation:
        """The loss at ``values`` (a dict name → value, or a sequence in the order of
        ``names``) and, with ``gradient``, its gradient."""
        ...

    def check_stable(self, values=None) -> float:
        """The largest ratio Δt / stable step of the runs at ``values`` (≤ 1: stable)."""
        ...
