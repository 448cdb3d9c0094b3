"""JSON encoding and strict typed decoding of messages, and their MCAP-ready JSON Schemas."""

import functools

import msgspec

from schemas.errors import SchemaError
from schemas.finite import check_finite
from schemas.messages import MESSAGE_TYPES

_encoder = msgspec.json.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    """JSON bytes of a message; raises SchemaError if it holds a non-finite number.

    msgspec writes NaN and infinity as ``null``, so only an output containing ``null`` (also a
    legitimate None) needs the field-by-field check that names the offending number."""
    data = _encoder.encode(msg)
    if b"null" in data:
        try:
            check_finite(msg)
        except ValueError as exc:
            raise SchemaError(f"{type(msg).__name__}: {exc}") from None
    return data


@functools.cache
def _decoder(kind: type) -> msgspec.json.Decoder:
    return msgspec.json.Decoder(kind)


def decode(kind: type, data: bytes):
    """Decode ``data`` as a ``kind`` message; raises SchemaError with a one-line reason."""
    try:
        return _decoder(kind).decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise SchemaError(str(exc)) from None


def json_schema(kind: type | str) -> dict:
    """A plain JSON Schema object for a message type: the root inlined, nested types in $defs."""
    if isinstance(kind, str):
        if kind not in MESSAGE_TYPES:
            raise KeyError(f"unknown message type {kind!r}; known: {', '.join(MESSAGE_TYPES)}")
        kind = MESSAGE_TYPES[kind]
    (_,), components = msgspec.json.schema_components([kind], ref_template="#/$defs/{name}")
    root = dict(components.pop(kind.__name__))
    root["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    if components:
        root["$defs"] = components
    return root
