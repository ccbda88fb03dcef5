"""One trial's bookkeeping and the paper's metrics (Yang et al. 2020, Table I).

A trial starts at the first detection of a hand holding the block (an empty hand is no
handover) and ends when the block is dropped at the drop pose (``success``), when it has lasted
``trial_timeout_s`` (``timeout``), when no holding hand has been seen for ``hand_gone_s`` while
the robot holds nothing (``aborted``: the person left), when the block leaves the gripper before
the drop (``object_drop``), or on a stop / estop control (``aborted``). A trial whose tasker dies
gets its record from the next tasker, out of the journal (``interrupted``: services/tasker/journal.py).

Metrics, as the paper defines them, on the executive's clock:

- planning success rate: follow-plan executions that reached the standoff / those started;
- grasp success rate: grasps that closed on the block / grasp attempts;
- action execution time: from the start of the follow-plan execution that led to the successful
  grasp to the end of the drop (one planned trajectory + grasp + place);
- total execution time: from the first follow-plan execution to the end (every planned path,
  replanning included);
- trial duration: first hand detection to the end.

Also: gripper contacts with the hand (rising edges of contact, from the truth when the world
provides it: see ``core.contact``), replans (grasp plan requests after the first), back-offs
(entries into Avoid human). Times are None when the trial never got that far.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from handover.shared.messages import TrialRecord


def rate(k: int, n: int) -> float | None:
    """``k`` of ``n`` as a fraction, or None when nothing was tried (the paper's rates)."""
    return k / n if n else None


@dataclass
class Trial:
    trial_id: str
    method: str
    started: float
    plans_followed: int = 0
    plans_reached: int = 0
    grasp_attempts: int = 0
    grasp_successes: int = 0
    hand_contacts: int = 0
    plan_requests: int = 0
    backoffs: int = 0
    ticks: int = 0
    contacts_measured: bool = False
    first_follow: float | None = None
    last_follow: float | None = None
    """Start of the latest follow-plan execution."""
    success_follow: float | None = None
    """Start of the follow-plan execution that led to the successful grasp."""
    in_contact: bool = False
    events: list[tuple[float, str]] = field(default_factory=list)

    def note(self, now: float, what: str) -> None:
        self.events.append((now, what))

    def follow_started(self, now: float) -> None:
        self.plans_followed += 1
        self.last_follow = now
        if self.first_follow is None:
            self.first_follow = now
        self.note(now, "follow plan started")

    def follow_reached(self, now: float) -> None:
        self.plans_reached += 1
        self.note(now, "standoff reached")

    def grasp_started(self, now: float) -> None:
        self.grasp_attempts += 1
        self.note(now, "grasp started")

    def grasp_held(self, now: float) -> None:
        self.grasp_successes += 1
        self.success_follow = self.last_follow
        self.note(now, "block held")

    def contact(self, now: float, touching: bool) -> None:
        self.contacts_measured = True
        if touching and not self.in_contact:
            self.hand_contacts += 1
            self.note(now, "gripper touched the hand")
        self.in_contact = touching

    def record(self, now: float, outcome: str, stamp_ns: int, cell: str, method: str, scenario: str = "",
               object_position=None) -> TrialRecord:
        """The TrialRecord of this trial ending now with ``outcome``."""
        done = outcome == "success"
        return TrialRecord(
            stamp_ns=stamp_ns, cell=cell, trial_id=self.trial_id, method=method, scenario=scenario, outcome=outcome,
            planning_success_rate=rate(self.plans_reached, self.plans_followed),
            grasp_success_rate=rate(self.grasp_successes, self.grasp_attempts),
            action_execution_s=(now - self.success_follow) if done and self.success_follow is not None else None,
            total_execution_s=(now - self.first_follow) if self.first_follow is not None else None,
            trial_duration_s=now - self.started,
            plans_followed=self.plans_followed, plans_reached=self.plans_reached,
            grasp_attempts=self.grasp_attempts, grasp_successes=self.grasp_successes,
            hand_contacts=self.hand_contacts, replans=max(0, self.plan_requests - 1), backoffs=self.backoffs,
            contacts_measured=self.contacts_measured,
            object_position=None if object_position is None else tuple(float(v) for v in object_position),
            ticks=self.ticks,
        )
