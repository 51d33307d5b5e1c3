"""A recorded message's payload as JSON (``cdc recording cat``): JSON payloads as they are, the
bus's msgpack decoded, anything else as its first bytes in hex."""
from __future__ import annotations

import json


def _jsonable(x):
    import numpy as np

    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, (bytes, bytearray)):
        return {"bytes_hex": bytes(x).hex()}
    return x


def payload_json(encoding: str, data: bytes):
    if encoding == "json":
        try:
            return json.loads(data)
        except ValueError:
            return {"invalid_json_hex": data.hex()}
    if encoding == "msgpack":
        from services.bus import schemas

        try:
            msg = schemas.decode(data)
        except schemas.WireError as e:  # a malformed message, recorded as it crossed the bus
            return {"undecodable": str(e), "bytes": len(data), "head_hex": data[:32].hex()}
        msg.pop("obs", None)  # the decoded Observation object; its packed rows stay
        return _jsonable(msg)
    return {"bytes_hex": data[:64].hex(), "bytes": len(data)}
