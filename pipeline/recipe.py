"""Dataset recipes: which files, which topic/field is which channel, rate, window and split.

A recipe is a YAML file (`datasets/*.yaml`, described in `datasets/README.md`) parsed into typed,
frozen dataclasses. Unknown keys are errors naming the key and the file, never silent defaults.
`Recipe.hash` is the sha256 of the parsed recipe's canonical JSON, so edits to comments or key
order do not invalidate caches but every setting that changes the output does.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import yaml

from pipeline.errors import RecipeError
from pipeline.readers.layout import DEFAULT_LAYOUT, SEPARATOR_WORDS, TableLayout

FORMATS = ("auto", "mcap", "ros1", "ros2", "csv", "parquet")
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


STAMP_UNITS = ("s", "ms", "us", "ns", "index")
"""Units of a stamp column; `index` is a sample counter and needs the stamp's `rate_hz`."""


@dataclass(frozen=True)
class ColumnStamp:
    """Stamps of a table: one `column` or `secs` + `nsecs` columns.

    unit: one of STAMP_UNITS for `column`; None infers it (float: s; int: ns, or the unit in which
    the first stamp is a date in 2000-2100 at a plausible rate). rate_hz: samples per second of
    an `index` column.
    """

    secs: str | None = None
    nsecs: str | None = None
    column: str | None = None
    unit: str | None = None
    rate_hz: float | None = None

    def reader_arg(self) -> str:
        """The `stamp` argument of `LogReader.read_fields` for this stamp."""
        if self.column is None:
            return f"secs+nsecs:{self.secs},{self.nsecs}"
        if self.unit is None:
            return self.column
        rate = f"@{self.rate_hz!r}" if self.rate_hz is not None else ""
        return f"unit={self.unit}{rate}:{self.column}"


Stamp = StampMode | ColumnStamp


@dataclass(frozen=True)
class ChannelSpec:
    """Where one vector channel comes from: topic ("" for tables), fields and frame."""

    topic: str
    fields: tuple[str, ...]
    frame: Literal["tool", "world"] = "tool"
    stamp: Stamp | None = None  # None: the recipe's default stamp
    kind: str = "vector"  # orientation: quat_wxyz | quat_xyzw | euler_xyz; extras: linear | hold
    rate_hz: float | None = None  # expected source rate, checked against the rate tolerance
    file: str | None = None  # another file of the episode, beside the source (see companion)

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


@dataclass(frozen=True)
class EventSpec:
    """Ground-truth events: a JSON `topic` (kind, start_ns, end_ns per message), or, for tables,
    a numeric `label_column` whose runs of 1 become "abnormal" events (stamped like force)."""

    topic: str | None = None
    label_column: str | None = None


@dataclass(frozen=True)
class WindowSpec:
    """Window length L (samples at the dataset rate) and stride between window starts."""

    L: int = 20
    stride: int = 1


@dataclass(frozen=True)
class SplitSpec:
    """Episode-level split: fractions per split, shuffled with `seed`.

    chunk_s: when set, episodes longer than this are cut into pieces of chunk_s seconds before
    splitting, so that one long recording can still give train/val/test episodes.
    """

    seed: int = 0
    train: float = 0.8
    val: float = 0.1
    test: float = 0.1
    chunk_s: float | None = None

    def fractions(self) -> dict[str, float]:
        """Split name -> fraction, in the order train, val, test."""
        return {"train": self.train, "val": self.val, "test": self.test}


@dataclass(frozen=True)
class QualitySpec:
    """Tolerances of the validation step (see `pipeline.quality`)."""

    gap_tolerance_s: float = 0.05
    rate_tolerance: float = 0.25
    duplicates: Literal["drop", "error"] = "drop"
    out_of_order: Literal["error", "reorder"] = "error"
    reorder_window_s: float = 0.05
    min_segment_s: float = 0.5
    allow_constant: tuple[str, ...] = ()  # required channels that may be constant (all zero)


