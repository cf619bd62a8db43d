"""The fused mixture graph: fused torch vs per-member torch, ONNX parity and node counts."""

from __future__ import annotations

import collections
import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
import torch
from numpy.typing import NDArray
from onnx import TensorProto, helper, numpy_helper

from export.builder.build import export_bundle
from export.builder.fused import PAD_LOGIT, FusedMixtureScorer, FusedScoreOnly, gru_groups
from export.builder.graph_passes import simplify
from export.builder.onnx_export import check_gru_nodes, export_onnx
from export.builder.parity import ATOL, RTOL
from export.builder.scorer import load_scorer
from export.errors import ExportError
from export.runtime.bundle import ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE, load_bundle
from export.runtime.detector import open_session
from tests.bundle_factory import make_mixture
from training.config import ModelConfig
from training.model import ForceMDN
from training.scorer import MemberScorer, MixtureScorer

torch.set_num_threads(1)
L = 20
COMMAND = ("target_force.z",)


def normalization(seed: int, commands: Sequence[str] = ()) -> dict[str, list[float]]:
    """Distinct statistics per member (velocity [m/s, rad/s], force [N], command [N])."""
    rng = np.random.default_rng(seed)
    norm = {
        "input_mean": rng.uniform(-0.1, 0.1, 6).tolist(),
        "input_std": rng.uniform(0.02, 0.3, 6).tolist(),
        "target_mean": rng.uniform(-2.0, 12.0, 3).tolist(),
        "target_std": rng.uniform(0.5, 4.0, 3).tolist(),
    }
    if commands:
        norm["command_mean"] = rng.uniform(5.0, 15.0, len(commands)).tolist()
        norm["command_std"] = rng.uniform(1.0, 4.0, len(commands)).tolist()
    return norm


def models_for(configs: Sequence[ModelConfig], commands: Sequence[str] = ()) -> list[ForceMDN]:
    """Members with weights scaled up from the default init, so that they differ visibly."""
    models = []
    for i, config in enumerate(configs):
        torch.manual_seed(i)
        model = ForceMDN(config, input_dim=6 + len(commands)).eval()
        with torch.no_grad():
            for p in model.parameters():
                p.mul_(3.0)
        models.append(model)
    return models


def mixture_of(
    configs: Sequence[ModelConfig], commands: Sequence[str] = (), score_steps: int | None = None
) -> MixtureScorer:
    """A per-member MixtureScorer with distinct normalisations and weights 1, 2, 3..."""
    members = [
        MemberScorer(model, normalization(i, commands), commands)
        for i, model in enumerate(models_for(configs, commands))
    ]
    return MixtureScorer(members, [1.0 + i for i in range(len(members))], score_steps).eval()


def windows(b: int, commands: Sequence[str] = (), seed: int = 5) -> list[torch.Tensor]:
    """Raw (velocity (b, L, 6), force (b, L, 3)[, command (b, L, C)])."""
    g = torch.Generator().manual_seed(seed)
    out = [
        0.1 * torch.randn(b, L, 6, generator=g),
        torch.tensor([0.0, 0.0, 10.0]) + 2.0 * torch.randn(b, L, 3, generator=g),
    ]
    if commands:
        out.append(10.0 + 3.0 * torch.randn(b, L, len(commands), generator=g))
    return out


def assert_scores_close(got: torch.Tensor | NDArray[np.float32], want: torch.Tensor) -> None:
    """Within the parity tolerance, atol + rtol |score| [nat]."""
    got_np = np.asarray(got, dtype=np.float64)
    want_np = want.detach().double().numpy()
    np.testing.assert_array_less(np.abs(got_np - want_np), ATOL + RTOL * np.abs(want_np) + 1e-12)


CASES = {
    "one member": [ModelConfig(hidden_size=8, num_components=2)],
    "diag and full, other K, hidden and scale": [
        ModelConfig(hidden_size=8, num_components=2),
        ModelConfig(hidden_size=5, num_components=3, covariance="full", scale_ceiling=2.0),
    ],
    "three members, two layers": [
        ModelConfig(hidden_size=8, num_components=2, num_layers=2),
        ModelConfig(hidden_size=6, num_components=4, num_layers=2, covariance="full"),
        ModelConfig(hidden_size=4, num_components=1, num_layers=2, scale_floor=0.05),
    ],
}


@pytest.mark.parametrize("score_steps", [None, 1, 3])
@pytest.mark.parametrize("commands", [(), COMMAND], ids=["velocity", "command"])
@pytest.mark.parametrize("case", list(CASES))
def test_fused_matches_the_per_member_scorer(
    case: str, commands: tuple[str, ...], score_steps: int | None
) -> None:
    reference = mixture_of(CASES[case], commands, score_steps)
    fused = FusedMixtureScorer(reference).eval()
    score_only = FusedScoreOnly(reference).eval()
    exact = copy.deepcopy(reference).double()
    args = windows(8, commands)
    with torch.no_grad():
        want = reference(*args)
        want64 = exact(*(a.double() for a in args))
        got = fused(*args)
        got_score_only = score_only(*args)
    assert len(fused.grus) == 1 and got[1].shape == (8, len(CASES[case]))
    for scores in (got[:2], got_score_only):
        for i in (0, 1):  # score, member_scores: against float32 and float64 per-member torch
            assert_scores_close(scores[i], want[i])
            assert_scores_close(scores[i], want64[i])
    for i in (2, 3):  # mean and std [N]
        np.testing.assert_allclose(got[i].numpy(), want[i].numpy(), atol=1e-4, rtol=1e-5)


