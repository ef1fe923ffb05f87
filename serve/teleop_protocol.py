"""The /ws/drive protocol of edge-serve --teleop: the messages a tab sends, validated, and the error it gets back.

Tab -> server, JSON text. The first message is ``hello``; after it, any of the others, in any order:

- ``hello`` {token?, town_seed?, town?, route_index?, start?, goal?, mode?}: authenticate and start the drive;
- ``input`` {action: forward|left|right|stop|null, seq?}: the action held now (null: nothing held);
- ``mode`` {mode: human|policy|shared}; ``estop`` {on}; ``record`` {on};
- ``reset`` {town_seed?, town?, route_index?, start?, goal?}: a new episode (fields left out are kept);
- ``ping`` {t?}: answered with ``pong``.

Server -> tab: ``ready`` after hello and each reset; per control step a ``state`` followed by its frame as
one binary message (raw uint8 pixels, row-major, ``ready.frame.shape``); ``error`` {error, message, status}
for a message it refuses (the drive keeps running); ``pong``; ``ended`` {reason} before it closes the drive.
"""
from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError


# ----------------------------------------------------------------------------- messages
class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Route(_Msg):
    town_seed: int | None = Field(None, ge=0, le=2**31 - 1)
    town: str | None = Field(None, max_length=64)
    route_index: int | None = Field(None, ge=0, le=10**6)
    start: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None


class Hello(_Route):
    type: Literal["hello"]
    token: str | None = Field(None, max_length=512)
    mode: Literal["human", "policy", "shared"] = "human"


class Input(_Msg):
    type: Literal["input"]
    action: str | int | None = Field(description="the held action, or null when nothing is held")
    seq: int | None = Field(None, ge=0)


class Mode(_Msg):
    type: Literal["mode"]
    mode: Literal["human", "policy", "shared"]


class Estop(_Msg):
    type: Literal["estop"]
    on: bool


class Record(_Msg):
    type: Literal["record"]
    on: bool


class Reset(_Route):
    type: Literal["reset"]


class Ping(_Msg):
    type: Literal["ping"]
    t: float | None = None


ClientMessage = TypeAdapter(
    Annotated[Union[Hello, Input, Mode, Estop, Record, Reset, Ping], Field(discriminator="type")]
)


class BadMessage(Exception):
    def __init__(self, code: str, message: str, status: int = 400):
        super().__init__(message)
        self.code, self.message, self.status = code, message, status

    def body(self) -> dict:
        return {"type": "error", "error": self.code, "message": self.message, "status": self.status}


def parse_message(text: str):
    """One tab message -> its model; BadMessage (bad_json / bad_message) with a one-line reason otherwise."""
    try:
        return ClientMessage.validate_json(text)
    except ValidationError as e:
        errs = e.errors(include_url=False, include_context=False, include_input=False)
        if any(err["type"] == "json_invalid" for err in errs):
            raise BadMessage("bad_json", "message is not valid JSON") from None
        first = errs[0]
        where = ".".join(str(p) for p in first["loc"]) or "message"
        raise BadMessage("bad_message", f"{where}: {first['msg']}") from None
