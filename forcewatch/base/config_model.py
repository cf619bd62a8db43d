"""One config mechanism: frozen pydantic dataclasses that refuse unknown keys, one-line errors.

`section` makes a config section (a recipe's or a training config's); sections are still stdlib
dataclasses, so `dataclasses.asdict` and `dataclasses.replace` work (replace validates again).
`problem` turns a pydantic ValidationError into the key path and what is wrong with it, phrased
by the caller; `invalid` is the error a validator raises with an exact message.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable
from typing import Annotated, Any, TypeVar, Union, cast, get_args, get_origin

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass as pydantic_dataclass
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails, PydanticCustomError
from typing_extensions import dataclass_transform

T = TypeVar("T")
Key = str | int
Phrase = Callable[[str, ErrorDetails, FieldInfo | None], str | None]
"""(error type, the pydantic error, the field refused) -> what is wrong (None: pydantic's text).

The error type is pydantic's, except "mapping" for a section given as something else."""

SECTION = ConfigDict(extra="forbid", defer_build=True)


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, Field))
def section(cls: type[T]) -> type[T]:
    """A frozen pydantic dataclass that refuses unknown keys."""
    return cast("type[T]", pydantic_dataclass(frozen=True, config=SECTION)(cls))


def invalid(message: str, *at: Key) -> PydanticCustomError:
    """The error for a validator to raise: `message` as is, at its value's key path + `at`."""
    return PydanticCustomError("invalid", "{message}", {"message": message, "at": at})


def unknown_key(key: Key, allowed: Any) -> str:
    """The message for a key that is not one of `allowed`."""
    return f"unknown key {key!r} (allowed: {', '.join(sorted(allowed))})"


def keys_of(cls: type[Any]) -> list[str]:
    """The keys a config file may give for section `cls`: fields (not those marked exclude=True)
    and the names in its `__keys__` (aliases its validators read)."""
    fields = [n for n, f in cls.__pydantic_fields__.items() if not f.exclude]
    return [*fields, *getattr(cls, "__keys__", ())]


def validate(cls: type[T], data: Any, context: Any = None) -> T:
    """Build section `cls` from parsed YAML (ValidationError when it does not fit)."""
    adapter = _ADAPTERS.get(cls) or _ADAPTERS.setdefault(cls, TypeAdapter(cls))
    result: T = adapter.validate_python(data, context=context)
    return result


_ADAPTERS: dict[type[Any], TypeAdapter[Any]] = {}


@dataclasses.dataclass(frozen=True)
class Problem:
    """The first thing wrong in a config: its key path, the pydantic error type and the text."""

    keys: tuple[Key, ...]
    kind: str
    message: str

    @property
    def where(self) -> str:
        """The key path, dotted."""
        return ".".join(str(k) for k in self.keys)


def problem(exc: ValidationError, root: type[Any], phrase: Phrase) -> Problem:
    """The first error of `exc` (validating section `root`), with the text `phrase` gives."""
    err = exc.errors(include_url=False)[0]
    kind, loc = err["type"], tuple(err["loc"])
    ctx = err.get("ctx") or {}
    if kind == "invalid":
        keys, *_ = _walk(root, loc)
        return Problem((*keys, *ctx["at"]), kind, str(ctx["message"]))
    keys, owner, field, rest = _walk(root, loc)
    if kind == "unexpected_keyword_argument":
        return Problem(keys, kind, unknown_key(rest[0], keys_of(owner)))
    if kind in ("missing", "missing_argument"):
        return Problem(keys[:-1], kind, f"missing key {keys[-1]!r}")
    if kind in ("dataclass_type", "dict_type", "model_type"):
        kind = "mapping"
    return Problem(keys, kind, phrase(kind, err, field) or err["msg"])


def _walk(
    root: type[Any], loc: tuple[Key, ...]
) -> tuple[tuple[Key, ...], Any, Any, tuple[Key, ...]]:
    """Follow `loc` from section `root`: (the keys a user wrote, the section or type reached,
    the last field passed, the rest of loc: an unknown key or the tag of a union member)."""
    tp: Any = root
    keys: list[Key] = []
    field: FieldInfo | None = None
    for i, part in enumerate(loc):
        tp = _strip(tp)
        fields = getattr(tp, "__pydantic_fields__", None)
        origin = get_origin(tp)
        if fields is not None and part in fields:
            field, tp = fields[part], fields[part].annotation
            keys.append(part)
        elif origin is dict:
            tp = get_args(tp)[1]
            keys.append(part)
        elif origin in (tuple, list):  # an item of a list: the list's key names it
            tp = get_args(tp)[0]
        else:
            return tuple(keys), tp, field, loc[i:]
    return tuple(keys), tp, field, ()


def _strip(tp: Any) -> Any:
    """The type inside Annotated, and the section among the members of a union."""
    if get_origin(tp) is Annotated:
        return _strip(get_args(tp)[0])
    if get_origin(tp) in (Union, types.UnionType):
        sections = [a for a in get_args(tp) if hasattr(_strip(a), "__pydantic_fields__")]
        return _strip(sections[0]) if len(sections) == 1 else tp
    return tp


def type_name(tp: Any) -> str:
    """`float | None` for Annotated[float, Strict()] | None (a union's members, unwrapped)."""
    members = get_args(tp) if get_origin(tp) in (Union, types.UnionType) else (tp,)
    return " | ".join("None" if a is type(None) else _strip(a).__name__ for a in members)


__all__ = [
    "SECTION",
    "Problem",
    "invalid",
    "keys_of",
    "problem",
    "section",
    "type_name",
    "unknown_key",
    "validate",
]
