"""The incremental-mixture loop: stuck verdicts, closed-loop recording, --add-to, 2-member bundle.

Closed loop runs real MuJoCo episodes with real ONNX bundles exported by the real exporter. The
bundles are hand-set Gaussian bands (tests.bundle_factory.BandScorer), not trained models, set
so that the verdict is known whatever the controller's dynamics: with an unreachable threshold
the controller stays NORMAL through the event (not stuck), while a band far narrower than the
sensor noise finds every window abnormal, so it never leaves ADAPTIVE (stuck). Whether a real
model lets the robot recover is what `make adapt` measures, not this test.
Member 2 is then trained (tiny config) on the stuck recording and added with `--add-to`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from export.errors import ExportError
from forcewatch.cli import build_app
from forcewatch.incremental import check_members_unchanged
from pipeline.episode import EpisodeLog, Event
from pipeline.ingest import read_episode
from pipeline.schema import Mode
from sim_collect.closed_loop.recording import EpisodeRecording
from sim_collect.closed_loop.stuck import judge_stuck
from tests.bundle_factory import BandScorer, calibrate_by_hand, make_mixture, make_module_bundle

REPO = Path(__file__).resolve().parents[2]
STUCK_RECIPE = REPO / "datasets" / "sim_stuck.yaml"
DEFAULT_CONFIG = REPO / "training" / "configs" / "default.yaml"
DURATION_S = "11"
ONSET_S = "3"


def _episode(mode: list[tuple[float, Mode]], end_s: float, events: list[Event]) -> EpisodeLog:
    """A 1 kHz episode of end_s seconds whose mode switches at the given times [s]."""
    t_ns = np.arange(round(end_s * 1000), dtype=np.int64) * 1_000_000
    codes = np.zeros(t_ns.size)
    for start, m in mode:
        codes[t_ns >= start * 1e9] = float(m)
    return EpisodeLog(t_ns=t_ns, columns={"mode": codes}, events=events, metadata={})


def test_stuck_verdicts_follow_the_mode_record() -> None:
    drag = [Event("dragging", 3_000_000_000, 5_000_000_000)]
    returned = _episode([(3.1, Mode.ADAPTIVE), (5.2, Mode.RECOVERY), (7.7, Mode.NORMAL)], 12, drag)
    v = judge_stuck(returned)
    assert v["grace_s"] == pytest.approx(3.5)  # 1 / beta (0.4 /s) + 1 s
    assert not v["stuck"] and v["judgeable"] and v["final_mode"] == "NORMAL"
    assert v["settle_s"] == pytest.approx(2.699, abs=2e-3)
    stuck = _episode([(3.1, Mode.ADAPTIVE), (5.2, Mode.RECOVERY), (6.0, Mode.ADAPTIVE)], 12, drag)
    v = judge_stuck(stuck)
    assert v["stuck"] and v["final_mode"] == "ADAPTIVE"
    assert v["non_normal_after_grace_s"] == pytest.approx(12 - 8.5, abs=2e-3)
    # Back in NORMAL at the end, but out of it again long after the event: stuck as well.
    late = _episode([(3.1, Mode.ADAPTIVE), (7.0, Mode.RECOVERY), (9.6, Mode.NORMAL)], 12, drag)
    v = judge_stuck(late)
    assert v["stuck"] and v["final_mode"] == "NORMAL"
    assert v["non_normal_after_grace_s"] == pytest.approx(9.6 - 8.5, abs=2e-3)
    assert not judge_stuck(late, grace_s=5.0)["stuck"]
    short = _episode([(3.1, Mode.ADAPTIVE)], 7, drag)  # 2 s after the event < grace
    v = judge_stuck(short)
    assert not v["stuck"] and not v["judgeable"] and "less than the grace" in v["reason"]
    normal = _episode([], 5, [Event("friction_change", 1_000_000_000, 5_000_000_000)])
    v = judge_stuck(normal)
    assert (
        not v["stuck"] and v["judgeable"] and v["reason"] == "no abnormal event, NORMAL throughout"
    )
    # Compliant without a disturbance (a false alarm after a friction change): stuck, harvested.
    alarmed = _episode(
        [(2.0, Mode.ADAPTIVE), (2.3, Mode.RECOVERY), (4.8, Mode.NORMAL)],
        6,
        [Event("friction_change", 1_000_000_000, 6_000_000_000)],
    )
    v = judge_stuck(alarmed)
    assert v["stuck"] and v["judgeable"] and "without an abnormal event" in v["reason"]
    assert v["non_normal_after_grace_s"] == pytest.approx(2.8, abs=2e-3)
    # A physical end later than the ground-truth event end (the tray taken away after the
    # last touch): the grace counts from the release.
    held = [Event("collision", 3_000_000_000, 4_000_000_000, released_ns=6_000_000_000)]
    rec = _episode([(3.1, Mode.ADAPTIVE), (6.2, Mode.RECOVERY), (8.9, Mode.NORMAL)], 12, held)
    assert not judge_stuck(rec)["stuck"]


def test_recording_refuses_a_foreign_folder(tmp_path: Path) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "keep.txt").write_text("not a recording")
    with pytest.raises(ExportError, match=r"has no manifest\.json; refusing to replace it"):
        EpisodeRecording(tmp_path / "rec")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Closed-loop recordings (demo --record) of a dragging episode with two band bundles."""
    root = tmp_path_factory.mktemp("adapt")
    never = make_module_bundle(root / "never", BandScorer(scale=(2.5, 2.5, 100.0)))
    calibrate_by_hand(never, reference=-100.0, threshold=1e9)
    narrow = make_module_bundle(root / "narrow", BandScorer(scale=(0.01, 0.01, 0.01)))
    calibrate_by_hand(narrow, reference=-100.0, threshold=0.5)
    out: dict[str, Path] = {}
    for name, bundle in (("never", never), ("narrow", narrow)):
        rec = root / f"rec_{name}"
        res = CliRunner().invoke(
            build_app(),
            [
                "demo",
                str(bundle),
                "--out",
                str(root / f"demo_{name}"),
                "--record",
                str(rec),
                "--scenarios",
                "dragging",
                "--seed",
                "1",
                "--duration",
                DURATION_S,
                "--event-start",
                ONSET_S,
                "--no-plots",
            ],
        )
        assert res.exit_code == 0, res.output
        assert f"wrote {rec / 'manifest.json'}" in res.output
        out[name] = rec
    return out


