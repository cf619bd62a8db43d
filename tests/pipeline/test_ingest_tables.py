"""Tables from other labs read or fail cleanly (issue 12): stamp units, degenerate channels,
CSV layouts a recipe describes, and the order of errors. Every file is generated here."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

from export.calibration.calibration_run import read_for_runtime
from pipeline.align import design_anti_alias
from pipeline.errors import ReaderError, SchemaError
from pipeline.ingest import ingest_file
from pipeline.recipe import AntiAliasSpec, Recipe, load_recipe

ROOT = Path(__file__).resolve().parents[2]
N = 3000  # samples at 1 kHz: 3 s
AXES = "xyz"
CHANNELS = ("force", "lin_vel", "ang_vel")
EPOCH_MS = 1_700_000_000_000


def signals(n: int = N) -> dict[str, np.ndarray]:
    """Slow sines on force.*, lin_vel.*, ang_vel.* (n,) at 1 kHz."""
    i = np.arange(n)
    names = [f"{c}.{a}" for c in CHANNELS for a in AXES]
    return {name: np.sin(2 * np.pi * 0.5 * i / 1000.0 + j) for j, name in enumerate(names)}


def recipe(folder: Path, stamp: Any, **top: Any) -> Recipe:
    """A table recipe mapping force.*, lin_vel.*, ang_vel.* with `stamp` on every channel."""
    chans = top.pop("channels", None) or {
        c: {"topic": "", "fields": [f"{c}.{a}" for a in AXES], "stamp": stamp} for c in CHANNELS
    }
    data = {"name": "t", "sources": ["*.csv"], "rate_hz": 100, "channels": chans, **top}
    path = folder / "recipe.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_recipe(path)


def table(path: Path, stamps: np.ndarray, columns: dict[str, np.ndarray] | None = None) -> Path:
    pd.DataFrame({"t": stamps, **(columns or signals(len(stamps)))}).to_csv(path, index=False)
    return path


# ---- 1. stamp units ----------------------------------------------------------------------------


def test_bare_pandas_gives_no_unit_and_ns_would_explode_the_filter(tmp_path: Path) -> None:
    path = table(tmp_path / "ms.csv", np.arange(N))
    column = pd.read_csv(path)["t"]
    assert column.dtype == np.int64  # nothing in the file says milliseconds
    # taken as ns, 1 ms steps are 1 GHz: the anti-alias design asks for ~1.8e8 taps (1.4 GB)
    with pytest.raises(SchemaError) as err:
        design_anti_alias(1e9, 100.0, AntiAliasSpec())
    assert str(err.value) == (
        "decimating 1e+09 Hz to 100 Hz needs 181269473 filter taps (more than 65536): "
        "check the stamps' unit"
    )


def test_a_relative_integer_stamp_without_unit_is_refused_naming_the_column(
    tmp_path: Path,
) -> None:
    path = table(tmp_path / "ms.csv", np.arange(N))
    with pytest.raises(ReaderError) as err:
        ingest_file(path, recipe(tmp_path, {"column": "t"}))
    assert str(err.value) == (
        f"{path}: stamp column t of ms.csv: integer stamps 1 apart would be 1e+09 Hz as "
        "nanoseconds, "
        "not a sensor rate; give the unit (stamp: {column: t, unit: ms}; one of s, ms, us, ns, "
        "or index with rate_hz)"
    )


@pytest.mark.parametrize(
    ("stamps", "stamp", "unit"),
    [
        (np.arange(N), {"column": "t", "unit": "ms"}, "ms"),
        (np.arange(N) * 1000, {"column": "t", "unit": "us"}, "us"),
        (np.arange(N), {"column": "t", "unit": "index", "rate_hz": 1000}, "index"),
        (np.arange(N) / 1000.0, {"column": "t"}, "s"),
        (np.arange(N) * 1.0, {"column": "t", "unit": "ms"}, "ms"),  # float milliseconds
        (EPOCH_MS + np.arange(N), {"column": "t"}, "ms"),  # inferred: a date in ms
        (EPOCH_MS * 1000 + np.arange(N) * 1000, {"column": "t"}, "us"),
        (EPOCH_MS * 1_000_000 + np.arange(N) * 1_000_000, {"column": "t"}, "ns"),
        (1_700_000_000_000 + np.arange(N) * 1_000_000, {"column": "t"}, "ns"),  # 28 min in ns
    ],
)
def test_declared_or_inferred_units_give_the_same_episode(
    tmp_path: Path, stamps: np.ndarray, stamp: dict[str, Any], unit: str
) -> None:
    reference = ingest_file(
        table(tmp_path / "ns.csv", np.arange(N) * 1_000_000), recipe(tmp_path, {"column": "t"})
    )
    result = ingest_file(table(tmp_path / "x.csv", stamps), recipe(tmp_path, stamp))
    (seg,), (ref,) = result.segments, reference.segments
    assert len(seg) == len(ref) == 300
    offset = int(seg.t_ns[0] - ref.t_ns[0])
    assert offset % 10_000_000 == 0  # the same grid, shifted by whole periods
    for name in ref.columns:
        np.testing.assert_allclose(seg.columns[name], ref.columns[name], atol=1e-9)
    assert {t["stamp_unit"] for t in result.quality["topics"].values()} == {unit}


def test_float_microseconds_as_seconds_are_refused_before_the_filter(tmp_path: Path) -> None:
    path = table(tmp_path / "us.csv", np.arange(N) * 1e-6)
    with pytest.raises(SchemaError) as err:
        ingest_file(path, recipe(tmp_path, {"column": "t"}))
    assert str(err.value) == (
        f"{path}: topic (table) stamp t: samples 1000 ns apart (1e+06 Hz), faster than any "
        "sensor (100000 Hz): the stamps are not in the unit they are read in; give the unit "
        "(stamp: {column: ..., unit: ...}: s, ms, us, ns, or index with rate_hz)"
    )


def test_a_grid_far_larger_than_the_source_is_an_error_naming_the_stamp(tmp_path: Path) -> None:
    # ns stamps declared as ms: 1000 s apart; a loose gap tolerance would grid 3e8 samples
    path = table(tmp_path / "ns.csv", np.arange(N) * 1_000_000)
    rec = recipe(tmp_path, {"column": "t", "unit": "ms"}, quality={"gap_tolerance_s": 1e7})
    with pytest.raises(SchemaError) as err:
        ingest_file(path, rec)
    assert str(err.value).startswith(
        f"{path}: topic (table) stamp t: 3000 samples spanning 2.999e+06 s would give "
        "299900001 grid samples at 100 Hz (more than 100 per sample): check the stamps' unit"
    )


def test_float_milliseconds_as_seconds_are_refused_not_split_sample_by_sample(
    tmp_path: Path,
) -> None:
    """Every sample 1 s apart: 200 000 such rows took 39 s as one-sample segments."""
    path = table(tmp_path / "ms.csv", np.arange(20_000) * 1.0)
    with pytest.raises(SchemaError) as err:
        ingest_file(path, recipe(tmp_path, {"column": "t"}), chunk_size=5000)
    assert str(err.value) == (
        f"{path}: topic (table): 4999 of the first 5000 samples follow a gap longer than "
        "quality.gap_tolerance_s (0.05 s; median step 1 s): the stamps are not in the unit "
        "they are read in"
    )


def test_recipe_stamp_unit_keys_are_checked(tmp_path: Path) -> None:
    from pipeline.errors import RecipeError

    for stamp, message in (
        ({"column": "t", "unit": "min"}, "unit: must be one of s, ms, us, ns, index"),
        ({"column": "t", "unit": "index"}, "unit index needs rate_hz"),
        ({"column": "t", "rate_hz": 10}, "unit index needs rate_hz"),
        ({"secs": "a", "nsecs": "b", "unit": "s"}, "secs + nsecs stamps have no unit"),
    ):
        with pytest.raises(RecipeError, match=re.escape(message)):
            recipe(tmp_path, stamp)
    plain = recipe(tmp_path, {"column": "t"})
    assert "unit" not in json.dumps(plain.to_json())  # unset keys keep old recipes' hashes


RSS_SCRIPT = """
import sys
from pipeline.errors import PipelineError
from pipeline.ingest import ingest_to_canonical
from pipeline.recipe import load_recipe
try:
    ingest_to_canonical(sys.argv[1], load_recipe(sys.argv[2]), sys.argv[3])
    outcome = "read"