def test_members_of_other_depth_get_their_own_gru() -> None:
    configs = [ModelConfig(hidden_size=8), ModelConfig(hidden_size=6, num_layers=2)]
    reference = mixture_of(configs, score_steps=2)
    fused = FusedMixtureScorer(reference).eval()
    assert fused.groups == [[0], [1]]
    args = windows(4)
    with torch.no_grad():
        want, got = reference(*args), fused(*args)
    assert_scores_close(got[1], want[1])


def test_per_member_layout_matches_too() -> None:
    reference = mixture_of(CASES["three members, two layers"], COMMAND)
    groups = gru_groups(reference.member_list(), "per_member")
    fused = FusedMixtureScorer(reference, groups).eval()
    assert groups == [[0], [1], [2]] and len(fused.grus) == 3
    args = windows(4, COMMAND)
    with torch.no_grad():
        want, got = reference(*args), fused(*args)
    assert_scores_close(got[0], want[0])
    assert_scores_close(got[1], want[1])


def test_unsupported_groups_fail_naming_the_member() -> None:
    reference = mixture_of([ModelConfig(hidden_size=8), ModelConfig(hidden_size=6, num_layers=2)])
    with pytest.raises(
        ExportError, match="member 1 has 2 GRU layers, member 0 of its GRU group has 1"
    ):
        FusedMixtureScorer(reference, [[0, 1]])
    with pytest.raises(ExportError, match=r"GRU groups \[\[0\]\] do not partition members 0..1"):
        FusedMixtureScorer(reference, [[0]])
    with pytest.raises(ExportError, match="GRU layout 'both' is not 'shared' or 'per_member'"):
        gru_groups(reference.member_list(), "both")  # type: ignore[arg-type]


def test_missing_command_fails_in_one_line() -> None:
    fused = FusedMixtureScorer(mixture_of(CASES["one member"], COMMAND))
    with pytest.raises(ExportError, match=r"conditioned on \['target_force.z'\]: pass command"):
        fused(*windows(1))


def test_padding_components_have_exactly_zero_weight() -> None:
    reference = mixture_of(CASES["three members, two layers"])
    fused = FusedMixtureScorer(reference).eval()
    with torch.no_grad():
        logit = fused.fields(fused.features(windows(2)[0], None))[0]  # (L, B, M, K, 1)
        weights = torch.softmax(logit, dim=-2)
    assert fused.n_components == 4
    assert torch.all(logit[:, :, 0, 2:] == PAD_LOGIT) and torch.all(logit[:, :, 2, 1:] == PAD_LOGIT)
    assert torch.all(weights[:, :, 0, 2:] == 0.0) and torch.all(weights[:, :, 2, 1:] == 0.0)