@dataclass(frozen=True)
class VelocitySpec:
    """Where the tool velocity comes from and how it is differentiated from poses.

    source: "twist" (lin_vel/ang_vel channels), "pose" (derived), "auto" (twist if mapped).
    savgol_window_s: window [s], so that a derivative on another grid spans the same time
    (`savgol_samples`); savgol_order: polynomial order.
    """

    source: Literal["auto", "twist", "pose"] = "auto"
    savgol_window_s: float = 0.09
    savgol_order: int = 2

    def savgol_samples(self, rate_hz: float) -> int:
        """Odd window in samples on a grid at rate_hz: 2 floor(w rate / 2) + 1 (9 at 100 Hz for
        0.09 s, 19 at 200 Hz)."""
        return 2 * math.floor(self.savgol_window_s * rate_hz / 2.0 + 1e-9) + 1


@dataclass(frozen=True)
class AntiAliasSpec:
    """The low-pass before decimation: a linear-phase Kaiser FIR (cutoff relative to output
    Nyquist), or the mean of the samples in each grid period.

    method: "kaiser" (zero-phase FIR; its half-length is future the runtime cannot have: about
    90 ms at 1 kHz -> 100 Hz), or "mean" (bins [kP - P/2, kP + P/2), exactly what the detector
    runtime does with a faster feed, so the deployed and the training inputs are the same).
    """

    cutoff: float = 0.8
    transition: float = 0.4
    attenuation_db: float = 60.0
    min_ratio: float = 1.5  # filter only when the source is this many times faster than the rate
    method: Literal["kaiser", "mean"] = "kaiser"


@dataclass(frozen=True)
class Recipe:
    """A parsed dataset recipe; `path` is the recipe file, `root` the folder globs are tried in."""

    path: Path
    name: str
    sources: tuple[str, ...]
    channels: dict[str, ChannelSpec]
    format: str = "auto"
    stamp: StampMode = "header"
    rate_hz: float = 100.0
    window: WindowSpec = field(default_factory=WindowSpec)
    split: SplitSpec = field(default_factory=SplitSpec)
    quality: QualitySpec = field(default_factory=QualitySpec)
    velocity: VelocitySpec = field(default_factory=VelocitySpec)
    anti_alias: AntiAliasSpec = field(default_factory=AntiAliasSpec)
    events: EventSpec | None = None
    description: str = ""
    extras: dict[str, ChannelSpec] = field(default_factory=dict)
    command: tuple[str, ...] = ()  # extras that become the model's conditioning input
    typestore: str | None = None  # rosbags store for bag types without a stored definition
    table: TableLayout | None = None  # how text tables are split (None: comma CSV, header)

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
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["rate_hz"] = float(rate_hz)
        return Recipe(**d)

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


# ---- parsing -------------------------------------------------------------------------------


