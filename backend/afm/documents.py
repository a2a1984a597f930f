"""Reading the product's JSON documents: one way to fail, naming the file and the field.

Every document the product reads from a file or a request (actuator models,
probes, simulation settings, design specs and documents, protocols) is JSON
validated by a pydantic model. :func:`read_json` turns a missing, unreadable
or malformed file into the caller's domain error with the file's name;
:func:`validate_document` turns a wrong shape into one line per problem, each
naming its field. :func:`plain_data` is the way back out: what the product
writes (JSON in the store, msgpack on the wire) as plain data.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError

from afm.errors import AFMError

M = TypeVar("M", bound=BaseModel)


def format_validation_error(exc: ValidationError, root: str = "document") -> str:
    """One line per problem, each naming the field path (``root`` for a problem of the whole)."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or root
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


def plain_data(value: Any, *, unknown: Callable[[Any], Any] | None = None, max_depth: int = 64) -> Any:
    """``value`` as plain data for JSON or msgpack: numpy arrays and scalars converted, non-finite floats None.

    Mappings become dicts with string keys, sequences lists. ``unknown``
    converts any other object (default: kept, for the encoder to refuse);
    nesting deeper than ``max_depth`` raises ValueError (a hostile or cyclic structure).

    >>> plain_data({"a": np.float64("nan"), 1: (np.arange(2), np.int64(3), None)})
    {'a': None, '1': [[0, 1], 3, None]}
    """
    if max_depth < 0:
        raise ValueError("data nested too deeply")
    if isinstance(value, np.ndarray | np.generic):
        value = value.tolist() if isinstance(value, np.ndarray) else value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, dict):
        return {str(k): plain_data(v, unknown=unknown, max_depth=max_depth - 1) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_data(v, unknown=unknown, max_depth=max_depth - 1) for v in value]
    return value if unknown is None else unknown(value)
