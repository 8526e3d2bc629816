"""The solver protocol: every process advances one shared :class:`~decaysim.core.body.BodyState`.

Modelled on Newton's ``SolverBase`` (a model, a state, a control) and Mitsuba's ``traverse``
(named parameters): a solver is built once from the static body and its parameters, declares
the state fields it reads and writes, and is then driven by the timeline:

* ``reads`` / ``writes``: class-level tuples of :class:`BodyState` field names (``time`` is a
  field too). A solver touches nothing else; the contract test checks it with a recording state.
* ``initialise(state)``: fill the fields in ``writes`` that are still missing (``None``);
  fields an earlier phase set are left as they are, so a second livor phase keeps the blood.
* ``set_conditions(conditions)``: the external control (:class:`~decaysim.core.conditions.
  Conditions`: orientation, gravity, pressures, masks), called by the timeline before each step.
* ``step(state, dt) -> None``: advance the fields by ``dt`` [s]. Solvers never advance
  ``state.time`` (the timeline does), never render and never write files.

Per-step statistics go to :attr:`Solver.last_stats` (a dict, empty when the solver keeps none);
derived output fields (saturations, fixed shares) come from :meth:`Solver.diagnostics`.
"""

from __future__ import annotations

import abc
from dataclasses import fields
from typing import ClassVar

from decaysim.core.body import BodyState
from decaysim.core.conditions import Conditions

STATE_FIELDS = frozenset(f.name for f in fields(BodyState))
"""Names a solver may list in ``reads`` and ``writes``."""


class Solver(abc.ABC):
    """Base class of every process solver (see the module docstring for the contract).

    Subclasses set ``reads`` and ``writes`` and implement :meth:`initialise` and :meth:`step`;
    the constructor signature is ``Solver(body, *, params=...)``.
    """

    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()
    dt_range: ClassVar[tuple | None] = None
    """The steps ``dt`` [s] :meth:`step` accepts, as :func:`~decaysim.core.config.check_range`
    arguments ``(low, high, unit, low_inclusive)``; None: any. Scenarios check it on load."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for kind in ("reads", "writes"):
            names = getattr(cls, kind)
            if not isinstance(names, tuple):
                raise TypeError(f"{cls.__name__}.{kind} must be a tuple of BodyState field names")
            unknown = sorted(set(names) - STATE_FIELDS)
            if unknown:
                raise TypeError(f"{cls.__name__}.{kind} names unknown BodyState fields {unknown}")

    @property
    def conditions(self) -> Conditions:
        """The conditions of the last :meth:`set_conditions` (default: lying still, gravity -z)."""
        current = self.__dict__.get("_conditions")
        if current is None:
            current = self.__dict__["_conditions"] = Conditions()
        return current

    def set_conditions(self, conditions: Conditions) -> None:
        """Adopt the external conditions for the next steps."""
        if not isinstance(conditions, Conditions):
            raise TypeError(f"expected Conditions, got {type(conditions).__name__}")
        self.__dict__["_conditions"] = conditions

    @abc.abstractmethod
    def initialise(self, state: BodyState) -> None:
        """Fill the missing fields of ``writes`` (leave fields that are set untouched)."""

    @abc.abstractmethod
    def step(self, state: BodyState, dt: float) -> None:
        """Advance ``state`` by ``dt`` [s]; never changes ``state.time``."""

    @property
    def last_stats(self) -> dict:
        """Statistics of the last :meth:`step` (iterations, fluxes ...); empty by default."""
        return self.__dict__.get("_last_stats", {})

    def diagnostics(self, state: BodyState) -> dict:
        """Derived node fields for outputs, name -> shape (n,) [1]; none by default."""
        return {}

    def require(self, state: BodyState, *names: str) -> None:
        """ValueError naming the first of ``names`` that ``state`` does not hold yet."""
        for name in names:
            if getattr(state, name) is None:
                raise ValueError(
                    f"{type(self).__name__}: the state has no {name}; initialise "
                    "the solver that writes it first"
                )
