"""edge-serve's HTTP schema: request and response models, the ``action`` forms, and the OpenAPI extras.

The OpenAPI schema states every constraint the server enforces (a non-empty ``image_b64``, the
accepted ``action`` forms), so a client generated from it, or a fuzzer, sends what is accepted.
"""
from __future__ import annotations

import json
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, Field, WithJsonSchema, create_model
from pydantic_core import PydanticCustomError

from edgebc.runtime.actions import ACTIONS, LABEL_COLUMNS, NUM_ACTIONS

from .decode import JSON_TYPE, RAW_TYPE
from .recorder import ID_PATTERN

#: Action names a client may send, with their ids: the action names and the dataset's column names.
ACTION_NAMES: dict[str, int] = {**{n: i for i, n in enumerate(ACTIONS)}, **{n: i for i, n in enumerate(LABEL_COLUMNS)}}
_ID_PATTERN = f"^0*[0-{NUM_ACTIONS - 1}]$"
_FORMS = f"one of {', '.join(ACTION_NAMES)}, or an id 0-{NUM_ACTIONS - 1}"


def parse_action(value: object) -> int:
    """The action id of a name (``"left"``, ``"fwd"``), a JSON integer 0-3, or a string of ASCII digits 0-3.

    Nothing else: no other case, no spaces, no floats or booleans, no non-ASCII digits (``str.isdigit``
    and ``int`` take Arabic-Indic digits).
    """
    if type(value) is int and 0 <= value < NUM_ACTIONS:
        return value
    if isinstance(value, str):
        if value in ACTION_NAMES:
            return ACTION_NAMES[value]
        if value.isascii() and value.isdigit() and int(value) < NUM_ACTIONS:
            return int(value)
    shown = json.dumps(value, ensure_ascii=False)[:40] if isinstance(value, (str, int, float, bool)) else "value"
    raise PydanticCustomError("unknown_action", f"unknown action {shown}; send {_FORMS}")


def _action_schema(*, json_int: bool) -> dict:
    forms: list[dict] = [{"type": "string", "enum": list(ACTION_NAMES)}]
    if json_int:
        forms.append({"type": "integer", "minimum": 0, "maximum": NUM_ACTIONS - 1})
    forms.append({"type": "string", "pattern": _ID_PATTERN})
    return {"anyOf": forms, "description": f"the human's action: {_FORMS}"}


#: ``action`` in a JSON body: a name, a JSON integer 0-3 or a string of digits; parsed to its id.
ActionField = Annotated[int, BeforeValidator(parse_action), WithJsonSchema(_action_schema(json_int=True))]
#: ``?action=`` in a query string: a name or digits (a query has no integers).
ActionQuery = Annotated[int, BeforeValidator(parse_action), WithJsonSchema(_action_schema(json_int=False))]

#: The policy's probability per action, one field per name in ``ACTIONS``.
Probs = create_model(
    "Probs", __doc__="Softmax probability of each action.", **{name: (float, ...) for name in ACTIONS}
)


class ActResponse(BaseModel):
    action: str = Field(description=f"one of {', '.join(ACTIONS)}")
    action_id: int = Field(ge=0, le=len(ACTIONS) - 1)
    probs: Probs
    latency_ms: float = Field(description="time spent in Policy.act (decode and HTTP excluded)")
    model: str
    request_id: str


class ActJSON(BaseModel):
    """An image in a JSON body: base64 of a PNG/JPEG file, or of raw uint8 pixels when ``shape`` is given."""

    image_b64: str = Field(min_length=1, description="base64 of a PNG/JPEG file, or of raw pixels with shape")
    shape: str | None = Field(None, description="HxW or HxWxC for raw pixels, e.g. 64x64", examples=["64x64"])
    resize: bool = False


class DemoJSON(ActJSON):
    action: ActionField
    session_id: str | None = Field(None, pattern=ID_PATTERN)
    episode_id: str | None = Field(None, pattern=ID_PATTERN)
    step: int | None = Field(None, ge=0, le=10**9)


class DemoResponse(BaseModel):
    file: str = Field(description="the image's path inside the record dir (chosen by the server)")
    action: str
    action_id: int
    episode: str
    frames: int = Field(description="rows in labels.csv after this one (every server process's rows)")
    request_id: str


class ErrorBody(BaseModel):
    error: str = Field(description="stable machine-readable code, e.g. wrong_size")
    message: str
    status: int
    request_id: str | None = None
    expected_shape: list[int] | None = None
    expected: list[str] | None = None
    errors: list[Any] | None = None


def error_responses(*statuses: int) -> dict:
    return {s: {"model": ErrorBody} for s in statuses}


#: Refusals every image route can give (403: a Host other than loopback on a server without a token).
IMAGE_ERRORS = error_responses(400, 401, 403, 404, 408, 413, 415, 422)


def body_doc(model: type[BaseModel]) -> dict:
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "image/png": binary,
                "image/jpeg": binary,
                RAW_TYPE: binary,
                JSON_TYPE: {"schema": model.model_json_schema(ref_template="#/components/schemas/{model}")},
            },
        }
    }


ACT_PARAMS = [
    {
        "name": "resize",
        "in": "query",
        "required": False,
        "description": "resize an image of another size instead of refusing it",
        "schema": {"type": "boolean", "default": False},
    },
    {
        "name": "shape",
        "in": "query",
        "required": False,
        "description": "raw bodies: HxW or HxWxC",
        "schema": {"type": "string", "examples": ["64x64"]},
    },
    {
        "name": "x-image-shape",
        "in": "header",
        "required": False,
        "description": "raw bodies: HxW or HxWxC",
        "schema": {"type": "string"},
    },
]