def test_manifest_flags_stuck_episodes(recordings: dict[str, Path]) -> None:
    verdicts = {}
    for name, rec in recordings.items():
        manifest = json.loads((rec / "manifest.json").read_text())
        (entry,) = manifest["episodes"]
        path = rec / entry["file"]
        assert path.parent.name == ("stuck" if entry["stuck"] else "not_stuck")
        assert manifest["counts"] == {
            "episodes": 1,
            "stuck": int(entry["stuck"]),
            "judgeable": int(entry["judgeable"]),
            "failed": 0,
        }
        # The verdict recomputed from the MCAP as read back (mode on /controller/state, events
        # on /scenario/events at 1 kHz) agrees with the manifest's, numbers included.
        log = read_episode(path, STUCK_RECIPE, rate_hz=1000.0)
        assert [e.kind for e in log.events] == ["dragging"]
        again = judge_stuck(log)
        assert again["stuck"] == entry["stuck"] and again["judgeable"] == entry["judgeable"]
        assert again["final_mode"] == entry["final_mode"]
        assert again["event_end_s"] == pytest.approx(entry["stuck_check"]["event_end_s"], abs=2e-3)
        verdicts[name] = entry
    never, narrow = verdicts["never"], verdicts["narrow"]
    assert never["judgeable"] and not never["stuck"] and never["final_mode"] == "NORMAL"
    assert never["stuck_check"]["last_non_normal_s"] is None
    assert narrow["judgeable"] and narrow["stuck"] and narrow["final_mode"] == "ADAPTIVE"
    assert "final mode ADAPTIVE" in narrow["stuck_check"]["reason"]


