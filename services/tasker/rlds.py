"""A small Robust Logical-Dynamical Systems framework (Paxton et al. 2019, as Yang et al. 2020
use it): operators over a logical state, chosen by priority every tick.

An :class:`Operator` is ``{L_P preconditions, L_R run conditions, L_E effects, policy}``.
:class:`Executor.choose` runs the rule of the paper: every tick, the highest-priority operator
whose preconditions hold runs, *whatever ran before*. The one exception is a blocking operator
(the paper's Grasp object, "our only blocking, open-loop action"): once started it keeps running
until its policy says it is done, or until one of its run conditions fails (then it is
interrupted and the rule applies again).

Conditions are small boolean expressions over named predicates (``P("stable") & ~P("has_obj")``)
rather than lambdas, so an operator prints as the paper's table and a test can assert on it.
Effects are the memory predicates an operator makes true or false when its policy reports
done; predicates computed from observations are not written, only recomputed.

Nothing here knows about handovers: the operators live in ``operators.py``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class Cond(ABC):
    """A boolean expression over named predicates."""

    @abstractmethod
    def __call__(self, state: Mapping[str, bool]) -> bool:
        """The expression's value in ``state``."""

    @abstractmethod
    def names(self) -> set[str]:
        """The predicates it reads."""

    def __and__(self, other: Cond) -> Cond:
        return And((self, other))

    def __invert__(self) -> Cond:
        return Not(self)


@dataclass(frozen=True)
class P(Cond):
    """One predicate by name; an unknown name is a KeyError (a typo must not read as False)."""

    name: str

    def __call__(self, state):
        return bool(state[self.name])

    def names(self):
        return {self.name}

    def __str__(self):
        return self.name


@dataclass(frozen=True)
class And(Cond):
    terms: tuple[Cond, ...]

    def __call__(self, state):
        return all(t(state) for t in self.terms)

    def names(self):
        return set().union(*(t.names() for t in self.terms))

    def __and__(self, other):
        return And(self.terms + (other,))

    def __str__(self):
        return " and ".join(f"({t})" if isinstance(t, And) else str(t) for t in self.terms)


@dataclass(frozen=True)
class Not(Cond):
    term: Cond

    def __call__(self, state):
        return not self.term(state)

    def names(self):
        return self.term.names()

    def __str__(self):
        return f"not ({self.term})" if isinstance(self.term, And) else f"not {self.term}"


@dataclass(frozen=True)
class Always(Cond):
    def __call__(self, state):
        return True

    def names(self):
        return set()

    def __str__(self):
        return "true"


class Status(Enum):
    """What a policy says after a tick."""

    RUNNING = "running"
    DONE = "done"
    """The operator reached its effects: they are applied to memory."""
    FAILED = "failed"
    """It could not: no effects (the operator may be chosen again next tick)."""


Policy = Callable[[Any], Status]
"""A policy gets the executive's tick context and returns its Status."""


@dataclass(frozen=True)
class Operator:
    name: str
    preconditions: Cond
    """L_P: the operator may start (and, if not blocking, continue) only while these hold."""
    policy: Policy
    run_conditions: Cond = field(default_factory=Always)
    """L_R: must hold while it runs; a blocking operator is interrupted when they fail."""
    effects: Mapping[str, bool] = field(default_factory=dict)
    """L_E: memory predicates set when the policy reports DONE."""
    blocking: bool = False
    on_enter: Callable[[Any], None] | None = None
    """Called on the tick the operator starts running (counting, resetting its stage)."""

    def __str__(self):
        return f"{self.name}: L_P = {self.preconditions}"


@dataclass
class Choice:
    """The outcome of one tick's selection."""

    operator: Operator | None
    entered: bool
    """True when this operator did not run on the previous tick."""
    interrupted: str | None = None
    """The blocking operator whose run conditions failed this tick, if any."""


class Executor:
    """Chooses and runs operators in priority order (first = highest)."""

    def __init__(self, operators: list[Operator], predicates: set[str], memory: set[str]):
        names = [op.name for op in operators]
        if len(set(names)) != len(names):
            raise ValueError(f"operator names repeat: {names}")
        for op in operators:
            unknown = (op.preconditions.names() | op.run_conditions.names() | set(op.effects)) - predicates
            if unknown:
                raise ValueError(f"operator {op.name!r} uses unknown predicates {sorted(unknown)}")
            if set(op.effects) - memory:
                raise ValueError(f"operator {op.name!r} has effects on computed predicates {sorted(set(op.effects) - memory)}")
        self.operators = operators
        self.current: Operator | None = None
        self._busy = False  # a blocking operator is mid-way
        self._ended = False  # the current operator's last run reported DONE

    def choose(self, state: Mapping[str, bool]) -> Choice:
        """The operator to run this tick (None: no precondition holds)."""
        interrupted = None
        cur = self.current
        if cur is not None and cur.blocking and self._busy:
            if cur.run_conditions(state):
                return Choice(cur, False)
            interrupted = cur.name
            self._busy = False
        for op in self.operators:
            if op.preconditions(state):
                return Choice(op, op is not cur or self._ended or interrupted is not None, interrupted)
        return Choice(None, cur is not None, interrupted)

    def run(self, choice: Choice, ctx: Any, memory: dict[str, bool]) -> Status | None:
        """Run the chosen operator's policy; apply its effects to ``memory`` when it is done."""
        op = choice.operator
        self.current = op
        if op is None:
            self._busy = self._ended = False
            return None
        if choice.entered and op.on_enter is not None:
            op.on_enter(ctx)
        status = op.policy(ctx)
        self._busy = op.blocking and status is Status.RUNNING
        self._ended = status is Status.DONE
        if status is Status.DONE:
            memory.update(op.effects)
        return status

    def reset(self) -> None:
        self.current = None
        self._busy = False
        self._ended = False
