"""Checked settings: the one validation mechanism of the bridge's options and campaign specs.

A setting is checked for its type (``true`` is not a number, ``"50"`` is not a rate), its
finiteness and range, or its choices, and a bad one raises :class:`OptionError` whose one-line
message names where it was and the key: ``bridge option rate: expected a number in [1, 1000],
got 5000`` or ``[campaign] cases: expected an integer in [1, 1000000], got 'ten'``. Dataclasses
of settings declare each field's range or choices with :func:`option` and are checked whole by
:func:`check_dataclass`; tables read from TOML are checked key by key with the functions below.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Iterable, Mapping
from typing import Any


class OptionError(ValueError):
    """A malformed setting; the message names where it is and the key."""


def option(
    default: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    choices: Iterable[str] | None = None,
    doc: str,
) -> Any:
    """A dataclass field with an inclusive range ``[lo, hi]`` (None: unbounded on that side) or
    a set of string choices, checked by :func:`check_dataclass`."""
    meta: dict[str, Any] = {"range": (lo, hi), "doc": doc}
    if choices is not None:
        meta["choices"] = tuple(choices)
    return dataclasses.field(default=default, metadata=meta)


def _bad(where: str, key: str, expected: str, value: Any) -> OptionError:
    return OptionError(f"{where} {key}: expected {expected}, got {value!r}")


def _interval(lo: float | None, hi: float | None) -> str:
    if lo is None and hi is None:
        return ""
    return f" in [{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"


def check_number(
    where: str,
    key: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    integer: bool = False,
) -> Any:
    """``value`` if it is a finite number (an integer with ``integer``) in ``[lo, hi]``."""
    kind = "an integer" if integer else "a number"
    expected = kind + _interval(lo, hi)
    if isinstance(value, bool) or not isinstance(value, int if integer else int | float):
        raise _bad(where, key, expected, value)
    if not math.isfinite(value):
        raise _bad(where, key, "a finite " + kind[kind.index(" ") + 1 :], value)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise _bad(where, key, expected, value)
    return value


def check_choice(where: str, key: str, value: Any, choices: Iterable[str]) -> str:
    """``value`` if it is one of ``choices``."""
    names = tuple(choices)
    if not isinstance(value, str) or value not in names:
        raise _bad(where, key, "one of " + ", ".join(names), value)
    return value


def check_keys(where: str, table: Mapping[str, Any], known: Iterable[str]) -> None:
    """Every key of ``table`` is one of ``known``."""
    names = tuple(known)
    for key in table:
        if key not in names:
            raise OptionError(f"{where} {key}: unknown key (known: {', '.join(names)})")


def check_dataclass(obj: Any, where: str) -> None:
    """Check every field of a dataclass instance against its annotation and its
    :func:`option` metadata (range or choices); :class:`OptionError` names the first bad key."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        args = typing.get_args(hints[f.name])
        base = next((a for a in args if a is not type(None)), None) if args else hints[f.name]
        if value is None:
            if type(None) in args:
                continue
            raise OptionError(f"{where} {f.name}: must be set")
        if "choices" in f.metadata:
            check_choice(where, f.name, value, f.metadata["choices"])
        elif base in (int, float):
            lo, hi = f.metadata.get("range", (None, None))
            check_number(where, f.name, value, lo, hi, integer=base is int)
        elif base is bool:
            if not isinstance(value, bool):
                raise _bad(where, f.name, "true or false", value)
        elif isinstance(base, type) and not isinstance(value, base):
            raise _bad(where, f.name, f"a {base.__name__}", value)
