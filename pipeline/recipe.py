"""Dataset recipes: which files, which topic/field is which channel, rate, window and split.

A recipe is a YAML file (`datasets/*.yaml`, described in `datasets/README.md`) validated into
typed, frozen sections (`forcewatch.base.config_model`). Unknown keys are errors naming the key
and the file, never silent defaults. `Recipe.hash` is the sha256 of the parsed recipe's
canonical JSON, so edits to comments or key order do not invalidate caches but every setting
that changes the output does.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal, cast, get_args, get_origin

import yaml
from pydantic import (
    AfterValidator,
    BeforeValidator,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

from forcewatch.base.config_model import invalid, keys_of, problem, section, unknown_key, validate
from pipeline.errors import RecipeError
from pipeline.readers.layout import DEFAULT_LAYOUT, SEPARATOR_WORDS, TableLayout

Format = Literal["auto", "mcap", "ros1", "ros2", "csv", "parquet"]
FORMATS = get_args(Format)
_STEM = re.compile(r"\{stem(?:/([^/{}]*)/([^/{}]*))?\}")
StampMode = Literal["header", "log"]

# Channel groups of a recipe: name -> (number of fields, canonical channel names).
VECTOR_CHANNELS: dict[str, tuple[str, ...]] = {
    "force": ("force.x", "force.y", "force.z"),
    "torque": ("torque.x", "torque.y", "torque.z"),
    "lin_vel": ("lin_vel.x", "lin_vel.y", "lin_vel.z"),
    "ang_vel": ("ang_vel.x", "ang_vel.y", "ang_vel.z"),
    "position": ("pos.x", "pos.y", "pos.z"),
}
ORIENTATION_KINDS = {"quat_wxyz": 4, "quat_xyzw": 4, "euler_xyz": 3}
# Scalar channels a recipe may add (pipeline.schema EXTRA); integer ones are held, not blended.
EXTRA_CHANNELS: dict[str, str] = {
    "target_force.z": "linear",
    "height_over_path": "linear",
    "stiffness_scale": "linear",
    "mode": "hold",
    "abnormal_score": "linear",
}
_POSE = ("position", "orientation")

StampUnit = Literal["s", "ms", "us", "ns", "index"]
STAMP_UNITS = get_args(StampUnit)
"""Units of a stamp column; `index` is a sample counter and needs the stamp's `rate_hz`."""

# Value types: a float field takes an int too (stored as float); the errors are `_phrase`d.
Positive = Annotated[StrictFloat, Field(gt=0)]
Fraction = Annotated[StrictFloat, Field(ge=0.0, le=1.0)]
NonNegative = Annotated[StrictFloat, Field(ge=0.0)]