except PipelineError as exc:
    outcome = "refused: " + str(exc)
print(outcome)
# VmHWM: the peak RSS of this process image only. ru_maxrss also counts the memory the parent
# (a pytest worker that may hold torch) had when it spawned this one.
print(next(ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")))
"""


@pytest.mark.parametrize("stamp", [{"column": "t"}, {"column": "t", "unit": "ms"}])
def test_a_millisecond_csv_that_exploded_stays_far_below_1_gb(
    tmp_path: Path, stamp: dict[str, Any]
) -> None:
    """Before issue 12 this file took > 1.5 GB (MemoryError under a 3 GB limit)."""
    path = table(tmp_path / "ms.csv", 1_000 + np.arange(20_000))  # relative ms, 20 s at 1 kHz
    rec = recipe(tmp_path, stamp)
    run = subprocess.run(
        [sys.executable, "-c", RSS_SCRIPT, str(path), str(rec.path), str(tmp_path / "out")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=True,
    )
    outcome, rss_kb = run.stdout.strip().splitlines()
    if "unit" in stamp:
        assert outcome == "read"
    else:
        assert outcome.startswith(f"refused: {path}: stamp column t of ms.csv: integer stamps")
    assert int(rss_kb) < 400 * 1024, f"peak RSS {int(rss_kb) / 1024:.0f} MB"


# ---- 7. a typo is reported before a rate error on another channel --------------------------------


def test_a_topic_typo_is_reported_before_a_rate_error_on_another_topic(tmp_path: Path) -> None:
    import dataclasses

    from tests.synthetic.generator import make_episode
    from tests.synthetic.writers import write_mcap_ros2

    path = write_mcap_ros2(tmp_path / "ep.mcap", make_episode(1, 1.0))
    sim = dataclasses.replace(load_recipe(ROOT / "datasets" / "sim.yaml"), extras={})
    channels = dict(sim.channels)
    channels["force"] = dataclasses.replace(channels["force"], rate_hz=500.0)  # it is 1 kHz
    with pytest.raises(SchemaError, match=r"rate 1000\.0 Hz is far from the recipe's 500 Hz"):
        ingest_file(path, dataclasses.replace(sim, channels=channels, events=None))
    for name in ("lin_vel", "ang_vel"):
        channels[name] = dataclasses.replace(channels[name], topic="/tcp/twst")
    with pytest.raises(ReaderError) as err:
        ingest_file(path, dataclasses.replace(sim, channels=channels, events=None))
    assert str(err.value) == (
        f"{path}: topic /tcp/twst not found in ep.mcap "
        "(have: /controller/state, /ft_sensor/wrench, /tcp/pose, /tcp/twist)"
    )


def test_a_column_typo_is_reported_before_a_rate_error_on_another_stamp(tmp_path: Path) -> None:
    cols = signals(N)
    slow = np.arange(N) * 20_000_000  # velocity stamped at 50 Hz: below the 100 Hz dataset rate
    frame = pd.DataFrame({"t_force": np.arange(N) * 1_000_000, "t_vel": slow, **cols})
    path = tmp_path / "two.csv"
    frame.to_csv(path, index=False)

    def chans(force_prefix: str) -> dict[str, Any]:
        # velocity (read first: channels come in key order) and force have their own stamps
        return {
            "force": {
                "fields": [f"{force_prefix}.{a}" for a in AXES],
                "stamp": {"column": "t_force"},
            },
            "lin_vel": {"fields": [f"lin_vel.{a}" for a in AXES], "stamp": {"column": "t_vel"}},
            "ang_vel": {"fields": [f"ang_vel.{a}" for a in AXES], "stamp": {"column": "t_vel"}},
        }

    with pytest.raises(SchemaError, match=r"rate 50\.0 Hz is far below the dataset rate"):
        ingest_file(path, recipe(tmp_path, None, channels=chans("force")))
    with pytest.raises(ReaderError) as err:
        ingest_file(path, recipe(tmp_path, None, channels=chans("forse")))
    assert str(err.value).startswith(
        f"{path}: column forse.x not found in two.csv (have: t_force, t_vel, "
    )


# ---- 2. degenerate channels ----------------------------------------------------------------------


def cli_dataset(recipe_path: Path, out: Path) -> tuple[int, str]:
    """Run `forcewatch dataset` in-process: exit code and output (stdout and stderr)."""
    from typer.testing import CliRunner

    from forcewatch.cli import build_app

    result = CliRunner().invoke(
        build_app(), ["dataset", str(recipe_path), "--out", str(out), "--jobs", "1"]
    )
    return result.exit_code, result.output


def test_bare_normalisation_hides_a_constant_channel() -> None:
    from pipeline.window_dataset import _mean_std

    mean, std = _mean_std(np.zeros((100, 3), np.float32))  # what a dead sensor would give
    assert mean.tolist() == [0.0] * 3 and std.tolist() == [1.0] * 3  # silently 1


@pytest.mark.parametrize(
    ("unit", "value"), [(("force",), 0.0), (("lin_vel", "ang_vel"), 0.3), (("ang_vel",), 0.0)]
)
def test_a_constant_required_channel_is_an_error_unless_allowed(
    tmp_path: Path, unit: tuple[str, ...], value: float
) -> None:
    cols = signals()
    for channel in unit:
        for a in AXES:
            cols[f"{channel}.{a}"] = np.full(N, value)
    path = table(tmp_path / "dead.csv", np.arange(N) * 1_000_000, cols)
    split = {"train": 1.0, "val": 0.0, "test": 0.0}
    code, output = cli_dataset(recipe(tmp_path, {"column": "t"}, split=split).path, tmp_path / "ds")
    fields = ", ".join(f"{c}.{a}" for c in unit for a in AXES)
    names = ", ".join(unit)
    values = ", ".join([f"{value:g}"] * 3 * len(unit))
    if unit == ("ang_vel",):  # pure translation: the velocity as a whole varies
        assert code == 0, output
    else:
        assert code == 1
        assert output.strip().splitlines() == [
            f"error: {path}: topic (table) field {fields} (channel {names}) is constant "
            f"({values} in every sample): a dead, unplugged or unmapped sensor? "
            f"set quality.allow_constant: [{names}] to accept it"
        ]
        assert not (tmp_path / "ds").exists()
        allowed = recipe(
            tmp_path, {"column": "t"}, split=split, quality={"allow_constant": [unit[0]]}
        )
        code, output = cli_dataset(allowed.path, tmp_path / "ds")
        assert code == 0, output
    info = json.loads((tmp_path / "ds" / "info.json").read_text())
    role = "target" if unit == ("force",) else "input"
    channels = sorted(unit)  # the recipe's (sorted) channel order
    assert info["warnings"] == [
        *(
            f"{path}: topic (table) field {c}.{a} (channel {c}): constant (std 0, below 0.0001)"
            for c in channels
            for a in AXES
        ),
        *(
            f"{role} {c}.{a}: std 0 on the train split is below 1e-06; normalised with std 1"
            for c in unit  # the dataset's input order: lin_vel, ang_vel
            for a in AXES
        ),
    ]
    assert info["provenance"]["quality"]["low_variance_fields"] == 3 * len(unit)
    assert f"warning: {path}: topic (table) field {channels[0]}.x" in output


def test_a_very_low_variance_field_is_warned_about_in_info_json(tmp_path: Path) -> None:
    cols = signals()
    cols["lin_vel.z"] = 1e-7 * np.sin(np.arange(N) / 7.0)  # a planar task: z barely moves
    path = table(tmp_path / "flat.csv", np.arange(N) * 1_000_000, cols)
    rec = recipe(tmp_path, {"column": "t"}, split={"train": 1.0, "val": 0.0, "test": 0.0})
    code, output = cli_dataset(rec.path, tmp_path / "ds")
    assert code == 0, output
    ingest, floored = json.loads((tmp_path / "ds" / "info.json").read_text())["warnings"]
    assert ingest == (
        f"{path}: topic (table) field lin_vel.z (channel lin_vel): very low variance "
        "(std 7.07e-08, below 0.0001)"
    )
    assert floored == (
        "input lin_vel.z: std 7.06e-08 on the train split is below 1e-06; normalised with std 1"
    )
    recipe_bad = tmp_path / "bad.yaml"
    recipe_bad.write_text(
        rec.path.read_text().replace(
            "rate_hz: 100", "rate_hz: 100\nquality: {allow_constant: [torque]}"
        )
    )
    code, output = cli_dataset(recipe_bad, tmp_path / "ds2")
    assert code == 1 and output.strip().endswith(
        "quality.allow_constant: 'torque' is not a mapped channel (ang_vel, force, lin_vel)"
    )


# ---- 3. CSV layouts a recipe describes ----------------------------------------------------------

NS_STAMPS = np.arange(N) * 1_000_000  # 1 kHz in ns


def reference_episode(tmp_path: Path) -> Any:
    folder = tmp_path / "ref"
    folder.mkdir()
    (seg,) = ingest_file(
        table(folder / "ref.csv", NS_STAMPS), recipe(folder, {"column": "t"})
    ).segments
    return seg


def assert_same(seg: Any, ref: Any) -> None:
    np.testing.assert_array_equal(seg.t_ns, ref.t_ns)
    assert set(seg.columns) == set(ref.columns)
    for name in ref.columns:
        np.testing.assert_allclose(seg.columns[name], ref.columns[name], rtol=0, atol=1e-12)


def write_text(path: Path, sep: str, *, header: bool = True, preamble: str = "") -> Path:
    cols = signals()
    names = ["t", *cols]
    rows = [sep.join(names)] if header else []
    data = np.column_stack([NS_STAMPS, *cols.values()])
    rows += [sep.join([str(int(r[0])), *(repr(float(v)) for v in r[1:])]) for r in data]
    path.write_text(preamble + "\n".join(rows) + "\n")
    return path


def test_a_semicolon_file_needs_the_separator_key_and_the_error_says_so(tmp_path: Path) -> None:
    path = write_text(tmp_path / "semi.csv", ";")
    assert list(pd.read_csv(path, nrows=0).columns) == [";".join(["t", *signals()])]  # bare
    with pytest.raises(ReaderError) as err:
        ingest_file(path, recipe(tmp_path, {"column": "t"}))
    assert str(err.value) == (
        f"{path}: column ang_vel.x not found in semi.csv (have: {';'.join(['t', *signals()])}); "
        "the header is one column of ';'-separated names: set table.separator: ;"
    )
    rec = recipe(tmp_path, {"column": "t"}, table={"separator": ";"})
    (seg,) = ingest_file(path, rec).segments
    assert_same(seg, reference_episode(tmp_path))


@pytest.mark.parametrize(
    ("name", "sep", "layout"),
    [
        ("tab.tsv", "\t", None),  # .tsv is tab-separated by default
        ("tab.txt", "\t", {"separator": "tab"}),
        ("blank.dat", "   ", {"separator": "whitespace"}),
        ("pipe.txt", "|", {"separator": "|"}),
    ],
)
def test_other_separators_and_suffixes_give_the_same_episode(
    tmp_path: Path, name: str, sep: str, layout: dict[str, Any] | None
) -> None:
    path = write_text(tmp_path / name, sep)
    rec = recipe(tmp_path, {"column": "t"}, **({"table": layout} if layout else {}))
    (seg,) = ingest_file(path, rec).segments
    assert_same(seg, reference_episode(tmp_path))


def test_a_table_without_header_by_index_or_by_names(tmp_path: Path) -> None:
    path = write_text(tmp_path / "bare.csv", ",", header=False)
    first = pd.read_csv(path, nrows=0).columns.tolist()
    assert first[0] == "0"  # bare pandas takes the first data row as the header
    ref = reference_episode(tmp_path)
    by_index = {
        c: {"fields": [1 + 3 * k + j for j in range(3)], "stamp": {"column": 0}}
        for k, c in enumerate(CHANNELS)
    }
    rec = recipe(tmp_path, None, channels=by_index, table={"header": False})
    (seg,) = ingest_file(path, rec).segments
    assert_same(seg, ref)
    names = ["t", *signals()]
    rec = recipe(tmp_path, {"column": "t"}, table={"header": False, "names": names})
    (seg,) = ingest_file(path, rec).segments
    assert_same(seg, ref)
    short = recipe(tmp_path, {"column": "t"}, table={"header": False, "names": names[:5]})
    with pytest.raises(ReaderError) as err:
        ingest_file(path, short)
    assert str(err.value) == f"{path}: bare.csv has 10 columns, table.names gives 5"


def test_comment_and_preamble_lines_before_the_header(tmp_path: Path) -> None:
    preamble = "# recorded with an ATI Mini45, 1 kHz\n# sensor frame: tool, units N\n"
    path = write_text(tmp_path / "pre.csv", ",", preamble=preamble)
    with pytest.raises(pd.errors.ParserError, match="Expected 2 fields in line 3, saw 10"):
        pd.read_csv(path)  # bare pandas
    with pytest.raises(ReaderError) as err:
        ingest_file(path, recipe(tmp_path, {"column": "t"}))
    assert str(err.value) == (  # the first line, split at its comma, is the header
        f"{path}: column ang_vel.x not found in pre.csv "
        "(have: # recorded with an ATI Mini45,  1 kHz); "
        "the first line looks like a comment: set table.comment: '#' or table.skip_rows"
    )
    ref = reference_episode(tmp_path)
    (seg,) = ingest_file(path, recipe(tmp_path, {"column": "t"}, table={"comment": "#"})).segments
    assert_same(seg, ref)
    plain = write_text(tmp_path / "plain.csv", ",", preamble="ATI DAQ export\nrate 1000 Hz\n")
    with pytest.raises(ReaderError) as err:
        ingest_file(plain, recipe(tmp_path, {"column": "t"}))
    assert str(err.value) == (
        f"{plain}: column ang_vel.x not found in plain.csv (have: ATI DAQ export); a header of one "
        "column: lines before it? set table.skip_rows"
    )
    (seg,) = ingest_file(plain, recipe(tmp_path, {"column": "t"}, table={"skip_rows": 2})).segments
    assert_same(seg, ref)
    hashed = write_text(tmp_path / "one.csv", ",", preamble="# one comment line\n")
    with pytest.raises(ReaderError) as err:
        ingest_file(hashed, recipe(tmp_path, {"column": "t"}))
    assert str(err.value) == (
        f"{hashed}: column ang_vel.x not found in one.csv (have: # one comment line); "
        "the first line looks "
        "like a comment: set table.comment: '#' or table.skip_rows"
    )


def test_tuple_cells_are_addressed_by_index(tmp_path: Path) -> None:
    cols = signals()
    frame = pd.DataFrame({"t": NS_STAMPS})
    for c in CHANNELS:
        frame[c] = [
            f"({float(x)!r}, {float(y)!r}, {float(z)!r})"
            for x, y, z in zip(*(cols[f"{c}.{a}"] for a in AXES), strict=True)
        ]
    path = tmp_path / "tuples.csv"
    frame.to_csv(path, index=False)
    bare = pd.read_csv(path)["force"]
    assert not pd.api.types.is_numeric_dtype(bare.dtype) and bare[0].startswith("(")  # text
    with pytest.raises(ReaderError) as err:
        ingest_file(
            path,
            recipe(
                tmp_path,
                None,
                channels={c: {"fields": [c, c, c], "stamp": {"column": "t"}} for c in CHANNELS},
            ),
        )
    assert str(err.value).endswith("; address its elements as ang_vel[0], ang_vel[1], ...")
    elements = {
        c: {"fields": [f"{c}[{i}]" for i in range(3)], "stamp": {"column": "t"}} for c in CHANNELS
    }
    (seg,) = ingest_file(path, recipe(tmp_path, None, channels=elements)).segments
    assert_same(seg, reference_episode(tmp_path))
    elements["force"]["fields"] = ["force[1]", "force[2]", "force[3]"]
    with pytest.raises(ReaderError) as err:
        ingest_file(path, recipe(tmp_path, None, channels=elements))
    assert str(err.value) == (
        f"{path}: field force[3] of tuples.csv: column force holds 3 values per cell "
        "(force[0]..force[2])"
    )
    frame.loc[7, "force"] = "[1.0, 2.0]"
    frame.to_csv(path, index=False)
    elements["force"]["fields"] = ["force[0]", "force[1]", "force[2]"]
    with pytest.raises(ReaderError) as err:
        ingest_file(path, recipe(tmp_path, None, channels=elements))
    assert str(err.value) == (
        f"{path}: column force of tuples.csv: row 7 holds 2 values ('[1.0, 2.0]'), row 0 holds 3"
    )


def test_one_signal_per_file_is_joined_by_stamp_into_one_episode(tmp_path: Path) -> None:
    cols = signals()
    episodes = tmp_path / "trials"
    episodes.mkdir()
    force = {k: v for k, v in cols.items() if k.startswith("force")}
    vel = {k: v for k, v in cols.items() if not k.startswith("force")}
    pd.DataFrame({"t": NS_STAMPS, **force}).to_csv(episodes / "trial1_force.csv", index=False)
    pd.DataFrame({"t": NS_STAMPS, **vel}).to_csv(episodes / "trial1_vel.csv", index=False)
    chans: dict[str, Any] = {
        c: {"fields": [f"{c}.{a}" for a in AXES], "stamp": {"column": "t"}} for c in CHANNELS
    }
    for c in ("lin_vel", "ang_vel"):
        chans[c]["file"] = "{stem/force/vel}.csv"
    rec = recipe(
        episodes,
        None,
        channels=chans,
        sources=["trial*_force.csv"],
        split={"train": 1.0, "val": 0.0, "test": 0.0},
    )
    (seg,) = ingest_file(episodes / "trial1_force.csv", rec).segments
    assert_same(seg, reference_episode(tmp_path))
    code, output = cli_dataset(rec.path, tmp_path / "ds")
    assert code == 0, output
    (source,) = json.loads((tmp_path / "ds" / "info.json").read_text())["provenance"]["sources"]
    assert list(source["quality"]["files"]) == [str(episodes / "trial1_vel.csv")]
    first = source["sha256"]
    (episodes / "trial1_vel.csv").write_text((episodes / "trial1_vel.csv").read_text() + "\n")
    code, output = cli_dataset(rec.path, tmp_path / "ds")
    assert code == 0 and "(0 reused from cache)" in output  # the other file is part of the key
    (source,) = json.loads((tmp_path / "ds" / "info.json").read_text())["provenance"]["sources"]
    assert source["sha256"] != first
    # evaluate's and calibrate's feed cache is keyed by both files as well: a changed partner
    # file is read again, not served from the entry of the old one.
    cache = tmp_path / "feed"
    before = read_for_runtime(episodes / "trial1_force.csv", rec, None, cache)
    frame = pd.read_csv(episodes / "trial1_vel.csv")
    frame["lin_vel.x"] += 0.5
    frame.to_csv(episodes / "trial1_vel.csv", index=False)
    after = read_for_runtime(episodes / "trial1_force.csv", rec, None, cache)
    shift = np.asarray(after.columns["lin_vel.x"]) - np.asarray(before.columns["lin_vel.x"])
    assert np.allclose(shift, 0.5) and len(list(cache.iterdir())) == 2
    (episodes / "trial1_vel.csv").unlink()
    code, output = cli_dataset(rec.path, tmp_path / "ds2")
    assert code == 1 and not (tmp_path / "ds2").exists()
    assert output.strip().splitlines() == [
        f"error: {episodes / 'trial1_force.csv'}: file trial1_vel.csv of channel ang_vel, "
        "lin_vel not found beside it (file: {stem/force/vel}.csv)"
    ]
