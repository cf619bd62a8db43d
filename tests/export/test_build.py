"""Export of real tiny mixtures: one ONNX graph, checks, metadata, TorchScript and parity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper
from typer.testing import CliRunner

from export.builder.build import EXPORT_STEPS, export_bundle
from export.builder.onnx_export import check_gru_nodes
from export.builder.parity import check_parity
from export.builder.scorer import load_scorer
from export.builder.torchscript_export import load_torchscript
from export.errors import ExportError
from export.runtime.bundle import ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE, load_bundle
from forcewatch.cli import build_app
from pipeline.window_dataset import WindowDataset, write_window_dataset
from tests.bundle_factory import make_mixture
from tests.synthetic.generator import make_episode

torch.set_num_threads(1)
L = 20


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small window dataset at 100 Hz from synthetic episodes (train + val)."""
    root = tmp_path_factory.mktemp("ds")
    train = [make_episode(s, 4.0, rate_hz=100.0) for s in range(2)]
    val = [make_episode(10, 4.0, rate_hz=100.0, anomalies=["force_step"])]
    return write_window_dataset(
        root / "ds", {"train": train, "val": val}, L=L, provenance={"test": "export"}
    )


@pytest.fixture(scope="module")
def two_member_bundle(tmp_path_factory: pytest.TempPathFactory, dataset: Path) -> Path:
    """A 2-member mixture exported through the CLI, parity on the dataset's val split."""
    root = tmp_path_factory.mktemp("mix2")
    norm = WindowDataset.open(dataset).normalization.to_json()
    mixture = make_mixture(root / "models", members=2, normalization=norm)
    out = root / "bundle"
    res = CliRunner().invoke(
        build_app(), ["export", str(mixture), "--out", str(out), "--data", str(dataset)]
    )
    assert res.exit_code == 0, res.output
    assert "exporter: dynamo" in res.output and "decision mismatches 0" in res.output
    return out


def test_bundle_files_and_manifest(two_member_bundle: Path) -> None:
    info = load_bundle(two_member_bundle)
    assert set(info.files) == {ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE}
    assert info.L == L and info.rate_hz == 100.0 and len(info.members) == 2
    raw = info.raw
    assert raw["inputs"]["velocity"]["shape"] == ["B", L, 6]
    assert raw["outputs"]["member_scores"]["shape"] == ["B", 2]
    assert raw["inputs"]["force"]["channels"][2] == {
        "name": "force.z",
        "unit": "N",
        "frame": "tool",
    }
    assert raw["export"]["exporter"] == "dynamo" and raw["export"]["opset"] >= 18
    assert sum(m["weight"] for m in info.members) == pytest.approx(1.0)


def test_onnx_graph_checks_and_metadata(two_member_bundle: Path) -> None:
    model = onnx.load(str(two_member_bundle / ONNX_FILE))
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == ["velocity", "force"]
    assert [o.name for o in model.graph.output] == ["score", "member_scores", "mean", "std"]
    # The default layout: one GRU per member, one fused head and density (test_fused covers
    # the shared layout's single GRU).
    assert check_gru_nodes(model, "detector.onnx") == 2
    for node in model.graph.node:
        if node.op_type == "GRU":
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            assert attrs["linear_before_reset"] == 1
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["forcewatch.L"] == "20" and float(meta["forcewatch.rate_hz"]) == 100.0
    members = json.loads(meta["forcewatch.members"])
    assert len(members) == 2 and all(len(m["weights_sha256"]) == 64 for m in members)
    assert "force.z" in meta["forcewatch.target_channels"]
    assert "N" in json.loads(meta["forcewatch.units"])["force"]