def test_add_to_makes_a_two_member_bundle_with_member_1_unchanged(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    torch.set_num_threads(1)
    recipe = yaml.safe_load(STUCK_RECIPE.read_text())
    recipe["sources"] = [str(recordings["narrow"] / "stuck" / "*.mcap")]
    recipe["split"] = {"seed": 0, "train": 0.75, "val": 0.25, "test": 0.0, "chunk_s": 2.0}
    (tmp_path / "stuck.yaml").write_text(yaml.safe_dump(recipe))
    config = yaml.safe_load(DEFAULT_CONFIG.read_text())
    config["model"].update(hidden_size=8, num_components=2)
    config["data"].update(window_step=4)
    config["trainer"].update(max_epochs=1, progress_bar="none", max_time=None)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(config))
    app, runner = build_app(), CliRunner()
    res = runner.invoke(
        app, ["dataset", str(tmp_path / "stuck.yaml"), "--out", str(tmp_path / "ds"), "--jobs", "1"]
    )
    assert res.exit_code == 0, res.output
    # member 1: a hand-set member, given weight 1, conditioned like sim.yaml's models
    first = make_mixture(tmp_path / "sim", commands=("target_force.z",))
    second = tmp_path / "sim2"
    shutil.copytree(first.parent, second)
    res = runner.invoke(
        app,
        [
            "train",
            "--config",
            str(tmp_path / "tiny.yaml"),
            "--data",
            str(tmp_path / "ds"),
            "--add-to",
            str(second / "mixture.json"),
            "--weight",
            "0.5",
        ],
    )
    assert res.exit_code == 0, res.output
    checked = check_members_unchanged(first, second / "mixture.json")
    assert {c["file"] for c in checked} == {"model.safetensors", "model.json"}
    res = runner.invoke(app, ["adapt", "check", str(first), str(second / "mixture.json")])
    assert res.exit_code == 0 and res.output.count("unchanged member_0/") == 2, res.output
    res = runner.invoke(
        app,
        [
            "export",
            str(second / "mixture.json"),
            "--out",
            str(tmp_path / "b2"),
            "--data",
            str(tmp_path / "ds"),
        ],
    )
    assert res.exit_code == 0, res.output
    bundle = json.loads((tmp_path / "b2" / "bundle.json").read_text())
    old = json.loads(first.read_text())["members"][0]
    assert [m["path"] for m in bundle["members"]] == ["member_0", "member-001"]
    assert bundle["members"][0]["weights_sha256"] == old["weights_sha256"]
    assert [m["weight"] for m in bundle["members"]] == pytest.approx([0.5, 0.5])
    assert [c["name"] for c in bundle["inputs"]["command"]["channels"]] == ["target_force.z"]
    # A changed byte in member 1 is caught by the check.
    weights = second / "member_0" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    with pytest.raises(ExportError, match=r"model\.safetensors: sha256 .* differs from"):
        check_members_unchanged(first, second / "mixture.json")
    res = runner.invoke(app, ["adapt", "check", str(first), str(second / "mixture.json")])
    assert res.exit_code == 1 and "error: " in res.output and "differs from" in res.output


def test_demo_refuses_zero_episodes(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        build_app(), ["demo", str(tmp_path / "b"), "--out", str(tmp_path), "--episodes", "0"]
    )
    assert res.exit_code == 1
    assert "error: demo: need at least one scenario and one episode (got 0)" in res.output
    assert not (tmp_path / "summary.json").exists()


def test_the_adapt_and_report_verbs_compare_bundles_from_their_files(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    """`forcewatch adapt compare/show` and `forcewatch report` (what `make adapt` and `make
    all` call) on the two demos of the fixture: same seeds, one column per bundle."""
    root = recordings["never"].parent
    app, runner = build_app(), CliRunner()
    out = tmp_path / "comparison.json"
    pairs = [str(root / "never"), str(root / "demo_never")]
    pairs += [str(root / "narrow"), str(root / "demo_narrow")]
    res = runner.invoke(
        app,
        [
            "adapt",
            "compare",
            str(recordings["narrow"] / "manifest.json"),
            *pairs,
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    comparison = json.loads(out.read_text())
    assert comparison["same_episodes"] and len(comparison["bundles"]) == 2
    never, narrow = (c["closed_loop"] for c in comparison["bundles"])
    assert (never["back_to_normal"], narrow["back_to_normal"]) == (1, 0)
    res = runner.invoke(app, ["adapt", "show", str(out)])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("adapt: member 2 trained on 1 stuck of 1 closed-loop episodes")
    res = runner.invoke(app, ["adapt", "compare", str(out), pairs[0], "--out", str(out)])
    assert res.exit_code == 2 and "needs BUNDLE DEMO_DIR pairs, got 1 path(s)" in res.output
    # The bundles were calibrated by hand (no figures): report says so in one line.
    res = runner.invoke(app, ["report", str(root / "narrow"), str(root / "demo_narrow")])
    assert res.exit_code == 0, res.output
    assert "calibration.json holds no calibration figures" in res.output