def _column(value: Any) -> Any:
    """A table column: a name, or a 0-based index (an int) for a table without header."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return str(value)
    return value


def _field_list(value: Any) -> Any:
    """Field paths (or table columns, names or 0-based indices)."""
    if not isinstance(value, list | tuple) or not all(
        isinstance(f, str) or (isinstance(f, int) and not isinstance(f, bool)) for f in value
    ):
        raise invalid("must be a list of field names")
    return value


def _names(value: Any) -> Any:
    """A list of strings (channel names)."""
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise invalid(f"must be a list of channel names, got {value!r}")
    return value


def _no_null(message: str) -> BeforeValidator:
    """For a key a recipe may leave out but not give as null (refused with `message`)."""

    def check(value: Any, info: ValidationInfo) -> Any:
        if value is None and info.context is not None:
            raise invalid(message)
        return value

    return BeforeValidator(check)


Column = Annotated[StrictStr, BeforeValidator(_column)]
Fields = Annotated[tuple[Column, ...], BeforeValidator(_field_list)]
Names = Annotated[tuple[str, ...], BeforeValidator(_names)]
OptStr = Annotated[StrictStr | None, _no_null("must be a string, got None")]
OptRate = Annotated[Positive | None, _no_null("must be a number, got None")]


_TEXTS = {
    "float_type": "must be a number",
    "int_type": "must be an integer",
    "string_type": "must be a string",
    "literal_error": "must be a string",  # of a value that is no string
    "bool_type": "must be true or false",
    "greater_than": "must be > 0",
}


def _phrase(kind: str, err: ErrorDetails, info: FieldInfo | None) -> str | None:
    """What is wrong, in the words of the recipe errors (`must be ..., got ...`)."""
    value, tp = err.get("input"), info.annotation if info else None
    got = f", got {value!r}"
    if kind == "mapping":
        return f"must be a mapping, got {type(value).__name__}"
    if kind == "literal_error" and isinstance(value, str):
        literal = next(a for a in (tp, *get_args(tp)) if get_origin(a) is Literal)
        return f"must be one of {', '.join(get_args(literal))}{got}"
    if kind in ("greater_than_equal", "less_than_equal") and info:
        bound = {k: getattr(m, k) for m in info.metadata for k in ("ge", "le") if hasattr(m, k)}
        if tp is int:
            return f"must be >= {bound['ge']}{got}"
        return f"must be in [{bound.get('ge')}, {bound.get('le')}]{got}"
    return _TEXTS[kind] + got if kind in _TEXTS else None


def _parse(cls: type[Any], value: Any, context: Any, *at: str) -> Any:
    """Validate `value` as section `cls` inside a validator, its errors keyed below `at`."""
    try:
        return validate(cls, value, context)
    except ValidationError as exc:
        p = problem(exc, cls, _phrase)
        raise invalid(p.message, *at, *p.keys) from None


@section
class ColumnStamp:
    """Stamps of a table: one `column` or `secs` + `nsecs` columns.

    unit: one of STAMP_UNITS for `column`; None infers it (float: s; int: ns, or the unit in which
    the first stamp is a date in 2000-2100 at a plausible rate). rate_hz: samples per second of
    an `index` column. In a recipe, `field` (of a message) is another name of `column`.
    """

    secs: OptStr = None
    nsecs: OptStr = None
    column: Annotated[Column | None, _no_null("must be a string, got None")] = None
    unit: Annotated[StampUnit | None, _no_null("must be a string, got None")] = None
    rate_hz: OptRate = None
    __keys__ = ("field",)  # a message field: the same as a column of a table

    @model_validator(mode="before")
    @classmethod
    def _layout(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        if "field" in data and "column" not in data:
            data = {("column" if k == "field" else k): v for k, v in data.items()}
        if not set(data) <= set(keys_of(cls)):
            return data  # unknown keys: refused as such
        if "field" in data:
            raise invalid("give either field (messages) or column (tables)")
        if "column" in data and ("secs" in data or "nsecs" in data):
            raise invalid("give either column or secs+nsecs, not both")
        if "column" not in data and ("unit" in data or "rate_hz" in data):
            raise invalid("secs + nsecs stamps have no unit or rate_hz")
        if "column" not in data and ("secs" not in data or "nsecs" not in data):
            raise invalid("needs column, or both secs and nsecs")
        return data

    @model_validator(mode="after")
    def _index_rate(self) -> ColumnStamp:
        if (self.unit == "index") != (self.rate_hz is not None):
            raise invalid("unit index needs rate_hz (and rate_hz needs unit index)")
        return self

    def reader_arg(self) -> str:
        """The `stamp` argument of `LogReader.read_fields` for this stamp."""
        if self.column is None:
            return f"secs+nsecs:{self.secs},{self.nsecs}"
        if self.unit is None:
            return self.column
        rate = f"@{self.rate_hz!r}" if self.rate_hz is not None else ""
        return f"unit={self.unit}{rate}:{self.column}"


Stamp = StampMode | ColumnStamp


def _stamp(value: Any, info: ValidationInfo) -> Any:
    """A stamp mode (header, log) or a ColumnStamp mapping."""
    if isinstance(value, dict):
        return _parse(ColumnStamp, value, info.context)
    if isinstance(value, str) and value not in get_args(StampMode):
        raise invalid(f"must be one of header, log, got {value!r}")
    if isinstance(value, str | ColumnStamp) or (value is None and info.context is None):
        return value
    raise invalid(f"must be a mapping, got {type(value).__name__}")


StampField = Annotated[Stamp | None, BeforeValidator(_stamp)]


@section
class ChannelSpec:
    """Where one vector channel comes from: topic ("" for tables), fields and frame."""

    topic: StrictStr
    fields: Fields
    frame: Literal["tool", "world"] = "tool"
    stamp: StampField = None  # None: the recipe's default stamp
    kind: str = "vector"  # orientation: quat_wxyz | quat_xyzw | euler_xyz; extras: linear | hold
    rate_hz: OptRate = None  # expected source rate, checked against the rate tolerance
    file: OptStr = None  # another file of the episode, beside the source (see companion)

    @model_validator(mode="after")
    def _fields_and_stamp(self) -> ChannelSpec:
        expected = ORIENTATION_KINDS.get(self.kind, 1 if self.kind in ("linear", "hold") else 3)
        if len(self.fields) != expected:
            raise invalid(f"needs {expected} fields, got {len(self.fields)}", "fields")
        if self.topic == "" and not isinstance(self.stamp, ColumnStamp):
            raise invalid(
                'a table channel (topic "") needs a stamp '
                "mapping: {column: ...} or {secs: ..., nsecs: ...}",
                "stamp",
            )
        return self

    def companion(self, source: Path) -> Path | None:
        """The file this channel is read from instead of `source` (None: the source itself).

        `file` is relative to the source's folder; `{stem}` is the source's stem and
        `{stem/a/b}` that stem with `a` replaced by `b` (trial1_force -> trial1_vel).
        """
        if self.file is None:
            return None

        def stem(match: re.Match[str]) -> str:
            if match.group(1) is None:
                return source.stem
            return source.stem.replace(match.group(1), match.group(2))

        return source.parent / _STEM.sub(stem, self.file)


@section
class _Extra:
    """An `extras` entry as a recipe writes it: one field, interpolated linearly or held."""

    field: Column
    topic: StrictStr = ""
    stamp: StampField = None
    interpolation: Annotated[
        Literal["linear", "hold"] | None, _no_null("must be a string, got None")
    ] = None  # None: EXTRA_CHANNELS's
    rate_hz: OptRate = None
    file: OptStr = None


@section
class EventSpec:
    """Ground-truth events: a JSON `topic` (kind, start_ns, end_ns per message), or, for tables,
    a numeric `label_column` whose runs of 1 become "abnormal" events (stamped like force)."""

    topic: OptStr = None
    label_column: OptStr = None

    @model_validator(mode="before")
    @classmethod
    def _one_source(cls, data: Any) -> Any:
        if isinstance(data, dict) and set(data) <= set(keys_of(cls)) and len(data) != 1:
            raise invalid("needs exactly one of 'topic' or 'label_column'")
        return data


@section
class WindowSpec:
    """Window length L (samples at the dataset rate) and stride between window starts."""

    L: Annotated[StrictInt, Field(ge=2)] = 20
    stride: Annotated[StrictInt, Field(ge=1)] = 1


@section
class SplitSpec:
    """Episode-level split: fractions per split, shuffled with `seed`.

    chunk_s: when set, episodes longer than this are cut into pieces of chunk_s seconds before
    splitting, so that one long recording can still give train/val/test episodes.
    """

    seed: Annotated[StrictInt, Field(ge=0)] = 0
    train: Fraction = 0.8
    val: Fraction = 0.1
    test: Fraction = 0.1
    chunk_s: Positive | None = None

    @model_validator(mode="after")
    def _sum_to_one(self) -> SplitSpec:
        total = sum(self.fractions().values())
        if abs(total - 1.0) > 1e-6:
            raise invalid(f"train + val + test must be 1, got {total:g}")
        if self.train <= 0:
            raise invalid("must be > 0", "train")
        return self

    def fractions(self) -> dict[str, float]:
        """Split name -> fraction, in the order train, val, test."""
        return {"train": self.train, "val": self.val, "test": self.test}


@section
class QualitySpec:
    """Tolerances of the validation step (see `pipeline.quality`)."""

    gap_tolerance_s: Positive = 0.05
    rate_tolerance: Fraction = 0.25
    duplicates: Literal["drop", "error"] = "drop"
    out_of_order: Literal["error", "reorder"] = "error"
    reorder_window_s: NonNegative = 0.05
    min_segment_s: NonNegative = 0.5
    allow_constant: Names = ()  # required channels that may be constant (all zero)


@section
class VelocitySpec:
    """Where the tool velocity comes from and how it is differentiated from poses.

    source: "twist" (lin_vel/ang_vel channels), "pose" (derived), "auto" (twist if mapped).
    savgol_window_s: window [s], so that a derivative on another grid spans the same time
    (`savgol_samples`); savgol_order: polynomial order.
    """

    source: Literal["auto", "twist", "pose"] = "auto"
    savgol_window_s: Positive = 0.09
    savgol_order: Annotated[StrictInt, Field(ge=1)] = 2
    __keys__ = ("savgol_window",)  # a count of samples, refused with a hint by Recipe

    def savgol_samples(self, rate_hz: float) -> int:
        """Odd window in samples on a grid at rate_hz: 2 floor(w rate / 2) + 1 (9 at 100 Hz for
        0.09 s, 19 at 200 Hz)."""
        return 2 * math.floor(self.savgol_window_s * rate_hz / 2.0 + 1e-9) + 1


@section
class AntiAliasSpec:
    """The low-pass before decimation: a linear-phase Kaiser FIR (cutoff relative to output
    Nyquist), or the mean of the samples in each grid period.

    method: "kaiser" (zero-phase FIR; its half-length is future the runtime cannot have: about
    90 ms at 1 kHz -> 100 Hz), or "mean" (bins [kP - P/2, kP + P/2), exactly what the detector
    runtime does with a faster feed, so the deployed and the training inputs are the same).
    """

    cutoff: Annotated[StrictFloat, Field(ge=0.05, le=1.0)] = 0.8
    transition: Annotated[StrictFloat, Field(ge=0.01, le=1.0)] = 0.4
    attenuation_db: Annotated[StrictFloat, Field(ge=20.0, le=120.0)] = 60.0
    # filter only when the source is this many times faster than the rate
    min_ratio: Annotated[StrictFloat, Field(ge=1.0)] = 1.5
    method: Literal["kaiser", "mean"] = "kaiser"


@section
class _Table:
    """The `table` section (a TableLayout, see pipeline.readers.layout), checked."""

    separator: OptStr = None
    header: StrictBool = True
    names: Annotated[Fields | None, _no_null("must be a list of field names")] = None
    comment: OptStr = None
    skip_rows: Annotated[StrictInt, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _characters(self) -> _Table:
        sep, names, comment = self.separator, self.names, self.comment
        if sep is not None and len(sep) != 1 and sep not in SEPARATOR_WORDS:
            raise invalid(f"must be one character, tab or whitespace, got {sep!r}", "separator")
        if names is not None and (not names or len(set(names)) != len(names)):
            raise invalid("must be a non-empty list of distinct names", "names")
        if comment is not None and len(comment) != 1:
            raise invalid(f"must be one character, got {comment!r}", "comment")
        return self


def _table(value: Any, info: ValidationInfo) -> Any:
    if not isinstance(value, dict):
        return value
    return TableLayout(**asdict(_parse(_Table, value, info.context)))


def _typestore(value: str | None) -> str | None:
    """A rosbags type store name (rosbags.typesys.Stores, e.g. ros2_foxy), or None."""
    if value is None:
        return None
    from rosbags.typesys import Stores

    names = tuple(s.value for s in Stores if s is not Stores.EMPTY)
    if value not in names:
        raise invalid(f"must be one of {', '.join(names)}, got {value!r}")
    return value


@section
class Recipe:
    """A parsed dataset recipe; `path` is the recipe file, `root` the folder globs are tried in."""

    path: Annotated[Path, Field(exclude=True)]  # not a key of the file: load_recipe gives it
    name: StrictStr
    sources: tuple[str, ...]
    channels: dict[str, ChannelSpec]
    format: Format = "auto"
    stamp: StampMode = "header"
    rate_hz: Positive = 100.0
    window: WindowSpec = field(default_factory=WindowSpec)
    split: SplitSpec = field(default_factory=SplitSpec)
    quality: QualitySpec = field(default_factory=QualitySpec)
    velocity: VelocitySpec = field(default_factory=VelocitySpec)
    anti_alias: AntiAliasSpec = field(default_factory=AntiAliasSpec)
    events: EventSpec | None = None
    description: StrictStr = ""
    extras: dict[str, ChannelSpec] = field(default_factory=dict)
    command: tuple[str, ...] = ()  # extras that become the model's conditioning input
    # rosbags store for bag types without a stored definition
    typestore: Annotated[StrictStr | None, AfterValidator(_typestore)] = None
    # how text tables are split (None: comma CSV, header)
    table: Annotated[TableLayout | None, BeforeValidator(_table)] = None

    @model_validator(mode="before")
    @classmethod
    def _from_file(cls, data: Any, info: ValidationInfo) -> Any:
        """The recipe file's mapping: its path and name (from load_recipe's context)."""
        if not isinstance(data, dict) or info.context is None:
            return data
        path: Path = info.context["path"]
        if "path" in data:
            raise invalid(unknown_key("path", keys_of(cls)))
        velocity, rate = data.get("velocity"), data.get("rate_hz", 100.0)
        number = isinstance(rate, int | float) and not isinstance(rate, bool) and rate > 0
        if number and isinstance(velocity, dict) and "savgol_window" in velocity:
            n, hint = velocity["savgol_window"], ""  # samples: another span at each rate
            if isinstance(n, int) and not isinstance(n, bool):
                hint = f" ({n} samples at {rate:g} Hz = {n / rate:g})"
            raise invalid(
                "is no longer read (it counted samples); give velocity.savgol_window_s in "
                f"seconds instead{hint}",
                "velocity",
                "savgol_window",
            )
        return {"path": path, "name": path.stem, **data}

    @field_validator("sources", mode="before")
    @classmethod
    def _sources(cls, value: Any) -> Any:
        value = [value] if isinstance(value, str) else value
        if isinstance(value, list | tuple) and value and all(isinstance(s, str) for s in value):
            return value
        raise invalid("must be a non-empty list of paths or globs")

    @field_validator("channels", mode="before")
    @classmethod
    def _channel_defaults(cls, value: Any) -> Any:
        """Kinds and frames the recipe leaves out; `kind` is for orientation only."""
        if not isinstance(value, dict):
            return value
        out = {}
        for name, raw in value.items():
            if name not in (*VECTOR_CHANNELS, "orientation"):
                raise invalid(unknown_key(name, (*VECTOR_CHANNELS, "orientation")))
            if isinstance(raw, dict) and set(raw) <= set(keys_of(ChannelSpec)):
                if name != "orientation" and "kind" in raw:
                    raise invalid("unknown key 'kind' (only orientation has a kind)", name)
                kind = raw.get("kind", "quat_wxyz") if name == "orientation" else "vector"
                if not isinstance(kind, str):
                    raise invalid(f"must be a string, got {kind!r}", name, "kind")
                if name == "orientation" and kind not in ORIENTATION_KINDS:
                    choices = ", ".join(ORIENTATION_KINDS)
                    raise invalid(f"must be one of {choices}, got {kind!r}", name, "kind")
                frame = "world" if name in _POSE else "tool"
                raw = {"topic": "", "frame": frame, **raw, "kind": kind}
            out[name] = raw
        return out

    @field_validator("extras", mode="before")
    @classmethod
    def _extras(cls, value: Any, info: ValidationInfo) -> Any:
        """`extras` entries as ChannelSpecs (one field; `interpolation` is their kind)."""
        if value is None:
            return {}
        if not isinstance(value, dict):
            return value
        out = {}
        for name, raw in value.items():
            if name not in EXTRA_CHANNELS:
                raise invalid(unknown_key(name, EXTRA_CHANNELS))
            if not isinstance(raw, ChannelSpec):
                e = _parse(_Extra, raw, info.context, name)
                kind = e.interpolation or EXTRA_CHANNELS[name]
                spec = {"topic": e.topic, "fields": [e.field], "stamp": e.stamp, "kind": kind}
                spec |= {"rate_hz": e.rate_hz, "file": e.file}
                raw = _parse(ChannelSpec, spec, None, name)
            out[name] = raw
        return out

    @field_validator("command", mode="before")
    @classmethod
    def _command(cls, value: Any) -> Any:
        if value is None:
            return ()
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise invalid(f"must be a list of extras channel names, got {value!r}")
        return value

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo) -> Recipe:
        """Settings that depend on each other, checked when a file is read (`_consistent`)."""
        return _consistent(self) if info.context is not None else self

    @property
    def layout(self) -> TableLayout:
        """The text-table layout of the sources (the default when the recipe gives none)."""
        return self.table or DEFAULT_LAYOUT

    @property
    def period_ns(self) -> int:
        """Sample period of the dataset grid in nanoseconds."""
        return round(1e9 / self.rate_hz)

    def velocity_source(self) -> Literal["twist", "pose"]:
        """ "twist" when lin_vel/ang_vel are mapped (or asked for), else "pose"."""
        if self.velocity.source != "auto":
            return self.velocity.source
        return "twist" if "lin_vel" in self.channels else "pose"

    def to_json(self) -> dict[str, Any]:
        """Every setting as plain JSON (without the recipe's own path)."""
        data = asdict(self)
        data.pop("path")
        if not data["command"]:  # absent when none, so recipes without it keep their hash
            data.pop("command")
        if not data["quality"]["allow_constant"]:  # likewise keys added later, when unset
            data["quality"].pop("allow_constant")
        if data["table"] is None:
            data.pop("table")
        for group in ("channels", "extras"):
            for spec in data[group].values():
                if spec["file"] is None:
                    spec.pop("file")
                stamp = spec["stamp"]
                for key in ("unit", "rate_hz"):
                    if isinstance(stamp, dict) and stamp[key] is None:
                        stamp.pop(key)
        if data["typestore"] is None:  # likewise
            data.pop("typestore")
        if data["anti_alias"]["method"] == "kaiser":  # likewise
            data["anti_alias"].pop("method")
        return cast(dict[str, Any], json.loads(json.dumps(data, default=str)))

    @property
    def hash(self) -> str:
        """sha256 of the canonical JSON of every setting."""
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def ingest_hash(self) -> str:
        """sha256 of the settings that decide a canonical episode (not sources, split, stride,
        command).

        Caches of ingested files are keyed by it, so editing the split reuses them.
        """
        data = self.to_json()
        for key in ("name", "description", "sources", "split"):
            data.pop(key)
        data.pop("command", None)  # chooses dataset arrays from ingested extras
        data["window"].pop("stride")
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def savgol_window(self) -> int:
        """The Savitzky-Golay window in samples at the recipe's rate."""
        return self.velocity.savgol_samples(self.rate_hz)

    def with_rate(self, rate_hz: float) -> Recipe:
        """The same recipe at another dataset rate."""
        return replace(self, rate_hz=float(rate_hz))

    def resolve_sources(self, repo_root: Path | None = None) -> list[Path]:
        """Source files, sorted: each entry is tried relative to the recipe, then the repo root.

        Raises RecipeError when an entry matches no file, naming the entry and both folders.
        """
        roots = [self.path.parent]
        root = repo_root if repo_root is not None else find_repo_root(self.path)
        if root is not None and root not in roots:
            roots.append(root)
        found: set[Path] = set()
        for entry in self.sources:
            matches: list[Path] = []
            pattern = Path(entry).expanduser()
            bases = [Path(pattern.anchor)] if pattern.is_absolute() else roots
            for base in bases:
                rel = str(pattern.relative_to(pattern.anchor)) if pattern.is_absolute() else entry
                matches = sorted(base.glob(rel))
                if matches:
                    break
            if not matches:
                where = " or ".join(str(r) for r in roots)
                raise RecipeError(
                    f"{self.path}: sources entry {entry!r} matches no file (looked in {where})"
                )
            found.update(p.resolve() for p in matches)
        return sorted(found)


def find_repo_root(start: Path) -> Path | None:
    """The nearest folder at or above `start` that holds pyproject.toml, or the working folder."""
    for parent in [start.resolve(), *start.resolve().parents]:
        if (parent / "pyproject.toml").is_file():
            return parent
    cwd = Path.cwd()
    return cwd if (cwd / "pyproject.toml").is_file() else None


def _consistent(r: Recipe) -> Recipe:
    """Checks across sections; invalid() keyed from the recipe's top."""
    for name in r.command:
        if name not in r.extras:
            mapped = ", ".join(sorted(r.extras)) or "none"
            raise invalid(f"{name!r} is not mapped in extras (mapped: {mapped})", "command")
    if len(set(r.command)) != len(r.command):
        raise invalid(f"lists a channel twice: {list(r.command)!r}", "command")
    v = r.velocity
    window, need = v.savgol_samples(r.rate_hz), max(v.savgol_order + 1, 3)
    if window < need:
        raise invalid(
            f"{v.savgol_window_s:g} s is {window} samples at {r.rate_hz:g} Hz; order "
            f"{v.savgol_order} needs at least {need} (give at least {need / r.rate_hz:g} s)",
            "velocity",
            "savgol_window_s",
        )
    for name in _POSE:
        if name in r.channels and r.channels[name].frame != "world":
            raise invalid("a pose must be given in the world frame", "channels", name, "frame")
    if "force" not in r.channels:
        raise invalid("missing channel 'force'", "channels")
    for name in r.quality.allow_constant:
        if name not in r.channels:
            mapped = ", ".join(sorted(r.channels))
            raise invalid(
                f"{name!r} is not a mapped channel ({mapped})", "quality", "allow_constant"
            )
    twist = [c in r.channels for c in ("lin_vel", "ang_vel")]
    if any(twist) and not all(twist):
        raise invalid("lin_vel and ang_vel must be mapped together", "channels")
    pose = [c in r.channels for c in _POSE]
    if any(pose) and not all(pose):
        raise invalid("position and orientation must be mapped together", "channels")
    source = r.velocity_source()
    if source == "twist" and not all(twist):
        raise invalid("is twist but lin_vel/ang_vel are not mapped", "velocity", "source")
    if source == "pose" and not all(pose):
        raise invalid(
            "no twist mapped and no pose to derive velocity from "
            "(map lin_vel+ang_vel or position+orientation)",
            "channels",
        )
    for name, ch in r.channels.items():
        if ch.frame == "world" and name not in _POSE and not all(pose):
            raise invalid(
                "is world but no pose is mapped to rotate it into the tool frame",
                "channels",
                name,
                "frame",
            )
    return r


def load_recipe(path: str | Path) -> Recipe:
    """Parse a recipe YAML file; RecipeError names the file and the key for any problem."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise RecipeError(f"{p}: recipe file not found") from None
    except OSError as exc:
        raise RecipeError(f"{p}: cannot read recipe ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise RecipeError(f"{p}: not valid YAML{line}") from None
    if data is None:
        raise RecipeError(f"{p}: recipe is empty")
    try:
        return validate(Recipe, data, context={"path": p.resolve()})
    except ValidationError as exc:
        err = problem(exc, Recipe, _phrase)
        raise RecipeError(f"{p.resolve()}: {err.where or 'recipe'}: {err.message}") from None


__all__ = [
    "EXTRA_CHANNELS",
    "STAMP_UNITS",
    "AntiAliasSpec",
    "ChannelSpec",
    "ColumnStamp",
    "EventSpec",
    "QualitySpec",
    "Recipe",
    "SplitSpec",
    "VelocitySpec",
    "WindowSpec",
    "find_repo_root",
    "load_recipe",
]