def test_dynamic_batch_and_parity_against_pytorch(two_member_bundle: Path, dataset: Path) -> None:
    info = load_bundle(two_member_bundle)
    scorer, _, _ = load_scorer(info.raw["mixture"]["path"])
    split = WindowDataset.open(dataset).split("val")
    vel, force = split.batch(np.arange(len(split), dtype=np.int64))
    sess = ort.InferenceSession(
        str(two_member_bundle / ONNX_FILE), providers=["CPUExecutionProvider"]
    )
    script = load_torchscript(two_member_bundle / TORCHSCRIPT_FILE)
    for b in (1, 2, 3, 8):
        score, member, mean, std = sess.run(None, {"velocity": vel[:b], "force": force[:b]})
        assert score.shape == (b,) and member.shape == (b, 2)
        assert mean.shape == (b, L, 3) and std.shape == (b, L, 3)
        with torch.no_grad():
            ref = scorer(torch.from_numpy(vel[:b]), torch.from_numpy(force[:b]))
            ts = script(torch.from_numpy(vel[:b]), torch.from_numpy(force[:b]))
        np.testing.assert_allclose(score, ref[0].numpy(), atol=1e-3, rtol=0)
        np.testing.assert_allclose(ts[0].numpy(), ref[0].numpy(), atol=1e-3, rtol=0)
        np.testing.assert_allclose(mean, ref[2].numpy(), atol=1e-3, rtol=1e-4)
        np.testing.assert_allclose(std, ref[3].numpy(), atol=1e-3, rtol=1e-4)
        # Sum rule: score = logsumexp(member scores + log weights).
        w = np.array([m["weight"] for m in info.members])
        lse = np.log(
            np.sum(
                np.exp(member.astype(np.float64) - member.max(axis=1, keepdims=True)) * w, axis=1
            )
        ) + member.max(axis=1)
        np.testing.assert_allclose(score, lse, atol=1e-3, rtol=1e-6)
    parity = info.raw["parity"]
    assert parity["validation_windows"] == len(split)
    for name in (ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE):
        entry = parity["files"][name]
        assert set(entry["batches"]) == {"1", "2", "8"}
        assert all(d["mismatches"] == 0 for d in entry["decisions"])


def test_parity_catches_a_wrong_graph(
    two_member_bundle: Path, dataset: Path, tmp_path: Path
) -> None:
    """A graph of other weights (what a dropped GRU attribute looks like) fails parity."""
    info = load_bundle(two_member_bundle)
    scorer, _, _ = load_scorer(info.raw["mixture"]["path"])
    with torch.no_grad():
        for p in scorer.parameters():
            p.add_(0.05)
    split = WindowDataset.open(dataset).split("val")
    vel, force = split.batch(np.arange(64, dtype=np.int64))
    with pytest.raises(ExportError, match="score parity failed on batch 1"):
        check_parity(
            scorer,
            [two_member_bundle / ONNX_FILE],
            two_member_bundle / TORCHSCRIPT_FILE,
            vel,
            force,
        )


def test_gru_without_linear_before_reset_is_rejected() -> None:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [L, 1, 6])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    w = helper.make_tensor("W", TensorProto.FLOAT, [1, 12, 6], [0.0] * 72)
    r = helper.make_tensor("R", TensorProto.FLOAT, [1, 12, 4], [0.0] * 48)
    node = helper.make_node("GRU", ["x", "W", "R"], ["y"], hidden_size=4, name="gru0")
    model = helper.make_model(helper.make_graph([node], "g", [x], [y], initializer=[w, r]))
    with pytest.raises(ExportError, match="GRU node 'gru0' has linear_before_reset=0"):
        check_gru_nodes(model, "bad.onnx")


def test_one_member_export_without_dataset(tmp_path: Path) -> None:
    mixture = make_mixture(tmp_path / "models", members=1, seed=3)
    steps: list[tuple[int, str]] = []
    manifest = export_bundle(
        mixture, tmp_path / "bundle", on_step=lambda i, name: steps.append((i, name))
    )
    assert steps == list(enumerate(EXPORT_STEPS))  # progress: every stage, in order
    assert manifest["outputs"]["member_scores"]["shape"] == ["B", 1]
    assert "synthetic windows" in manifest["parity"]["validation_source"]
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temp leftovers
    load_bundle(tmp_path / "bundle")


def test_export_of_a_missing_mixture_fails_in_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        build_app(), ["export", str(tmp_path / "nope.json"), "--out", str(tmp_path / "b")]
    )
    assert res.exit_code == 1
    assert "mixture file not found" in res.output and not (tmp_path / "b").exists()
