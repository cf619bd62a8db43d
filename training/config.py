"""Typed training config read from YAML: model, data, optim and trainer sections.

Unknown keys and wrong types are errors (ConfigError naming the file and the key), never silent
defaults. Channel counts and normalisation are not configured here: they come from the dataset.
"""

from __future__ import annotations

import dataclasses
import re
import types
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
        for option in get_args(tp):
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


def load_config(path: Path) -> TrainConfig:
    """Read a training config YAML file; ConfigError names the file and the offending key."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    return config_from_dict(data, str(path))
