"""The one set of config validators, and the one way a config file becomes a config dataclass.

Every config in occvla is a frozen stdlib dataclass that checks its values in `__post_init__` with
the functions below (positive int, non-negative int, finite number in a range, optional path, bool,
enum), so a config built in Python is refused with the same message as one read from a file.

Files (a training YAML, its `--set key.sub=value` overrides, a model's config.json) are parsed by
pydantic 2 (`parse_config`): a TypeAdapter over the dataclass tree, strict and extra='forbid'.
lerobot uses draccus for this; pydantic is used here because it reports every error with its field
path, its strict mode refuses `1` or `"maybe"` for a bool and `2.0` for an int without coercing,
and the same mechanism serves YAML, `--set` and config.json alike. The trees are JSON-shaped (YAML
reads to the same tree), so they are validated in pydantic's JSON mode, where strict still means
"lists are tuples, enum values are their members". A leaf module: no occvla imports.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import json
import math
import types
import typing
from typing import Annotated, Any

from pydantic import BeforeValidator, ConfigDict, PlainValidator, TypeAdapter, ValidationError

_PATH = "a path (a non-empty string) or null"
# Where a value is quoted in an error: a config's value can be a 400 KB list (an alias expansion, a
# pasted array), and an error must stay one line a person can read.
_SHOWN_CHARS = 80
# A message this long (many fields wrong at once, a huge key) is cut, saying how long it was.
_MESSAGE_CHARS = 2000


def shown(value: Any, limit: int = _SHOWN_CHARS) -> str:
    """`repr(value)` cut to `limit` characters (and saying so), for quoting a value in an error line."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _capped(message: str) -> str:
    return message if len(message) <= _MESSAGE_CHARS else f"{message[:_MESSAGE_CHARS]}... ({len(message)} characters)"


# --- value checks, called by the dataclasses' __post_init__ ---------------------------------------

