"""Export a scorer module to ONE ONNX graph and check it (opset, batch axis, GRU attribute).

Inputs `velocity` [B, L, 6], `force` [B, L, D] and, for a scorer conditioned on command
channels, `command` [B, L, C], all in raw units; outputs `score` [B],
`member_scores` [B, M], `mean` and `std` [B, L, D]. The dynamo exporter is tried first, the
legacy TorchScript-based exporter only if it fails. The exported graph is then cleaned up
(`export.builder.graph_passes`: constants folded, exact removals of nodes ONNX Runtime would run for
nothing). Whatever exported it, every GRU node must carry linear_before_reset=1 (what nn.GRU
computes): onnxscript 0.5.7-0.7.0 dropped it silently.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import onnx
import onnx.utils
import torch
from torch import nn

from export.builder.graph_passes import simplify
from export.errors import ExportError
from export.runtime.bundle import INPUT_NAMES, OUTPUT_NAMES, atomic_write_bytes, input_names_for

OPSET = 18
EXAMPLE_BATCH = 2  # a batch of 1 can freeze the batch axis


def _all_nodes(model: onnx.ModelProto) -> Iterator[onnx.NodeProto]:
    """Every node of the graph, its subgraphs and its local functions."""
    stack: list[onnx.GraphProto] = [model.graph]
    while stack:
        graph = stack.pop()
        for node in graph.node:
            yield node
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    stack.append(attr.g)
                elif attr.type == onnx.AttributeProto.GRAPHS:
                    stack.extend(attr.graphs)
    for fn in model.functions:
        yield from fn.node


def check_gru_nodes(model: onnx.ModelProto, source: str) -> int:
    """Number of GRU nodes; ExportError when one lacks linear_before_reset=1."""
    count = 0
    for node in _all_nodes(model):
        if node.op_type != "GRU":
            continue
        count += 1
        lbr = next((a.i for a in node.attribute if a.name == "linear_before_reset"), 0)
        if lbr != 1:
            raise ExportError(
                f"{source}: GRU node {node.name!r} has linear_before_reset={lbr}, "
                "nn.GRU needs 1 (known onnxscript exporter bug; need >= 0.7.1)"
            )
    return count


def check_interface(
    model: onnx.ModelProto,
    source: str,
    output_names: Sequence[str] = OUTPUT_NAMES,
    input_names: Sequence[str] = INPUT_NAMES,
) -> None:
    """ExportError unless inputs/outputs are the contract's names with a symbolic batch axis."""
    ins = [i.name for i in model.graph.input]
    outs = [o.name for o in model.graph.output]
    if tuple(ins) != tuple(input_names) or tuple(outs) != tuple(output_names):
        raise ExportError(
            f"{source}: graph has inputs {ins} and outputs {outs}, "
            f"expected {list(input_names)} and {list(output_names)}"
        )
    for value in list(model.graph.input) + list(model.graph.output):
        dims = value.type.tensor_type.shape.dim
        if not dims or dims[0].HasField("dim_value"):
            raise ExportError(
                f"{source}: {value.name!r} has a fixed batch axis; the batch must be dynamic"
            )
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < OPSET:
        raise ExportError(f"{source}: opset {opset} is below {OPSET}")


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's progress prints and deprecation warnings."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _export_proto(
    scorer: nn.Module,
    example: tuple[torch.Tensor, ...],
    tmp: Path,
    output_names: Sequence[str],
) -> str:
    """Write the raw export to `tmp`; return the exporter used ("dynamo" or "legacy").

    example: (velocity, force) or (velocity, force, command), batch EXAMPLE_BATCH.
    """
    input_names = input_names_for(len(example) - len(INPUT_NAMES))
    batch = torch.export.Dim("batch", min=1, max=65536)
    try:
        with _quiet():
            torch.onnx.export(
                scorer,
                example,
                str(tmp),
                dynamo=True,
                opset_version=OPSET,
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_shapes=tuple({0: batch} for _ in example),
                external_data=False,
                verbose=False,
            )
        return "dynamo"
    except Exception as dynamo_exc:
        axes = {n: {0: "batch"} for n in (*input_names, *output_names)}
        try:
            with _quiet():
                torch.onnx.export(
                    scorer,
                    example,
                    str(tmp),
                    dynamo=False,
                    opset_version=OPSET,
                    input_names=list(input_names),
                    output_names=list(output_names),
                    dynamic_axes=axes,
                )
        except Exception as legacy_exc:
            raise ExportError(
                f"{tmp.name}: both ONNX exporters failed (dynamo: "
                f"{str(dynamo_exc).splitlines()[0][:200]}; legacy: "
                f"{str(legacy_exc).splitlines()[0][:200]})"
            ) from legacy_exc
        return "legacy"


