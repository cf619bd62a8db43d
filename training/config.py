"""Typed training config read from YAML: model, data, optim and trainer sections.

Unknown keys and wrong types are errors (ConfigError naming the file and the key), never silent
defaults. Channel counts and normalisation are not configured here: they come from the dataset.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from training.errors import ConfigError

Covariance = Literal["diag", "full"]
ProgressBar = Literal["tqdm", "rich", "none"]
_MAX_TIME = re.compile(r"^\d{2}:\d{2}:\d{2}:\d{2}$")


@dataclass(frozen=True)
class ModelConfig:
    """Bi-GRU MDN architecture; scale_floor / scale_ceiling bound every component std.

    Both in normalised units. scale_ceiling (None: unbounded) stops the head from explaining a
    disturbance away: velocities it never saw in training (a pull, a collision moving the arm)
    otherwise get a wide band, and a force far off the band scores as merely unlikely.
    """

    hidden_size: int = 48
    num_layers: int = 1
    num_components: int = 4
    covariance: Covariance = "diag"
    scale_floor: float = 1e-2
    dropout: float = 0.0
    scale_ceiling: float | None = None


@dataclass(frozen=True)
class DataConfig:
    """Which splits to read and how to batch them (samples in memory, batches gathered)."""

    train_split: str = "train"
    val_split: str = "val"
    batch_size: int = 256
    num_workers: int = 0
    window_step: int = 1  # keep every n-th window of the dataset (1 = all)
    normal_only: bool = True  # drop windows holding an abnormal-labelled sample
    use_command: bool = True  # feed the dataset's command channels (if any); false: velocity only


@dataclass(frozen=True)
class OptimConfig:
    """Adam with optional weight decay and gradient-norm clipping."""

    lr: float = 3e-3
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0


@dataclass(frozen=True)
class TrainerConfig:
    """Lightning Trainer settings; max_time is "DD:HH:MM:SS"; patience counts validation runs."""

    max_epochs: int = 30
    max_time: str | None = "00:00:03:00"
    patience: int = 4
    min_delta: float = 0.0
    seed: int = 0
    deterministic: bool = True
    strategy: str = "auto"
    devices: int | str = "auto"
    num_nodes: int = 1
    accelerator: str = "cpu"
    precision: str = "32-true"
    progress_bar: ProgressBar = "tqdm"
    log_every_n_steps: int = 50
    torch_threads: int | None = None
    limit_train_batches: float | int = 1.0


@dataclass(frozen=True)
class TrainConfig:
    """The whole training config file."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def to_json(self) -> dict[str, Any]:
        """Plain nested dict (for model.json and hyperparameters)."""
        return dataclasses.asdict(self)


def _check_value(value: Any, tp: Any, where: str) -> Any:
    """Return value if it matches type tp (int accepted for float); raise ConfigError otherwise."""
    origin = get_origin(tp)
    if origin is Literal:
        if value not in get_args(tp):
            allowed = ", ".join(repr(a) for a in get_args(tp))
            raise ConfigError(f"{where}: {value!r} is not one of {allowed}")
        return value
    if origin in (Union, types.UnionType):
        for option in _options(tp):  # int before float: a count stays a count
            try:
                return _check_value(value, option, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} has the wrong type (expected {tp})")
    if tp is type(None):
        if value is not None:
            raise ConfigError(f"{where}: expected null, got {value!r}")
        return None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config type {tp}")  # pragma: no cover


def _build(cls: type[Any], data: Any, where: str) -> Any:
    """Instantiate dataclass cls from a mapping, rejecting unknown keys."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        allowed = ", ".join(sorted(names))
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (allowed: {allowed})")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        tp = hints[key]
        sub = f"{where}.{key}"
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, sub)  # type: ignore[arg-type]
        else:
            kwargs[key] = _check_value(value, tp, sub)
    return cls(**kwargs)


def _validate(cfg: TrainConfig, where: str) -> None:
    """Range checks that types alone cannot express."""
    m, d, o, t = cfg.model, cfg.data, cfg.optim, cfg.trainer
    checks = [
        (m.hidden_size >= 1, "model.hidden_size must be >= 1"),
        (m.num_layers >= 1, "model.num_layers must be >= 1"),
        (m.num_components >= 1, "model.num_components must be >= 1"),
        (m.scale_floor > 0, "model.scale_floor must be > 0"),
        (
            m.scale_ceiling is None or m.scale_ceiling > m.scale_floor,
            "model.scale_ceiling must be > model.scale_floor",
        ),
        (0.0 <= m.dropout < 1.0, "model.dropout must be in [0, 1)"),
        (d.batch_size >= 1, "data.batch_size must be >= 1"),
        (d.num_workers >= 0, "data.num_workers must be >= 0"),
        (d.window_step >= 1, "data.window_step must be >= 1"),
        (o.lr > 0, "optim.lr must be > 0"),
        (o.weight_decay >= 0, "optim.weight_decay must be >= 0"),
        (o.grad_clip is None or o.grad_clip > 0, "optim.grad_clip must be > 0 or null"),
        (t.max_epochs >= 1, "trainer.max_epochs must be >= 1"),
        (
            t.max_time is None or bool(_MAX_TIME.match(t.max_time)),
            "trainer.max_time must look like DD:HH:MM:SS",
        ),
        (t.patience >= 1, "trainer.patience must be >= 1"),
        (t.min_delta >= 0, "trainer.min_delta must be >= 0"),
        (t.log_every_n_steps >= 1, "trainer.log_every_n_steps must be >= 1"),
        (
            t.limit_train_batches >= 1
            if isinstance(t.limit_train_batches, int)
            else 0 < t.limit_train_batches <= 1,
            "trainer.limit_train_batches must be a fraction in (0, 1] or a count >= 1",
        ),
        (t.num_nodes >= 1, "trainer.num_nodes must be >= 1"),
        (t.torch_threads is None or t.torch_threads >= 1, "trainer.torch_threads must be >= 1"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(f"{where}: {message}")


def config_from_dict(data: Any, where: str = "config") -> TrainConfig:
    """Build and validate a TrainConfig from a parsed YAML mapping."""
    cfg: TrainConfig = _build(TrainConfig, data, where)
    _validate(cfg, where)
    return cfg


def _dotted_keys() -> dict[str, Any]:
    """Every settable "section.field" of TrainConfig with its type."""
    keys: dict[str, Any] = {}
    for section, cls in get_type_hints(TrainConfig).items():
        for name, tp in get_type_hints(cls).items():
            keys[f"{section}.{name}"] = tp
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
            return _check_value(text, option, where)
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
