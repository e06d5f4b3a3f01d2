"""One serialisation for every stage result: arrays (for an ``.npz``) plus JSON meta, and back.

A stage result is a dataclass (or a NamedTuple) with type hints; ``to_record`` splits it by the hint of each
field, ``from_record`` rebuilds it from the same hints:

- ``np.ndarray`` (or ``np.ndarray | None``): one array under the field's name, dtype and shape as they are
  (a None is left out and comes back as None);
- ``list[D]``, D a dataclass: columnar, one array per field of D named ``<field>_<element field>``:
  ``int`` -> int64, ``float`` -> float64, ``bool`` -> bool, ``str`` -> unicode (``<U`` as wide as the longest),
  ``np.ndarray`` -> the elements stacked (an empty list gives empty columns);
- everything else (numbers, strings, dicts, lists, tuples): the JSON meta under the field's name. JSON has
  no tuples and writes NaN as null, so the hints turn lists back into tuples and null back into NaN where
  a ``float`` is expected.

No pickles: every array is numeric, boolean or unicode.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar, Union

import numpy as np

__all__ = ["from_record", "stores_arrays", "to_record"]

logger = logging.getLogger(__name__)

T = TypeVar("T")

_COLUMN_DTYPES: dict[Any, Any] = {int: np.int64, float: np.float64, bool: np.bool_, str: np.str_}
"""Element field hint -> the dtype of its column (ndarray elements keep their own)."""


def to_record(result: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, meta) of the dataclass / NamedTuple ``result``; meta holds JSON-able values (``write_json``)."""
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    for name, hint in _hints(type(result)).items():
        value = getattr(result, name)
        kind = _kind(hint)
        if kind == "array":
            if value is not None:
                arrays[name] = _array(np.asarray(value), name)
        elif kind == "rows":
            arrays.update(_columns(name, _element_type(hint), value))
        else:
            meta[name] = value
    return arrays, meta


def from_record(cls: type[T], arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> T:
    """The ``cls`` that ``to_record`` split into ``arrays`` and ``meta`` (``meta`` as read back from JSON).

    KeyError names a field missing from both.
    """
    values: dict[str, Any] = {}
    for name, hint in _hints(cls).items():
        kind = _kind(hint)
        if kind == "array":
            if name not in arrays and not _optional(hint):
                raise KeyError(f"{cls.__name__}.{name}: no array {name!r} in the record")
            values[name] = arrays.get(name)
        elif kind == "rows":
            values[name] = _rows(name, _element_type(hint), arrays)
        elif name in meta:
            values[name] = _from_json(meta[name], hint)
        else:
            raise KeyError(f"{cls.__name__}.{name}: not in the record's meta")
    return cls(**values)


def stores_arrays(cls: type) -> bool:
    """True when ``cls`` has a field that ``to_record`` stores as arrays (its record needs an ``.npz``)."""
    return any(_kind(hint) != "meta" for hint in _hints(cls).values())


# ------------------------------------------------------------------------------------------- fields


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """Field name -> resolved type hint, in field order, of a dataclass or NamedTuple class."""
    if dataclasses.is_dataclass(cls):
        names = [f.name for f in dataclasses.fields(cls)]
    elif issubclass(cls, tuple) and hasattr(cls, "_fields"):
        names = list(cls._fields)
    else:
        raise TypeError(f"{cls.__name__}: not a dataclass or NamedTuple")
    hints = typing.get_type_hints(cls)
    return {name: hints[name] for name in names}


def _kind(hint: Any) -> str:
    """``array`` (an ndarray field), ``rows`` (a list of dataclasses) or ``meta`` (the rest)."""
    if _strip_optional(hint) is np.ndarray:
        return "array"
    if typing.get_origin(hint) is list:
        (element,) = typing.get_args(hint) or (Any,)
        if dataclasses.is_dataclass(element):
            return "rows"
    return "meta"


def _optional(hint: Any) -> bool:
    return _is_union(hint) and type(None) in typing.get_args(hint)


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (Union, types.UnionType)


def _strip_optional(hint: Any) -> Any:
    """``X`` of ``X | None`` (the hint itself otherwise)."""
    if _is_union(hint):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _element_type(hint: Any) -> type:
    return typing.get_args(hint)[0]


def _array(value: np.ndarray, name: str) -> np.ndarray:
    if value.dtype.hasobject:
        raise TypeError(f"{name}: an array of Python objects cannot be stored without pickling")
    return value


# ------------------------------------------------------------------------------------------ columns


def _columns(name: str, element: type, rows: list[Any]) -> dict[str, np.ndarray]:
    """``<name>_<field>`` -> the column of ``field`` over ``rows`` (dataclasses of type ``element``)."""
    out: dict[str, np.ndarray] = {}
    for field_name, hint in _hints(element).items():
        column = [getattr(row, field_name) for row in rows]
        dtype = _COLUMN_DTYPES.get(hint)
        if dtype is None and hint is not np.ndarray:
            raise TypeError(f"{element.__name__}.{field_name}: a {hint} cannot be stored in a column")
        key = f"{name}_{field_name}"
        out[key] = _array(np.array(column, dtype=dtype) if column or dtype is not None else np.zeros(0), key)
    return out


def _rows(name: str, element: type, arrays: Mapping[str, np.ndarray]) -> list[Any]:
    """The ``element`` dataclasses stored by ``_columns(name, element, ...)``."""
    hints = _hints(element)
    columns = {field_name: arrays[f"{name}_{field_name}"] for field_name in hints}
    count = len(next(iter(columns.values()))) if columns else 0
    convert = {field_name: _scalar(hint) for field_name, hint in hints.items()}
    return [element(**{f: convert[f](columns[f][k]) for f in hints}) for k in range(count)]


def _scalar(hint: Any) -> Any:
    """The element of a column back to the field's Python type (ndarray elements stay views of the column)."""
    return (lambda value: value) if hint is np.ndarray else hint


# --------------------------------------------------------------------------------------------- meta


def _from_json(value: Any, hint: Any) -> Any:
    """``value`` as read from JSON, turned back into ``hint``'s shape where JSON lost it (tuples, NaN)."""
    if value is None:
        return float("nan") if _strip_optional(hint) is float and not _optional(hint) else None
    hint = _strip_optional(hint)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list and args:
        return [_from_json(v, args[0]) for v in value]
    if origin is tuple and args:
        element_hints = [args[0]] * len(value) if args[-1] is Ellipsis else list(args)
        return tuple(_from_json(v, h) for v, h in zip(value, element_hints, strict=True))
    if origin is dict and args:
        return {_from_json(k, args[0]): _from_json(v, args[1]) for k, v in value.items()}
    if hint is int and isinstance(value, str):  # a dict key
        return int(value)
    return value
