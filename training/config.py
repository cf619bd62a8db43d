"""Typed training config read from YAML: model, data, optim and trainer sections.

The sections are frozen pydantic dataclasses (`forcewatch.base.config_model`): unknown keys and
wrong types are errors (ConfigError naming the file and the key), never silent defaults.
Channel counts and normalisation are not configured here: they come from the dataset.
"""

from __future__ import annotations

import difflib
import re
import types
from collections.abc import Sequence
from dataclasses import asdict, field
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml
from pydantic import (
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

from forcewatch.base.config_model import invalid, problem, section, type_name, validate
from training.errors import ConfigError

Covariance = Literal["diag", "full"]
ProgressBar = Literal["tqdm", "rich", "none"]
Count = Annotated[StrictInt, Field(ge=1)]


@section
class ModelConfig:
    """Bi-GRU MDN architecture; scale_floor / scale_ceiling bound every component std.

    Both in normalised units. scale_ceiling (None: unbounded) stops the head from explaining a
    disturbance away: velocities it never saw in training (a pull, a collision moving the arm)
    otherwise get a wide band, and a force far off the band scores as merely unlikely.
    """

    hidden_size: Count = 48
    num_layers: Count = 1
    num_components: Count = 4
    covariance: Covariance = "diag"
    scale_floor: Annotated[StrictFloat, Field(gt=0)] = 1e-2
    dropout: StrictFloat = 0.0
    scale_ceiling: StrictFloat | None = None

    @field_validator("dropout")
    @classmethod
    def _fraction(cls, dropout: float) -> float:
        if not 0.0 <= dropout < 1.0:
            raise invalid("must be in [0, 1)")
        return dropout

    @model_validator(mode="after")
    def _ceiling(self) -> ModelConfig:
        if self.scale_ceiling is not None and not self.scale_ceiling > self.scale_floor:
            raise invalid("must be > model.scale_floor", "scale_ceiling")
        return self


@section
class DataConfig:
    """Which splits to read and how to batch them (samples in memory, batches gathered)."""

    train_split: StrictStr = "train"
    val_split: StrictStr = "val"
    batch_size: Count = 256
    num_workers: Annotated[StrictInt, Field(ge=0)] = 0
    window_step: Count = 1  # keep every n-th window of the dataset (1 = all)
    normal_only: StrictBool = True  # drop windows holding an abnormal-labelled sample
    use_command: StrictBool = True  # feed the dataset's command channels (if any); false: not


@section
class OptimConfig:
    """Adam with optional weight decay and gradient-norm clipping."""

    lr: Annotated[StrictFloat, Field(gt=0)] = 3e-3
    weight_decay: Annotated[StrictFloat, Field(ge=0)] = 0.0
    grad_clip: StrictFloat | None = 1.0

    @field_validator("grad_clip")
    @classmethod
    def _clip(cls, clip: float | None) -> float | None:
        if clip is not None and not clip > 0:
            raise invalid("must be > 0 or null")
        return clip


@section
class TrainerConfig:
    """Lightning Trainer settings; max_time is "DD:HH:MM:SS"; patience counts validation runs."""

    max_epochs: Count = 30
    max_time: Annotated[StrictStr, Field(pattern=r"^\d{2}:\d{2}:\d{2}:\d{2}$")] | None = (
        "00:00:03:00"
    )
    patience: Count = 4
    min_delta: Annotated[StrictFloat, Field(ge=0)] = 0.0
    seed: StrictInt = 0
    deterministic: StrictBool = True
    strategy: StrictStr = "auto"
    devices: StrictInt | StrictStr = "auto"
    num_nodes: Count = 1
    accelerator: StrictStr = "cpu"
    precision: StrictStr = "32-true"
    progress_bar: ProgressBar = "tqdm"
    log_every_n_steps: Count = 50
    torch_threads: Count | None = None
    limit_train_batches: StrictFloat | StrictInt = 1.0

    @field_validator("limit_train_batches")
    @classmethod
    def _limit(cls, limit: float) -> float:
        if not (limit >= 1 if isinstance(limit, int) else 0 < limit <= 1):
            raise invalid("must be a fraction in (0, 1] or a count >= 1")
        return limit


@section
class TrainConfig:
    """The whole training config file."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    @field_validator("model", "data", "optim", "trainer", mode="before")
    @classmethod
    def _empty(cls, value: Any) -> Any:
        return {} if value is None else value  # an empty section: its defaults

    def to_json(self) -> dict[str, Any]:
        """Plain nested dict (for model.json and hyperparameters)."""
        return asdict(self)


_TYPES = {
    "int_type": "expected an integer",
    "float_type": "expected a number",
    "bool_type": "expected true/false",
    "string_type": "expected a string",
    "mapping": "expected a mapping",
}
_VALUES = ("invalid", "greater_than", "greater_than_equal", "string_pattern_mismatch")
"""Error types of a value of the right type that is out of range: `where must be ...`."""


def _phrase(kind: str, err: ErrorDetails, info: FieldInfo | None) -> str | None:
    """What is wrong, in the words of the config errors (`expected ..., got ...`)."""
    tp, value = info.annotation if info is not None else None, err.get("input")
    if kind == "mapping":
        return f"expected a mapping, got {type(value).__name__}"
    if kind == "greater_than":
        return "must be > 0"
    if kind == "greater_than_equal":
        return f"must be >= {err.get('ctx', {}).get('ge', 0):g}"
    if kind == "string_pattern_mismatch":
        return "must look like DD:HH:MM:SS"
    if get_origin(tp) in (Union, types.UnionType):
        return f"{value!r} has the wrong type (expected {type_name(tp)})"
    if kind == "literal_error":
        return f"{value!r} is not one of {', '.join(repr(a) for a in get_args(tp))}"
    return f"{_TYPES[kind]}, got {value!r}" if kind in _TYPES else None


def config_from_dict(data: Any, where: str = "config") -> TrainConfig:
    """Build and validate a TrainConfig from a parsed YAML mapping."""
    try:
        return validate(TrainConfig, {} if data is None else data)
    except ValidationError as exc:
        p = problem(exc, TrainConfig, _phrase)
    if p.kind in _VALUES:
        raise ConfigError(f"{where}: {p.where} {p.message}") from None
    raise ConfigError(f"{where}: {p.where + ': ' if p.keys else ''}{p.message}") from None


def _dotted_keys() -> dict[str, Any]:
    """Every settable "section.field" of TrainConfig with its type."""
    keys: dict[str, Any] = {}
    for section_name, cls in get_type_hints(TrainConfig).items():
        for name, tp in get_type_hints(cls).items():
            keys[f"{section_name}.{name}"] = tp
    return keys


_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")
_NULL = ("null", "none", "~")


def _options(tp: Any) -> list[Any]:
    """The member types of tp, None first, then bool, int, float, str (so "2" is an int)."""
    members = list(get_args(tp)) if get_origin(tp) in (Union, types.UnionType) else [tp]
    rank = {type(None): 0, bool: 1, int: 2, float: 3, str: 4}
    return sorted(members, key=lambda t: rank.get(t, 5))


def _coerce(text: str, tp: Any, where: str) -> Any:
    """Convert the text of a --set value to type tp; ConfigError when it is no such value."""
    low = text.strip().lower()
    for option in _options(tp):
        if option is type(None) and low in _NULL:
            return None
        if option is bool and low in (*_TRUE, *_FALSE):
            return low in _TRUE
        if option is int and re.fullmatch(r"[+-]?\d+", low):
            return int(low)
        if option is float:
            try:
                return float(low)
            except ValueError:
                pass
        if option is str:
            return text
        if get_origin(option) is Literal:
            if text in get_args(option):
                return text
            allowed = ", ".join(repr(a) for a in get_args(option))
            raise ConfigError(f"{where}: {text!r} is not one of {allowed}")
    raise ConfigError(f"{where}: {text!r} is not a valid value (expected {_type_name(tp)})")


def _type_name(tp: Any) -> str:
    names = {bool: "true/false", int: "an integer", float: "a number", str: "a string"}
    parts = []
    for option in _options(tp):
        if option is type(None):
            parts.append("null")
        elif get_origin(option) is Literal:
            parts.append("one of " + ", ".join(repr(a) for a in get_args(option)))
        else:
            parts.append(names.get(option, str(option)))
    return " or ".join(parts)


def apply_overrides(data: Any, overrides: Sequence[str]) -> dict[str, Any]:
    """Return a copy of the parsed YAML mapping with `section.field=value` overrides applied.

    Values are converted to the field's type; an unknown key is a ConfigError that suggests
    close ones, a value of the wrong type a ConfigError naming the key.
    """
    merged: dict[str, Any] = {
        k: dict(v) if isinstance(v, dict) else v for k, v in (data or {}).items()
    }
    keys = _dotted_keys()
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        if key not in keys:
            close = difflib.get_close_matches(key, keys, n=3, cutoff=0.8)
            hint = f" (did you mean {' or '.join(close)}?)" if close else ""
            raise ConfigError(f"--set {key}: unknown key{hint}")
        section, name = key.split(".", 1)
        value = _coerce(text, keys[key], f"--set {key}")
        target = merged.setdefault(section, {})
        if not isinstance(target, dict):
            raise ConfigError(f"config: {section}: expected a mapping, got {type(target).__name__}")
        target[name] = value
    return merged


def load_config(path: Path, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a training config YAML file, then apply `--set` overrides (`apply_overrides`).

    ConfigError names the file or the --set key and the offending value.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if overrides:
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(data).__name__}")
        data = apply_overrides(data, overrides)
    return config_from_dict(data, str(path))
