"""Typed records (dataclasses) to JSON-ready values and back.

Results of evaluation and the study are dataclasses; their files are the same records as plain
JSON. :func:`from_plain` rebuilds a record from its type hints, so a file written by an older
version still loads: mapping keys typed :class:`~service.contract.Condition` go through
:func:`model_export.common.conditions.condition_of`, which reads the old condition words.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar, Union, get_args, get_origin, get_type_hints, is_typeddict

import numpy as np

from model_export.common.conditions import condition_of
from service.contract import Condition

T = TypeVar("T")
# A field with this metadata is left out of the plain record while it is None.
OMIT_NONE = {"omit_none": True}


def to_plain(value: Any) -> Any:
    """Dataclasses, mappings, sequences and numpy values as dicts, lists and Python scalars."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: to_plain(v)
            for f in dataclasses.fields(value)
            if not ((v := getattr(value, f.name)) is None and f.metadata.get("omit_none"))
        }
    if isinstance(value, Mapping):
        return {_plain_key(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Enum):
        return value.value
    return value


def _plain_key(key: Any) -> Any:
    return key.value if isinstance(key, Enum) else key


def from_plain(tp: type[T] | Any, data: Any) -> T:
    """The value of type ``tp`` that :func:`to_plain` wrote as ``data``.

    Missing dataclass fields take their defaults; unknown ones are ignored.
    """
    if tp is Any or (data is None and _optional(tp)):
        return data
    origin, args = get_origin(tp), get_args(tp)
    if origin is Union or origin is types.UnionType:
        (inner,) = (a for a in args if a is not type(None))
        return from_plain(inner, data)
    if dataclasses.is_dataclass(tp):
        hints = get_type_hints(tp)
        known = {f.name for f in dataclasses.fields(tp)}
        return tp(**{k: from_plain(hints[k], v) for k, v in data.items() if k in known})
    if is_typeddict(tp):
        return dict(data)  # type: ignore[return-value]
    if origin is dict:
        key_type, value_type = args
        return {_key(key_type, k): from_plain(value_type, v) for k, v in data.items()}  # type: ignore[return-value]
    if origin is list:
        return [from_plain(args[0], v) for v in data]  # type: ignore[return-value]
    if origin is tuple:
        types_ = (args[0],) * len(data) if len(args) == 2 and args[1] is Ellipsis else args
        return tuple(from_plain(t, v) for t, v in zip(types_, data, strict=True))  # type: ignore[return-value]
    if tp is float:
        return float(data)  # type: ignore[return-value]
    if tp is Condition:
        return condition_of(data)  # type: ignore[return-value]
    if isinstance(tp, type) and issubclass(tp, Enum):
        return tp(data)
    return data


def _optional(tp: Any) -> bool:
    return get_origin(tp) in (Union, types.UnionType) and type(None) in get_args(tp)


def _key(key_type: Any, key: str) -> Any:
    return condition_of(key) if key_type is Condition else key
