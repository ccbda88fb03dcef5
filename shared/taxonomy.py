"""The grasp taxonomy: the seven classes, spelled exactly as DESIGN.md spells them.

This module is the one source of truth for the class names and their order (the order is the
classifier's output order). Five classes hold a block; two are an empty hand. The canonical
robot grasp frame of each holding class joins this module with the simulated world.
"""

from __future__ import annotations

from typing import Literal, get_args

GraspClass = Literal[
    "on-open-palm",
    "pinch-bottom",
    "pinch-top",
    "pinch-side",
    "lifting",
    "waiting",
    "others",
]
"""A grasp class name, as a type (pydantic validates it)."""

GRASP_CLASSES: tuple[str, ...] = get_args(GraspClass)
"""All seven classes in the classifier's output order."""

HOLDING_CLASSES: tuple[str, ...] = GRASP_CLASSES[:5]
"""Classes where the hand holds a block: the robot may take it."""

EMPTY_CLASSES: tuple[str, ...] = GRASP_CLASSES[5:]
"""Classes with an empty hand: the robot never approaches."""


def holds_object(label: str) -> bool:
    """True when `label` is one of the holding classes; raises on an unknown name."""
    if label not in GRASP_CLASSES:
        raise ValueError(f"unknown grasp class {label!r}; expected one of {', '.join(GRASP_CLASSES)}")
    return label in HOLDING_CLASSES
