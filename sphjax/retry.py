"""A run's failure, and the one policy for a neighbour list that overflows.

The lists are allocated on the host with a fixed capacity (:mod:`sphjax.neighbours`); a run
whose particles need more reports it as data (``overflowed``) and its result is wrong. The
policy is the same wherever a run is made (a chunk of :func:`sphjax.driver.run`, the run of a
gradient, :class:`sphjax.grad.Objective`, an ensemble's tangent runs,
:class:`sphjax.ensemble.EnsembleObjective`): run again from the same start with lists
enlarged to what the overflowed run needed, up to :data:`MAX_ENLARGEMENTS` times; lists that
still overflow then mean particles clustering, a blow-up, and raise :class:`ListOverflow`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

__all__ = ["MAX_ENLARGEMENTS", "SimulationError", "ListOverflow", "retry_overflow"]

MAX_ENLARGEMENTS = 8  # list enlargements (×1.5 each) of one run before giving up

T = TypeVar("T")


class SimulationError(RuntimeError):
    """A run that blew up. ``result`` holds what was recorded before."""

    def __init__(self, message, result=None):
        super().__init__(message)
        self.result = result


class ListOverflow(SimulationError):
    """A run whose neighbour lists still overflowed after :data:`MAX_ENLARGEMENTS`
    enlargements (particles clustering: a blow-up). ``result``: what ran before it, where
    the caller keeps one (else None)."""


def retry_overflow(
    attempt: Callable[[], T],
    overflowed: Callable[[T], bool],
    enlarge: Callable[[T], None],
    *,
    where: str,
    result: Callable[[], object] | None = None,
    then: str = "",
) -> tuple[T, int]:
    """``(out, enlargements)``: ``out = attempt()`` for which ``overflowed(out)`` is False,
    after ``enlarge(out)`` (given the overflowed output, whose lists know what the run
    needed) before each new attempt. After :data:`MAX_ENLARGEMENTS` enlargements an
    overflowed attempt raises :class:`ListOverflow` naming ``where`` the run overflowed,
    with ``result()`` and ``then`` (what the result holds) appended to its message."""
    for enlargements in range(MAX_ENLARGEMENTS + 1):
        out = attempt()
        if not overflowed(out):
            return out, enlargements
        if enlargements < MAX_ENLARGEMENTS:
            enlarge(out)
    raise ListOverflow(
        f"blow-up: neighbour overflow {where} not cured by {MAX_ENLARGEMENTS} enlargements of "
        f"the lists (particles clustering){then}",
        None if result is None else result(),
    )