@pytest.fixture(scope="module")
def three_member_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A command-conditioned 3-member mixture (diag and full, other K, hidden and scale rule,
    distinct normalisations) exported with score_steps 2 (parity on synthetic windows)."""
    root = tmp_path_factory.mktemp("fused3")
    configs = CASES["diag and full, other K, hidden and scale"] + [
        ModelConfig(hidden_size=4, num_components=1)
    ]
    mixture = make_mixture(
        root / "models",
        members=3,
        models=models_for(configs, COMMAND),
        commands=COMMAND,
        normalizations=[normalization(i, COMMAND) for i in range(3)],
    )
    export_bundle(mixture, root / "bundle", score_steps=2, gru="shared")
    return root / "bundle"


def test_bundle_graphs_are_fused(three_member_bundle: Path) -> None:
    info = load_bundle(three_member_bundle)
    fused = info.raw["export"]["fused"]
    assert fused["gru_groups"] == [[0, 1, 2]] and fused["gru_hidden"] == [17]
    assert fused["components"] == 3 and fused["off_diagonal"] == 3 and fused["scale"] == "mixed"
    full = onnx.load(str(three_member_bundle / ONNX_FILE))
    score = onnx.load(str(three_member_bundle / SCORE_ONNX_FILE))
    assert check_gru_nodes(full, ONNX_FILE) == 1  # num_layers, not M * num_layers
    assert check_gru_nodes(score, SCORE_ONNX_FILE) == 2  # the last layer: forward + newest 2
    ops = collections.Counter(n.op_type for n in score.graph.node)
    assert ops["MatMul"] == 3  # one head, U's off-diagonal pick and place
    assert not {"Shape", "Expand", "Greater", "Gather", "GatherND"} & set(ops)
    parity = info.raw["parity"]
    assert parity["atol"] == ATOL and "per-member" in parity["reference"]
    for name in (ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE):
        entry = parity["files"][name]
        assert set(entry["batches"]) == {"1", "2", "8"}
        assert all(d["mismatches"] == 0 for d in entry["decisions"])


def test_bundle_graphs_match_the_per_member_scorer(three_member_bundle: Path) -> None:
    info = load_bundle(three_member_bundle)
    reference, _, _ = load_scorer(info.raw["mixture"]["path"], score_steps=2)
    args = windows(8, COMMAND, seed=11)
    feed = dict(zip(("velocity", "force", "command"), (a.numpy() for a in args), strict=True))
    for name in (ONNX_FILE, SCORE_ONNX_FILE):
        session = open_session(three_member_bundle / name)
        for b in (1, 2, 8):
            got = session.run(["score", "member_scores"], {k: v[:b] for k, v in feed.items()})
            with torch.no_grad():
                want = reference(*(a[:b] for a in args))
            assert got[0].shape == (b,) and got[1].shape == (b, 3)
            assert_scores_close(got[0], want[0])
            assert_scores_close(got[1], want[1])


def test_node_counts_do_not_grow_with_members(tmp_path: Path) -> None:
    """Two-layer mixtures of 1 and 3 members give the same score graph, 2 GRU nodes each."""
    counts = []
    for m in (1, 3):
        configs = [ModelConfig(hidden_size=6, num_components=2, num_layers=2)] * m
        reference = mixture_of(configs)
        path = tmp_path / f"score_{m}.onnx"
        facts = export_onnx(
            FusedScoreOnly(reference).eval(),
            path,
            L=L,
            n_inputs=6,
            n_targets=3,
            metadata={},
            output_names=("score", "member_scores"),
        )
        model = onnx.load(str(path))
        assert facts["gru_nodes"] == 2 == check_gru_nodes(model, path.name)
        counts.append(collections.Counter(n.op_type for n in model.graph.node))
        session = open_session(path)
        args = windows(8, seed=3)
        with torch.no_grad():
            want = reference(*args)
        for b in (1, 2, 8):
            got = session.run(None, {"velocity": args[0][:b].numpy(), "force": args[1][:b].numpy()})
            assert_scores_close(got[0], want[0][:b])
            assert_scores_close(got[1], want[1][:b])
    assert counts[0] == counts[1]


def test_simplify_drops_zero_initial_state_and_softplus_threshold() -> None:
    """The exporter's zeros initial_h and Where(x > 20, x, Softplus(x)) go; outputs stay."""
    h = 4
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [L, 2, "B", h])
    rng = np.random.default_rng(0)
    inits = [
        numpy_helper.from_array(rng.standard_normal((2, 3 * h, 3)).astype(np.float32), "W"),
        numpy_helper.from_array(rng.standard_normal((2, 3 * h, h)).astype(np.float32), "R"),
        numpy_helper.from_array(np.zeros((), np.float32), "zero"),
        numpy_helper.from_array(np.array([20.0], np.float32), "thr"),
        numpy_helper.from_array(np.array([L, 1, 1], np.int64), "reps"),
        numpy_helper.from_array(np.array([2, 1, h], np.int64), "h_head"),
        numpy_helper.from_array(np.array([0, 0, 0], np.int64), "starts"),
        numpy_helper.from_array(np.array([2, 1, h], np.int64), "ends"),
    ]
    nodes = [
        helper.make_node("Greater", ["x", "thr"], ["big"]),
        helper.make_node("Softplus", ["x"], ["sp"]),
        helper.make_node("Where", ["big", "x", "sp"], ["act"]),
        helper.make_node("Unsqueeze", ["act", "zero_axis"], ["act1"]),
        helper.make_node("Tile", ["act1", "reps"], ["seq"]),
        helper.make_node("Shape", ["x"], ["xs"]),
        helper.make_node("Expand", ["zero", "h_head"], ["zeros"]),
        helper.make_node("Slice", ["zeros", "starts", "ends"], ["h0"]),
        helper.make_node(
            "GRU",
            ["seq", "W", "R", "", "", "h0"],
            ["y"],
            hidden_size=h,
            direction="bidirectional",
            linear_before_reset=1,
        ),
    ]
    inits.append(numpy_helper.from_array(np.array([0], np.int64), "zero_axis"))
    graph = helper.make_graph(nodes, "g", [x], [y], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    feed = {"x": np.array([[-30.0, 0.5, 25.0]], np.float32)}
    before = open_session_of(model).run(None, feed)[0]
    simple, counts = simplify(model)
    ops = [n.op_type for n in simple.graph.node]
    assert counts["gru_initial_state_dropped"] == 1 and counts["softplus_where_dropped"] == 1
    assert not {"Where", "Greater", "Expand", "Slice", "Shape"} & set(ops)
    np.testing.assert_array_equal(open_session_of(simple).run(None, feed)[0], before)


def open_session_of(model: onnx.ModelProto) -> Any:
    """An ONNX Runtime session on a model in memory (the runtime's options)."""
    import onnxruntime as ort

    from export.runtime.detector import session_options

    return ort.InferenceSession(
        model.SerializeToString(),
        sess_options=session_options(),
        providers=["CPUExecutionProvider"],
    )