class _Parser:
    """Checks types and rejects unknown keys, naming the file and the key path."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, reason: str) -> RecipeError:
        return RecipeError(f"{self.path}: {where}: {reason}")

    def mapping(self, value: Any, where: str, allowed: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(where, f"must be a mapping, got {type(value).__name__}")
        for key in value:
            if key not in allowed:
                raise self.fail(
                    where, f"unknown key {key!r} (allowed: {', '.join(sorted(allowed))})"
                )
        return value

    def number(
        self,
        value: Any,
        where: str,
        *,
        positive: bool = False,
        lo: float | None = None,
        hi: float | None = None,
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(where, f"must be a number, got {value!r}")
        x = float(value)
        if positive and not x > 0:
            raise self.fail(where, f"must be > 0, got {value!r}")
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            raise self.fail(where, f"must be in [{lo}, {hi}], got {value!r}")
        return x

    def integer(self, value: Any, where: str, lo: int = 1) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"must be an integer, got {value!r}")
        if value < lo:
            raise self.fail(where, f"must be >= {lo}, got {value!r}")
        return value

    def column_name(self, value: Any, where: str) -> str:
        """A table column: a name, or a 0-based index (an int) for a table without header."""
        if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
            return str(value)
        return self.string(value, where)

    def field_list(self, value: Any, where: str) -> list[str]:
        """Field paths (or table columns, names or 0-based indices)."""
        if not isinstance(value, list) or not all(
            isinstance(f, str) or (isinstance(f, int) and not isinstance(f, bool)) for f in value
        ):
            raise self.fail(where, "must be a list of field names")
        return [self.column_name(f, where) for f in value]

    def string(self, value: Any, where: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str):
            raise self.fail(where, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(where, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def stamp(self, value: Any, where: str) -> Stamp:
        if isinstance(value, str):
            return cast(StampMode, self.string(value, where, ("header", "log")))
        d = self.mapping(value, where, {"secs", "nsecs", "column", "field", "unit", "rate_hz"})
        if "field" in d:  # a message field: the same as a column of a table
            if "column" in d:
                raise self.fail(where, "give either field (messages) or column (tables)")
            d = {("column" if k == "field" else k): v for k, v in d.items()}
        if "column" in d:
            if "secs" in d or "nsecs" in d:
                raise self.fail(where, "give either column or secs+nsecs, not both")
            unit = self.string(d["unit"], f"{where}.unit", STAMP_UNITS) if "unit" in d else None
            rate = (
                self.number(d["rate_hz"], f"{where}.rate_hz", positive=True)
                if "rate_hz" in d
                else None
            )
            if (unit == "index") != (rate is not None):
                raise self.fail(where, "unit index needs rate_hz (and rate_hz needs unit index)")
            return ColumnStamp(
                column=self.column_name(d["column"], f"{where}.column"), unit=unit, rate_hz=rate
            )
        if "unit" in d or "rate_hz" in d:
            raise self.fail(where, "secs + nsecs stamps have no unit or rate_hz")
        if "secs" not in d or "nsecs" not in d:
            raise self.fail(where, "needs column, or both secs and nsecs")
        return ColumnStamp(
            secs=self.string(d["secs"], f"{where}.secs"),
            nsecs=self.string(d["nsecs"], f"{where}.nsecs"),
        )

    def channel(self, name: str, value: Any) -> ChannelSpec:
        where = f"channels.{name}"
        d = self.mapping(
            value, where, {"topic", "fields", "frame", "stamp", "kind", "rate_hz", "file"}
        )
        if "fields" not in d:
            raise self.fail(where, "missing key 'fields'")
        topic = self.string(d.get("topic", ""), f"{where}.topic")
        fields = self.field_list(d["fields"], f"{where}.fields")
        if name == "orientation":
            kind = self.string(
                d.get("kind", "quat_wxyz"), f"{where}.kind", tuple(ORIENTATION_KINDS)
            )
            expected = ORIENTATION_KINDS[kind]
        else:
            if "kind" in d:
                raise self.fail(where, "unknown key 'kind' (only orientation has a kind)")
            kind, expected = "vector", 3
        if len(fields) != expected:
            raise self.fail(f"{where}.fields", f"needs {expected} fields, got {len(fields)}")
        frame = self.string(
            d.get("frame", "world" if name in ("position", "orientation") else "tool"),
            f"{where}.frame",
            ("tool", "world"),
        )
        if name in ("position", "orientation") and frame != "world":
            raise self.fail(f"{where}.frame", "a pose must be given in the world frame")
        stamp, rate = self.stamp_and_rate(d, where, topic)
        file = self.string(d["file"], f"{where}.file") if "file" in d else None
        return ChannelSpec(
            topic, tuple(fields), cast(Literal["tool", "world"], frame), stamp, kind, rate, file
        )

    def stamp_and_rate(
        self, d: dict[str, Any], where: str, topic: str
    ) -> tuple[Stamp | None, float | None]:
        """A channel's optional stamp and rate_hz; a table channel must name its stamp column."""
        stamp = self.stamp(d["stamp"], f"{where}.stamp") if "stamp" in d else None
        if topic == "" and not isinstance(stamp, ColumnStamp):
            raise self.fail(
                f"{where}.stamp",
                'a table channel (topic "") needs a stamp '
                "mapping: {column: ...} or {secs: ..., nsecs: ...}",
            )
        rate = (
            self.number(d["rate_hz"], f"{where}.rate_hz", positive=True) if "rate_hz" in d else None
        )
        return stamp, rate

    def extra(self, name: str, value: Any) -> ChannelSpec:
        where = f"extras.{name}"
        d = self.mapping(
            value, where, {"topic", "field", "stamp", "interpolation", "rate_hz", "file"}
        )
        if "field" not in d:
            raise self.fail(where, "missing key 'field'")
        topic = self.string(d.get("topic", ""), f"{where}.topic")
        kind = self.string(
            d.get("interpolation", EXTRA_CHANNELS[name]),
            f"{where}.interpolation",
            ("linear", "hold"),
        )
        stamp, rate = self.stamp_and_rate(d, where, topic)
        file = self.string(d["file"], f"{where}.file") if "file" in d else None
        field_name = self.column_name(d["field"], f"{where}.field")
        return ChannelSpec(topic, (field_name,), "tool", stamp, kind, rate, file)

    def recipe(self, data: Any) -> Recipe:
        top = self.mapping(
            data,
            "recipe",
            {
                "name",
                "description",
                "sources",
                "format",
                "stamp",
                "rate_hz",
                "window",
                "split",
                "quality",
                "velocity",
                "anti_alias",
                "channels",
                "events",
                "extras",
                "command",
                "table",
                "typestore",
            },
        )
        for key in ("sources", "channels"):
            if key not in top:
                raise self.fail("recipe", f"missing key {key!r}")
        sources = top["sources"]
        if isinstance(sources, str):
            sources = [sources]
        if (
            not isinstance(sources, list)
            or not sources
            or not all(isinstance(s, str) for s in sources)
        ):
            raise self.fail("sources", "must be a non-empty list of paths or globs")
        channels_raw = self.mapping(top["channels"], "channels", {*VECTOR_CHANNELS, "orientation"})
        channels = {name: self.channel(name, v) for name, v in channels_raw.items()}
        extras_raw = self.mapping(top.get("extras") or {}, "extras", set(EXTRA_CHANNELS))
        extras = {name: self.extra(name, v) for name, v in extras_raw.items()}
        command = self.command(top.get("command"), extras)
        window = self.window(top.get("window", {}))
        split = self.split(top.get("split", {}))
        quality = self.quality(top.get("quality", {}))
        rate_hz = self.number(top.get("rate_hz", 100.0), "rate_hz", positive=True)
        velocity = self.velocity(top.get("velocity", {}), rate_hz)
        anti_alias = self.anti_alias(top.get("anti_alias", {}))
        events = None
        if top.get("events") is not None:
            ev = self.mapping(top["events"], "events", {"topic", "label_column"})
            if ("topic" in ev) == ("label_column" in ev):
                raise self.fail("events", "needs exactly one of 'topic' or 'label_column'")
            events = EventSpec(
                topic=self.string(ev["topic"], "events.topic") if "topic" in ev else None,
                label_column=(
                    self.string(ev["label_column"], "events.label_column")
                    if "label_column" in ev
                    else None
                ),
            )
        recipe = Recipe(
            path=self.path,
            name=self.string(top.get("name", self.path.stem), "name"),
            description=self.string(top.get("description", ""), "description"),
            sources=tuple(sources),
            channels=channels,
            format=self.string(top.get("format", "auto"), "format", FORMATS),
            stamp=cast(
                StampMode, self.string(top.get("stamp", "header"), "stamp", ("header", "log"))
            ),
            rate_hz=rate_hz,
            window=window,
            split=split,
            quality=quality,
            velocity=velocity,
            anti_alias=anti_alias,
            events=events,
            extras=extras,
            command=command,
            table=self.table(top["table"]) if top.get("table") is not None else None,
            typestore=self.typestore(top.get("typestore")),
        )
        self.check(recipe)
        return recipe

    def command(self, value: Any, extras: dict[str, ChannelSpec]) -> tuple[str, ...]:
        """Names of mapped extras that form the conditioning input (empty when none)."""
        if value is None:
            return ()
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail("command", f"must be a list of extras channel names, got {value!r}")
        for name in value:
            if name not in extras:
                mapped = ", ".join(sorted(extras)) or "none"
                raise self.fail("command", f"{name!r} is not mapped in extras (mapped: {mapped})")
        if len(set(value)) != len(value):
            raise self.fail("command", f"lists a channel twice: {value!r}")
        return tuple(value)

    def table(self, value: Any) -> TableLayout:
        """The `table` section: how text tables are split (see pipeline.readers.layout)."""
        d = self.mapping(value, "table", {"separator", "header", "names", "comment", "skip_rows"})
        sep = None
        if "separator" in d:
            sep = self.string(d["separator"], "table.separator")
            if len(sep) != 1 and sep not in SEPARATOR_WORDS:
                raise self.fail(
                    "table.separator",
                    f"must be one character, tab or whitespace, got {sep!r}",
                )
        header = d.get("header", True)
        if not isinstance(header, bool):
            raise self.fail("table.header", f"must be true or false, got {header!r}")
        names = None
        if "names" in d:
            names = tuple(self.field_list(d["names"], "table.names"))
            if not names or len(set(names)) != len(names):
                raise self.fail("table.names", "must be a non-empty list of distinct names")
        comment = self.string(d["comment"], "table.comment") if "comment" in d else None
        if comment is not None and len(comment) != 1:
            raise self.fail("table.comment", f"must be one character, got {comment!r}")
        skip = self.integer(d.get("skip_rows", 0), "table.skip_rows", lo=0)
        return TableLayout(sep, header, names, comment, skip)

    def typestore(self, value: Any) -> str | None:
        """A rosbags type store name (rosbags.typesys.Stores, e.g. ros2_foxy), or None."""
        if value is None:
            return None
        from rosbags.typesys import Stores

        names = tuple(s.value for s in Stores if s is not Stores.EMPTY)
        return self.string(value, "typestore", names)

    def window(self, value: Any) -> WindowSpec:
        d = self.mapping(value, "window", {"L", "stride"})
        return WindowSpec(
            L=self.integer(d.get("L", 20), "window.L", lo=2),
            stride=self.integer(d.get("stride", 1), "window.stride"),
        )

    def split(self, value: Any) -> SplitSpec:
        d = self.mapping(value, "split", {"seed", "train", "val", "test", "chunk_s"})
        fr = {
            k: self.number(d.get(k, getattr(SplitSpec, k)), f"split.{k}", lo=0.0, hi=1.0)
            for k in ("train", "val", "test")
        }
        if abs(sum(fr.values()) - 1.0) > 1e-6:
            raise self.fail("split", f"train + val + test must be 1, got {sum(fr.values()):g}")
        if fr["train"] <= 0:
            raise self.fail("split.train", "must be > 0")
        chunk = d.get("chunk_s")
        return SplitSpec(
            seed=self.integer(d.get("seed", 0), "split.seed", lo=0),
            chunk_s=None if chunk is None else self.number(chunk, "split.chunk_s", positive=True),
            **fr,
        )

    def quality(self, value: Any) -> QualitySpec:
        d = self.mapping(value, "quality", set(QualitySpec.__dataclass_fields__))
        q = QualitySpec()
        return QualitySpec(
            gap_tolerance_s=self.number(
                d.get("gap_tolerance_s", q.gap_tolerance_s),
                "quality.gap_tolerance_s",
                positive=True,
            ),
            rate_tolerance=self.number(
                d.get("rate_tolerance", q.rate_tolerance), "quality.rate_tolerance", lo=0.0, hi=1.0
            ),
            duplicates=cast(
                Literal["drop", "error"],
                self.string(
                    d.get("duplicates", q.duplicates), "quality.duplicates", ("drop", "error")
                ),
            ),
            out_of_order=cast(
                Literal["error", "reorder"],
                self.string(
                    d.get("out_of_order", q.out_of_order),
                    "quality.out_of_order",
                    ("error", "reorder"),
                ),
            ),
            reorder_window_s=self.number(
                d.get("reorder_window_s", q.reorder_window_s), "quality.reorder_window_s", lo=0.0
            ),
            min_segment_s=self.number(
                d.get("min_segment_s", q.min_segment_s), "quality.min_segment_s", lo=0.0
            ),
            allow_constant=tuple(self.names(d.get("allow_constant", []), "quality.allow_constant")),
        )

    def names(self, value: Any, where: str) -> list[str]:
        """A list of strings (channel names)."""
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(where, f"must be a list of channel names, got {value!r}")
        return value

    def velocity(self, value: Any, rate_hz: float) -> VelocitySpec:
        d = self.mapping(
            value, "velocity", {"source", "savgol_window", "savgol_window_s", "savgol_order"}
        )
        if "savgol_window" in d:  # a count of samples, which meant another span at each rate
            n = d["savgol_window"]
            hint = ""
            if isinstance(n, int) and not isinstance(n, bool):
                hint = f" ({n} samples at {rate_hz:g} Hz = {n / rate_hz:g})"
            raise self.fail(
                "velocity.savgol_window",
                f"is no longer read (it counted samples); give velocity.savgol_window_s in "
                f"seconds instead{hint}",
            )
        window_s = self.number(
            d.get("savgol_window_s", 0.09), "velocity.savgol_window_s", positive=True
        )
        order = self.integer(d.get("savgol_order", 2), "velocity.savgol_order", lo=1)
        spec = VelocitySpec(
            source=cast(
                Literal["auto", "twist", "pose"],
                self.string(d.get("source", "auto"), "velocity.source", ("auto", "twist", "pose")),
            ),
            savgol_window_s=window_s,
            savgol_order=order,
        )
        window, need = spec.savgol_samples(rate_hz), max(order + 1, 3)
        if window < need:
            raise self.fail(
                "velocity.savgol_window_s",
                f"{window_s:g} s is {window} samples at {rate_hz:g} Hz; order {order} needs "
                f"at least {need} (give at least {need / rate_hz:g} s)",
            )
        return spec

    def anti_alias(self, value: Any) -> AntiAliasSpec:
        d = self.mapping(value, "anti_alias", set(AntiAliasSpec.__dataclass_fields__))
        a = AntiAliasSpec()
        return AntiAliasSpec(
            cutoff=self.number(d.get("cutoff", a.cutoff), "anti_alias.cutoff", lo=0.05, hi=1.0),
            transition=self.number(
                d.get("transition", a.transition), "anti_alias.transition", lo=0.01, hi=1.0
            ),
            attenuation_db=self.number(
                d.get("attenuation_db", a.attenuation_db),
                "anti_alias.attenuation_db",
                lo=20.0,
                hi=120.0,
            ),
            min_ratio=self.number(d.get("min_ratio", a.min_ratio), "anti_alias.min_ratio", lo=1.0),
            method=cast(
                Literal["kaiser", "mean"],
                self.string(d.get("method", a.method), "anti_alias.method", ("kaiser", "mean")),
            ),
        )

    def check(self, r: Recipe) -> None:
        if "force" not in r.channels:
            raise self.fail("channels", "missing channel 'force'")
        for name in r.quality.allow_constant:
            if name not in r.channels:
                mapped = ", ".join(sorted(r.channels))
                raise self.fail(
                    "quality.allow_constant", f"{name!r} is not a mapped channel ({mapped})"
                )
        twist = [c in r.channels for c in ("lin_vel", "ang_vel")]
        if any(twist) and not all(twist):
            raise self.fail("channels", "lin_vel and ang_vel must be mapped together")
        pose = [c in r.channels for c in ("position", "orientation")]
        if any(pose) and not all(pose):
            raise self.fail("channels", "position and orientation must be mapped together")
        source = r.velocity_source()
        if source == "twist" and not all(twist):
            raise self.fail("velocity.source", "is twist but lin_vel/ang_vel are not mapped")
        if source == "pose" and not all(pose):
            raise self.fail(
                "channels",
                "no twist mapped and no pose to derive velocity from "
                "(map lin_vel+ang_vel or position+orientation)",
            )
        for name, ch in r.channels.items():
            if ch.frame == "world" and name not in ("position", "orientation") and not all(pose):
                raise self.fail(
                    f"channels.{name}.frame",
                    "is world but no pose is mapped to rotate it into the tool frame",
                )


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
    return _Parser(p.resolve()).recipe(data)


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
