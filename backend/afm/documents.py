"""Reading the product's JSON documents: one way to fail, naming the file and the field.

Every document the product reads from a file or a request (actuator models,
probes, simulation settings, design specs and documents, protocols) is JSON
validated by a pydantic model. :func:`read_json` turns a missing, unreadable
or malformed file into the caller's domain error with the file's name;
:func:`validate_document` turns a wrong shape into one line per problem, each
naming its field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from afm.errors import AFMError

M = TypeVar("M", bound=BaseModel)


def format_validation_error(exc: ValidationError) -> str:
    """One line per problem, each naming the field path."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "document"
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def read_json(path: str | Path, what: str, error: type[AFMError]) -> object:
    """The parsed JSON of the file at ``path``; ``what`` names it in the messages (``"probe file"``).

    Raises
    ------
    AFMError
        ``error``: the file does not exist, cannot be read, or is not valid JSON.

    Examples
    --------
    >>> from afm.errors import ModelFileError
    >>> try:
    ...     read_json("/nonexistent/probe.json", "probe file", ModelFileError)
    ... except ModelFileError as exc:
    ...     print(exc)
    probe file /nonexistent/probe.json does not exist
    """
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise error(f"{what} {p} does not exist") from None
    except json.JSONDecodeError as exc:
        raise error(f"cannot read {what} {p}: not valid JSON ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"cannot read {what} {p}: {exc}") from None


def validate_document(raw: object, model: type[M], error: type[AFMError], source: str, what: str) -> M:
    """``raw`` validated as ``model``; ``what`` names the document (``"a probe file"``).

    Raises
    ------
    AFMError
        ``error``, its message starting with ``source``: not a JSON object, or
        a field missing, unknown or inconsistent (each named).
    """
    if not isinstance(raw, dict):
        raise error(f"{source}: {what} must be a JSON object")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise error(f"{source}: {format_validation_error(exc)}") from None
