"""The effect base class, the runtime-term protocols and the helpers every effect module shares.

An effect is a frozen, validated configuration dataclass (:class:`_Effect`, one-to-one with a
``[effects.NAME]`` table of a scene file) whose :meth:`~_Effect.build` returns a runtime *term*
for a :class:`~warp_organs.deform.simulation.Simulation` (or None). What a term can do is
said by the protocols below, which the simulation checks with ``isinstance`` (they are
``runtime_checkable``: an object follows one when it has its members, whatever its class):

- :class:`ForceTerm`: adds forces gather-style (the engine's protocol
  ``apply(solver, state, forces, grid)``, with optional ``range_factor``, ``energy`` and
  ``stable_dt_bound``);
- :class:`PostStepTerm`: acts after the integration of each substep (``post_step(sim, dt)``:
  obstacle collision, prescribed motion, fracture, plastic creep);
- :class:`SolverOptionsTerm`: sets options of the engine's integrator (``solver_options()``:
  gravity, global damping, the wall);
- :class:`StableDtTerm`: bounds the stable time step (``stable_dt_bound(state, safety)``);
- :class:`SimulationBound`: has a ``sim`` attribute, which the simulation sets to itself;
- :class:`PermutableTerm` (the engine's protocol): follows a new slot order of the particles
  (``permute(perm, inverse)``); the simulation sorts its particles by cell only when every term
  of it has this member.

Units: mm, s, g.
"""

from __future__ import annotations

import abc
from typing import ClassVar, Protocol, runtime_checkable

import warp as wp

from ..._validate import finite_number, finite_vector
from ...engine.terms import PermutableTerm
from ...errors import WarpOrgansError
from ...kernels.particle import relabel_kernel

__all__ = ["ForceTerm", "PermutableTerm", "PostStepTerm", "SimulationBound", "SolverOptionsTerm", "StableDtTerm",
           "Term"]


# ============================================================================ term protocols
class Term(Protocol):
    """Any runtime term: named after the effect that built it (the simulation's ``terms`` key)."""

    name: str
    """Effect name, e.g. ``"springs"``."""


@runtime_checkable
class ForceTerm(Protocol):
    """A term that adds forces (gather-style: each thread writes only its own particle).

    Optional members the engine and the simulation read when present: ``range_factor`` (pair
    range in units of ``Ri + Rj``; > 0 asks for a neighbour grid), ``half_list_ok``,
    ``energy(solver, state, grid)`` and ``stable_dt_bound(state, safety)``.
    """

    def apply(self, solver, state, forces, grid) -> None:
        """Add this term's forces [g mm s^-2] of ``state`` to ``forces``."""


@runtime_checkable
class PostStepTerm(Protocol):
    """A term that acts after the integration of every substep."""

    def post_step(self, sim, dt: float) -> None:
        """Act on ``sim.state`` after a substep of ``dt`` [s]."""


@runtime_checkable
class SolverOptionsTerm(Protocol):
    """A term carried by the engine's integrator: options of the :class:`~warp_organs.engine.Solver`."""

    def solver_options(self) -> dict:
        """Keyword options for the solver (``gravity``, ``damping``, ``contact``)."""


@runtime_checkable
class StableDtTerm(Protocol):
    """A term that bounds the stable time step."""

    def stable_dt_bound(self, state, safety: float) -> float:
        """Largest stable dt [s] for ``state`` with the safety factor ``safety``."""


@runtime_checkable
class SimulationBound(Protocol):
    """A term that refers back to its simulation (set by the simulation after :meth:`_Effect.build`)."""

    sim: object
    """The :class:`~warp_organs.deform.simulation.Simulation` (None until set)."""


# ============================================================================ shared helpers
def _launch(sim, kernel, dim, inputs, outputs=()):
    """Launch through the simulation (it counts launches per kernel)."""
    sim.launch(kernel, dim, inputs, outputs)


def _relabel(arr, inverse) -> None:
    """Particle indices held in ``arr`` (int32 device array; negative entries stay) follow a
    permutation of the particles: ``arr[k] = inverse[arr[k]]``, in place."""
    if arr is not None and arr.shape[0]:
        wp.launch(relabel_kernel, dim=arr.shape[0], inputs=[arr, inverse], device=arr.device)


def _num(name, val, lo=None, strict=False, allow_none=False):
    """An effect parameter: a finite number, ``>= lo`` (``> lo`` when ``strict``); None when allowed
    (:func:`warp_organs._validate.finite_number`, :class:`WarpOrgansError`)."""
    finite_number(val, name, lo=lo, lo_open=strict, allow_none=allow_none)


def _vec3(name, val) -> tuple[float, float, float]:
    """An effect vector [x, y, z] as 3 finite floats (:func:`warp_organs._validate.finite_vector`)."""
    return finite_vector(val, name, 3)


# ============================================================================ effect configs
class _Effect(abc.ABC):
    """An effect a scene can list: ``build(sim)`` returns the force/constraint terms it adds."""

    name: ClassVar[str] = ""

    @abc.abstractmethod
    def build(self, sim):
        """Create this effect's terms (and only its kernels) for a :class:`Simulation`."""


def _object_indices(sim, names, predicate=None) -> list[int]:
    """Object numbers for ``names`` (None = all objects passing ``predicate``)."""
    if names is None:
        return [k for k, o in enumerate(sim.objects) if predicate is None or predicate(o)]
    out = []
    known = [o.name for o in sim.objects]
    for nm in names:
        if nm not in known:
            raise WarpOrgansError(f"effect names object {nm!r}, but the objects are {known}")
        out.append(known.index(nm))
    return out


def _names(v):
    if v is None:
        return None
    if isinstance(v, str):
        return (v,)
    return tuple(v)
