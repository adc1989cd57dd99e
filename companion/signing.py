"""Authenticated plans (fleet key): HMAC-SHA256 over the canonical JSON of the payload without its tag."""

from __future__ import annotations

import hashlib
import hmac
import json


def sign(d: dict, fleet_key: bytes) -> dict:
    """Add ``tag``: hex HMAC-SHA256 of the canonical JSON of the payload without ``tag``."""
    body = {k: v for k, v in d.items() if k != "tag"}
    d["tag"] = hmac.new(fleet_key, _canonical(body), hashlib.sha256).hexdigest()
    return d


def verify(d: dict, fleet_key: bytes) -> bool:
    tag = d.get("tag")
    if not isinstance(tag, str):
        return False
    body = {k: v for k, v in d.items() if k != "tag"}
    return hmac.compare_digest(tag, hmac.new(fleet_key, _canonical(body), hashlib.sha256).hexdigest())


def _canonical(d: dict) -> bytes:
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")