def example_inputs(
    gen: torch.Generator, L: int, n_inputs: int, n_targets: int, n_commands: int = 0
) -> tuple[torch.Tensor, ...]:
    """Random (velocity (2, L, n_inputs), force (2, L, n_targets)[, command (2, L, C)])."""
    shapes = [n_inputs, n_targets] + ([n_commands] if n_commands > 0 else [])
    return tuple(torch.randn(EXAMPLE_BATCH, L, n, generator=gen) for n in shapes)


def export_onnx(
    scorer: nn.Module,
    path: Path,
    *,
    L: int,
    n_inputs: int,
    n_targets: int,
    metadata: Mapping[str, str],
    output_names: Sequence[str] = OUTPUT_NAMES,
    n_commands: int = 0,
) -> dict[str, object]:
    """Export `scorer` to `path` (atomically) and check it; return facts for bundle.json.

    n_commands: C > 0 adds the graph input `command` [B, L, C] (the scorer's third argument).
    """
    scorer.eval()
    gen = torch.Generator().manual_seed(0)
    example = example_inputs(gen, L, n_inputs, n_targets, n_commands)
    input_names = input_names_for(n_commands)
    tmp = path.with_name(f".{path.name}.raw")
    try:
        with torch.no_grad():
            exporter = _export_proto(scorer, example, tmp, output_names)
        model = onnx.load(str(tmp))
    finally:
        tmp.unlink(missing_ok=True)
    model, cleaned = simplify(model)
    gru_nodes = check_gru_nodes(model, path.name)
    check_interface(model, path.name, output_names, input_names)
    del model.metadata_props[:]
    for key, value in sorted(metadata.items()):
        model.metadata_props.add(key=key, value=value)
    model.producer_name = "forcewatch"
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"{path.name}: onnx checker failed ({str(exc).splitlines()[0]})") from exc
    atomic_write_bytes(path, model.SerializeToString())
    opset = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    return {
        "exporter": exporter,
        "opset": int(opset),
        "gru_nodes": gru_nodes,
        "nodes": len(model.graph.node),
        "example_batch": EXAMPLE_BATCH,
        "simplified": cleaned,
    }


def extract_score_graph(
    full_path: Path, path: Path, output_names: Sequence[str]
) -> dict[str, object]:
    """Cut the graph of `full_path` down to the nodes `output_names` need; write it to `path`.

    With a score over all L steps the runtime's per-tick graph is thus the very same graph as
    detector.onnx, minus the nodes of the outputs it does not fetch (ONNX Runtime runs every
    node whatever is fetched).
    """
    full = onnx.load(str(full_path))
    input_names = [i.name for i in full.graph.input]
    if tuple(input_names) not in (INPUT_NAMES, input_names_for(1)):
        raise ExportError(f"{full_path.name}: unexpected graph inputs {input_names}")
    sub = onnx.utils.Extractor(full).extract_model(input_names, list(output_names))
    sub.ir_version = full.ir_version
    del sub.opset_import[:]
    sub.opset_import.extend(full.opset_import)
    for prop in full.metadata_props:
        sub.metadata_props.add(key=prop.key, value=prop.value)
    sub.producer_name = full.producer_name
    gru_nodes = check_gru_nodes(sub, path.name)
    check_interface(sub, path.name, output_names, input_names)
    try:
        onnx.checker.check_model(sub, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"{path.name}: onnx checker failed ({str(exc).splitlines()[0]})") from exc
    atomic_write_bytes(path, sub.SerializeToString())
    return {
        "extracted_from": full_path.name,
        "nodes": len(sub.graph.node),
        "full_graph_nodes": len(full.graph.node),
        "gru_nodes": gru_nodes,
    }
