"""The action space every stage shares: four discrete commands, ids 0-3, defined once."""
from __future__ import annotations

from enum import IntEnum


class Action(IntEnum):
    FORWARD = 0
    LEFT = 1
    RIGHT = 2
    STOP = 3


#: Action names in id order; also the class names of every model and bundle.
ACTIONS: tuple[str, ...] = tuple(a.name.lower() for a in Action)
#: The reference dataset's one-hot column names, in the same order as ``ACTIONS``.
LABEL_COLUMNS: tuple[str, ...] = ("fwd", "left", "right", "stop")
NUM_ACTIONS = len(ACTIONS)

_ALIASES = {name: i for i, name in enumerate(ACTIONS)} | {name: i for i, name in enumerate(LABEL_COLUMNS)}


def action_id(value: str | int) -> int:
    """Return the id of an action given by name (``"left"``, ``"fwd"``) or id; ValueError if unknown."""
    if isinstance(value, (int,)) and not isinstance(value, bool):
        if 0 <= int(value) < NUM_ACTIONS:
            return int(value)
        raise ValueError(f"unknown action id {value!r} (expected 0..{NUM_ACTIONS - 1})")
    key = str(value).strip().lower()
    if key in _ALIASES:
        return _ALIASES[key]
    if key.isascii() and key.isdigit():  # "3", never an Arabic-Indic or other Unicode digit
        return action_id(int(key))
    raise ValueError(f"unknown action {value!r} (expected one of {', '.join(ACTIONS)})")
