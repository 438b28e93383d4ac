"""JSON wire format of the messages: ``application/json;<ModelName>`` payloads, typed decode errors."""

from __future__ import annotations

import json
from typing import TypeVar

from pydantic import ValidationError

from shared.errors import EtdeepcError
from shared.messages import ErrorReply, Message

M = TypeVar("M", bound=Message)
JSON = "application/json"
MAX_PAYLOAD_BYTES = 1 << 20
"""Largest payload decoded (1 MiB). The largest legitimate message, a solve request or reply, is a few
kB (N = 25 rows); validating a 17 MB request would take ~350 MB, much of it kept by the allocator."""


class MessageError(EtdeepcError):
    """A payload that is not a valid message of the model its key is bound to.

    Attributes:
        key: key expression the payload arrived on.
        model: name of the expected model.
        detail: what was wrong (first validation errors, or the type mismatch).
        field: the first offending field, when one is to blame.
    """

    def __init__(self, key: str, model: str, detail: str, field: str | None = None) -> None:
        super().__init__(f"{key}: invalid {model} payload: {detail}")
        self.key = key
        self.model = model
        self.detail = detail
        self.field = field


class RemoteError(EtdeepcError):
    """A queryable answered with an :class:`ErrorReply`."""

    def __init__(self, key: str, reply: ErrorReply) -> None:
        where = f" ({reply.field})" if reply.field else ""
        super().__init__(f"{key}: {reply.kind}{where}: {reply.message}")
        self.key = key
        self.reply = reply


def encoding_of(model: type[Message]) -> str:
    """``application/json;<ModelName>``."""
    return f"{JSON};{model.__name__}"


def encode(message: Message) -> bytes:
    """The JSON bytes of ``message`` (aliases used, e.g. ``return``)."""
    return message.model_dump_json().encode()


def decode(model: type[M], payload: bytes, key: str, encoding: str | None = None, strict: bool = False) -> M:
    """Validate ``payload`` as ``model``; raises :class:`MessageError`, never anything else.

    Args:
        model: the model bound to ``key``.
        payload: raw bytes received.
        key: where it arrived (for the error message).
        encoding: the sample's encoding; a different model name in it is a wrong-typed payload.
        strict: no type coercion (e.g. no number given as a string): only what the model's JSON schema describes.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(key, model.__name__,
                           f"payload of {len(payload)} bytes exceeds the {MAX_PAYLOAD_BYTES} allowed")
    if encoding and ";" in encoding:
        sent = encoding.split(";", 1)[1]
        if sent and sent != model.__name__:
            raise MessageError(key, model.__name__, f"payload is a {sent}, the key carries {model.__name__}")
    try:
        return model.model_validate_json(payload, strict=strict)
    except ValidationError as exc:
        errors = exc.errors()
        problems = "; ".join(f"{'.'.join(str(p) for p in err['loc']) or '<root>'}: {err['msg']}"
                             for err in errors[:3])
        raise MessageError(key, model.__name__, problems, ".".join(str(p) for p in errors[0]["loc"]) or None) from None
    except (ValueError, TypeError) as exc:  # e.g. bytes that are not UTF-8
        raise MessageError(key, model.__name__, str(exc)) from None


def json_schema(model: type[Message]) -> bytes:
    """The model's JSON schema (draft 2020-12), as stored in the recorder's MCAP channels."""
    schema = model.model_json_schema(by_alias=True, mode="serialization")
    schema.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
    return json.dumps(schema, sort_keys=True).encode()
