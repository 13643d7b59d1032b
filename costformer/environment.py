"""The environment's switches as the hot paths read them (every fused op's call reads three).

``os.environ.get`` encodes the key and decodes the value at each read (about 1 µs on this repository's
2-core CPU, against 0.07 µs for the lookup itself). :func:`getenv` reads the environment's own mapping
behind ``os.environ`` with the key encoded once per name, and gives the same value: ``os.environ``'s
assignments and deletions (``monkeypatch.setenv`` included) keep that mapping current. Where the mapping
is not there (another Python), or ``os.environ`` was replaced, it is ``os.environ.get``.
"""
from __future__ import annotations

import os
from typing import Optional

_ENVIRON = os.environ
_DATA = getattr(_ENVIRON, "_data", None)
_KEYS: dict = {}


def getenv(name: str, default: Optional[str] = None) -> Optional[str]:
    """``os.environ.get(name, default)``."""
    if _DATA is None or os.environ is not _ENVIRON:
        return os.environ.get(name, default)
    key = _KEYS.get(name)
    if key is None:
        key = _KEYS[name] = _ENVIRON.encodekey(name)
    value = _DATA.get(key)
    return default if value is None else _ENVIRON.decodevalue(value)
