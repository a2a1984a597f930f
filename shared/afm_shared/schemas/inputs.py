"""What every schema of a user's or a file's input shares: ``true``, ``false`` and ``"-0.3"`` are not numbers.

pydantic's lax mode takes a boolean or a numeric string for a ``float`` or ``int``
field (``True`` is 1): ``{"omega_rad_s": true}`` would have run a sweep at 1 rad/s,
``"setpoint_hz": true`` put a plan's force setpoint at +1 Hz and
``"overshoot_max_pct": true`` asked a design for 1 % overshoot, each without a
word; ``{"delta_f_hz": "-0.3"}`` set a setpoint from a string. Strict mode would
refuse them, but also the JSON list a tuple field is read from. :class:`InputModel`
refuses a boolean or a string (or a list holding one) only where the field takes
a number and no boolean (no string), and says so at the field's location.

>>> from pydantic import ValidationError
>>> class Sweep(InputModel):
...     omega_rad_s: float
...     record: bool = False
>>> Sweep(omega_rad_s=5, record=True).omega_rad_s
5.0
>>> try:
...     Sweep(omega_rad_s=True)
... except ValidationError as exc:
...     print(exc.errors()[0]["loc"], exc.errors()[0]["msg"])
('omega_rad_s',) Value error, a number is expected, not true or false
>>> try:
...     Sweep(omega_rad_s="5")
... except ValidationError as exc:
...     print(exc.errors()[0]["msg"])
Value error, a number is expected, not the string '5'
"""

from __future__ import annotations

import functools
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ValidationInfo, field_validator

_NUMBER_TYPES = (float, int)


class InputModel(BaseModel):
    """Base of the schemas users and files write: a boolean is refused where a number is expected."""

    @field_validator("*", mode="before")
    @classmethod
    def _no_boolean_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        takes = _takes_numbers(cls, info.field_name)
        if takes.value and (problem := _not_a_number(value, takes.noun, takes.strings)):
            raise ValueError(problem)
        if isinstance(value, list | tuple) and takes.items:
            for i, x in enumerate(value):
                if problem := _not_a_number(x, "a number", False):
                    raise ValueError(f"item {i}: {problem}")
        return value


def _not_a_number(value: Any, noun: str, strings: bool) -> str | None:
    """Why ``value`` is refused where ``noun`` is expected (``strings``: the field also takes words), or None."""
    if isinstance(value, bool):
        return f"{noun} is expected, not true or false"
    if isinstance(value, str) and not strings:
        return f"{noun} is expected, not the string {value[:40]!r}"
    return None


@dataclass(frozen=True)
class _Takes:
    value: bool  # the field's value may be a number, and not a boolean
    items: bool  # it may be a list or tuple of plain numbers
    strings: bool = False  # it may be a string too (a word such as "current")
    noun: str = "a number"  # what it expects: "an integer" where it takes no float


@functools.cache
def _takes_numbers(cls: type[BaseModel], field_name: str | None) -> _Takes:
    field = cls.model_fields.get(field_name or "")
    if field is None:
        return _Takes(False, False)
    forms = _forms(field.annotation)
    value = any(f in _NUMBER_TYPES for f in forms) and not any(f is bool or f is Any for f in forms)
    items = any(
        typing.get_origin(f) in (list, tuple)
        and all(a in _NUMBER_TYPES or a is Ellipsis for a in typing.get_args(f))
        and typing.get_args(f)
        for f in forms
    )
    integer = int in forms and float not in forms
    return _Takes(value, items, any(f is str for f in forms), "an integer" if integer else "a number")


def _forms(tp: Any) -> list[Any]:
    """The alternatives of a type annotation: a union's members, ``Annotated`` unwrapped, a literal's values."""
    origin = typing.get_origin(tp)
    if origin is Annotated:
        return _forms(typing.get_args(tp)[0])
    if origin in (Union, types.UnionType):
        return [f for a in typing.get_args(tp) for f in _forms(a)]
    if origin is Literal:
        return [bool if isinstance(a, bool) else type(a) for a in typing.get_args(tp)]
    return [tp]