def positive_int(owner: str, name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{owner}.{name} must be a positive int, got {shown(value)}")


def non_negative_int(owner: str, name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{owner}.{name} must be a non-negative int, got {shown(value)}")


def int_in_range(owner: str, name: str, value: Any, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ValueError(f"{owner}.{name} must be an int in [{low}, {high}], got {shown(value)}")


def int_at_least(owner: str, name: str, value: Any, low: int) -> None:
    """An int >= `low` (for a lower bound other than 1 or 0: positive_int, non_negative_int)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{owner}.{name} must be an int >= {low}, got {shown(value)}")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def finite_number(owner: str, name: str, value: Any, low: float, high: float) -> None:
    if not _finite(value) or not low <= value <= high:
        raise ValueError(f"{owner}.{name} must be a number in [{low}, {high}], got {shown(value)}")


def fraction(owner: str, name: str, value: Any, meaning: str = "") -> None:
    """A number in [0, 1): a share that must leave something over (a validation split, a step offset).
    `meaning` follows the range in the message, e.g. " (0: the stage's default)"."""
    if not _finite(value) or not 0 <= value < 1:
        raise ValueError(f"{owner}.{name} must be a number in [0, 1){meaning}, got {shown(value)}")


def positive_number(owner: str, name: str, value: Any) -> None:
    if not _finite(value) or value <= 0:
        raise ValueError(f"{owner}.{name} must be a positive number, got {shown(value)}")


def non_negative_number(owner: str, name: str, value: Any) -> None:
    if not _finite(value) or value < 0:
        raise ValueError(f"{owner}.{name} must be a non-negative number, got {shown(value)}")


def optional_path(owner: str, name: str, value: Any) -> None:
    if value is not None and not (isinstance(value, str) and value):
        raise ValueError(f"{owner}.{name} must be {_PATH}, got {shown(value)}")


def require_bool(owner: str, name: str, value: Any) -> None:
    """True or False: YAML's `maybe` or `1` is refused by name, never taken for its truthiness."""
    if not isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be true or false, got {shown(value)}")


def optional_bool(owner: str, name: str, value: Any) -> None:
    """True, False or None (a switch where None keeps another config's value)."""
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be true, false or null, got {shown(value)}")


def check_bool_fields(config: Any) -> None:
    """Every field annotated `bool` holds true or false (`require_bool`); `bool | None` fields are
    the caller's (`optional_bool`)."""
    for f in dataclasses.fields(config):
        if f.type == "bool":
            require_bool(type(config).__name__, f.name, getattr(config, f.name))


def _allowed(enum_cls: type[enum.Enum]) -> str:
    return ", ".join(repr(m.value) for m in enum_cls)


def require_enum(owner: str, name: str, value: Any, enum_cls: type[enum.Enum]) -> None:
    """`value` is a member of `enum_cls` (not its value: configs built in Python pass members)."""
    if not isinstance(value, enum_cls):
        raise ValueError(f"{owner}.{name} must be a {enum_cls.__name__} ({_allowed(enum_cls)}), got {shown(value)}")


def enum_member(owner: str, name: str, value: Any, enum_cls: type[enum.Enum]) -> Any:
    """The member of `enum_cls` that `value` is or spells (for fields a Python caller may give by value)."""
    try:
        return enum_cls(value)
    except ValueError:
        raise ValueError(f"{owner}.{name} must be one of {_allowed(enum_cls)}, got {shown(value)}") from None


# --- field types for parsing: how a file's value becomes the field's --------------------------------

def _number(value: Any) -> float:
    """An int or float as written (an int stays an int, so a resolved config is written back as it was
    given); a string that is one ("1e-3": PyYAML reads exponents without a dot as strings) is its float."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        return value
    raise ValueError(f"must be a number, got {shown(value)}")


def _path(value: Any) -> str | None:
    if value is not None and not (isinstance(value, str) and value):
        raise ValueError(f"must be {_PATH}, got {shown(value)}")
    return value


def _named_pairs(value: Any) -> Any:
    """A `{name: value}` mapping or a list of [name, value] pairs (how a tuple of pairs is written back)."""
    items = list(value.items()) if isinstance(value, dict) else value
    if not isinstance(items, (list, tuple)) or not all(isinstance(i, (list, tuple)) and len(i) == 2 for i in items):
        raise ValueError(f"must be a mapping {{name: value}} or a list of [name, value] pairs, got {shown(value)}")
    return tuple((str(k), v) for k, v in items)


Number = Annotated[float, PlainValidator(_number)]
Float = Annotated[float, PlainValidator(lambda value: float(_number(value)))]  # always a float
OptionalPath = Annotated[str | None, PlainValidator(_path)]
NamedPairs = BeforeValidator(_named_pairs)  # Annotated[tuple[tuple[str, X], ...], NamedPairs]


# --- parsing -----------------------------------------------------------------------------------------

_STRICT = ConfigDict(strict=True, extra="forbid")
_KINDS = {"bool": "true or false", "int": "an int", "string": "a string", "float": "a number",
          "tuple": "a list", "list": "a list", "dataclass": "a mapping", "none": "null"}


@functools.cache
def _adapter(cls: type) -> TypeAdapter:
    # TypeAdapter takes no config for a dataclass itself; in a 1-tuple the strict, extra-forbidding
    # config reaches it and every dataclass nested in it (none has a pydantic config of its own).
    return TypeAdapter(tuple[cls], config=_STRICT)


def parse_config(cls: type, data: Any, where: str, error: type[ValueError] = ValueError,
                 every_field: bool = False) -> Any:
    """`data` (a file's JSON-shaped tree) as a `cls`; `error` names `where` and each bad field's path.

    `every_field`: a field left out is an error even where the dataclass has a default (a model's
    config.json describes the whole architecture; defaults may change, a checkpoint must not)."""
    try:
        text = json.dumps([data], default=repr)
    except ValueError as exc:  # a circular tree; anything else non-JSON is written as its repr
        raise error(f"{where}: {exc}") from None
    errors = [{"type": "missing", "loc": (0, *loc)} for loc in _left_out(cls, data, ())] if every_field else []
    try:
        (config,) = _adapter(cls).validate_json(text)
    except ValidationError as exc:
        errors += exc.errors(include_url=False)
    if errors:
        raise error(_capped("; ".join(_messages(cls, where, errors))))
    return config


def _left_out(cls: Any, data: Any, loc: tuple[Any, ...]) -> list[tuple[Any, ...]]:
    """The paths of the fields of `cls` (and of the dataclasses nested in it) that `data` leaves out."""
    cls = _strip(cls)
    if not (dataclasses.is_dataclass(cls) and isinstance(data, dict)):
        return []
    hints = typing.get_type_hints(cls, include_extras=True)
    found = []
    for f in dataclasses.fields(cls):
        found += _left_out(hints[f.name], data[f.name], (*loc, f.name)) if f.name in data else [(*loc, f.name)]
    return found


def _strip(hint: Any) -> Any:
    """The type inside Annotated[...] and X | None."""
    while True:
        if typing.get_origin(hint) is Annotated:
            hint = typing.get_args(hint)[0]
        elif typing.get_origin(hint) in (typing.Union, types.UnionType):
            options = [o for o in typing.get_args(hint) if o is not type(None)]
            if len(options) != 1:
                return hint
            hint = options[0]
        else:
            return hint


def _types_along(cls: type, loc: tuple[Any, ...]) -> list[Any]:
    """The type at each prefix of `loc` (field names into dataclasses, indices into tuples)."""
    found, hint = [cls], cls
    for part in loc:
        hint = _strip(hint)
        if dataclasses.is_dataclass(hint) and isinstance(part, str):
            hint = typing.get_type_hints(hint, include_extras=True).get(part)
        elif typing.get_origin(hint) is tuple and isinstance(part, int):
            args = typing.get_args(hint)
            hint = args[0] if len(args) == 2 and args[1] is Ellipsis else args[part] if part < len(args) else None
        else:
            hint = None
        found.append(hint)
    return found


def _path_text(where: str, loc: tuple[Any, ...]) -> str:
    return where + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc)


def _messages(cls: type, where: str, errors: list[dict[str, Any]]) -> list[str]:
    def of_fields(e: dict[str, Any], loc: tuple[Any, ...]) -> bool:  # a dataclass's unknown or missing field
        return (e["type"] in ("unexpected_keyword_argument", "missing")
                and dataclasses.is_dataclass(_strip(_types_along(cls, loc[:-1])[-1])))

    loc_errors = [(e, tuple(e["loc"])[1:]) for e in errors]  # [1:]: the 1-tuple's index
    grouped: dict[tuple[Any, ...], dict[str, list[str]]] = {}
    out: list[str] = []
    for e, loc in loc_errors:
        if of_fields(e, loc):
            kind = "unknown" if e["type"] != "missing" else "missing"
            grouped.setdefault(loc[:-1], {}).setdefault(kind, []).append(str(loc[-1]))
    for parent, kinds in grouped.items():
        owner = _strip(_types_along(cls, parent)[-1])
        parts = []
        if "unknown" in kinds:
            allowed = sorted(f.name for f in dataclasses.fields(owner))
            unknown = [shown(name, 40) for name in sorted(kinds["unknown"])]
            parts.append(f"unknown field(s) [{', '.join(unknown)}] (allowed: {allowed})")
        if "missing" in kinds:
            parts.append(f"missing field(s) {kinds['missing']}")
        out.append(f"{_path_text(where, parent)}: {owner.__name__} has " + "; ".join(parts))
    for e, loc in loc_errors:
        if of_fields(e, loc):
            continue
        out.append(_message(cls, where, e, loc))
    return list(dict.fromkeys(out))


def _message(cls: type, where: str, e: dict[str, Any], loc: tuple[Any, ...]) -> str:
    hints = _types_along(cls, loc)
    if e["type"] == "value_error" and (not loc or dataclasses.is_dataclass(_strip(hints[-1]))):
        # The dataclass's own __post_init__ refused it; its message already names Owner.field.
        return f"{_path_text(where, loc)}: {_capped(str(e['ctx']['error']))}"
    if e["type"] == "value_error":
        detail = _capped(str(e["ctx"]["error"]))
    elif e["type"] == "missing":  # an item of a fixed-length tuple
        detail = f"is missing, got {shown(e['input'])}"
    elif e["type"] == "enum" and isinstance(_strip(hints[-1]), type):
        detail = f"must be one of {_allowed(_strip(hints[-1]))}, got {shown(e['input'])}"
    elif e["type"].split("_")[0] in _KINDS:
        detail = f"must be {_KINDS[e['type'].split('_')[0]]}, got {shown(e['input'])}"
    else:
        detail = f"{e['msg'][0].lower()}{e['msg'][1:]}, got {shown(e['input'])}"
    # The error is at a field of the nearest enclosing dataclass: name it as Owner.field[i]...
    owners = [i for i, hint in enumerate(hints[:-1]) if dataclasses.is_dataclass(_strip(hint))]
    if not owners:
        return f"{_path_text(where, loc)}: {detail}"
    at = owners[-1]
    owner = _strip(hints[at]).__name__
    return f"{_path_text(where, loc[:at])}: {owner}{_path_text('', loc[at:])} {detail}"
