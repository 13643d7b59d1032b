"""The one error type of the readers: :class:`FormatError`, naming the file, the line and what was expected."""
from __future__ import annotations

import codecs
import os


class FormatError(ValueError):
    """A file that does not follow its format.

    ``str(err)`` reads ``"<path>:<line>: <message>"`` (``<path>: <message>`` when no line applies,
    e.g. binary payloads or a missing file). ``path``, ``line`` and ``message`` are kept as attributes.
    """

    def __init__(self, path, message: str, line: int | None = None):
        self.path = os.fspath(path) if path is not None else "<input>"
        self.line = line
        self.message = message
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {message}")


def require_file(path) -> str:
    """``path`` as a string, or :class:`FormatError` if it is not an existing file."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        what = "is a directory, expected a file" if os.path.isdir(p) else "file not found"
        raise FormatError(p, what)
    return p


def read_text_lines(path) -> list[str]:
    """The lines of a UTF-8 text file (no newlines; a leading byte-order mark is dropped);
    :class:`FormatError` if missing or not UTF-8 text."""
    p = require_file(path)
    with open(p, "rb") as f:
        data = f.read()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        at = e.start + (len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0)  # e.start: after the BOM
        raise FormatError(p, f"not a UTF-8 text file ({e.reason} at byte {at})") from None
    return text.splitlines()
