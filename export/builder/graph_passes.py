"""Exact clean-ups of an exported ONNX graph: fewer nodes for ONNX Runtime to run per call.

ONNX Runtime's CPU executor costs about a microsecond per node on small tensors. First the
exporter's optimiser (onnxscript) runs again without its input size limit of 8192 elements, so
the gate re-ordering of a large GRU's weights (torch r, z, n to ONNX z, r, n) becomes an
initialiser instead of Slice/Concat nodes that ONNX Runtime would otherwise fold at every
session start. Then these patterns of the torch exporter, which ONNX Runtime leaves in place:
- a GRU's initial_h built from the batch size as Expand(0) (Shape, Concat, Expand, Slice):
  an absent initial_h is zero by the ONNX spec;
- torch's softplus threshold, Where(x > 20, x, Softplus(x)): ONNX Runtime's Softplus is
  computed stably (softplus(100) = 100), and above 20 log1p(exp(-x)) < 2.1e-9 is below half a
  float32 ulp of x, so the Where changes no bit.
Nodes left without consumers and unused initialisers are then removed.
"""

from __future__ import annotations

import numpy as np
import onnx
import onnxscript.optimizer
from onnx import numpy_helper

PASS_THROUGH = ("Slice", "Expand", "Reshape", "Unsqueeze", "Squeeze", "Identity", "Cast")
SOFTPLUS_THRESHOLD_MIN = 15.0  # a threshold above which softplus(x) == x in float32
FOLD_SIZE_LIMIT = 1 << 24  # elements; larger than any weight of ours


def _constants(graph: onnx.GraphProto) -> Constants:
    """Values of initialisers and Constant nodes, by output name."""
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    return values


Constants = dict[str, np.ndarray]


def _is_zero(name: str, producers: dict[str, onnx.NodeProto], consts: Constants) -> bool:
    """True when `name` is a constant zero, possibly through shape-only ops (Expand, Slice...)."""
    while name not in consts:
        node = producers.get(name)
        if node is None or node.op_type not in PASS_THROUGH:
            return False
        name = node.input[0]
    value = consts[name]
    return value.size > 0 and not np.any(value)


def drop_zero_initial_state(graph: onnx.GraphProto) -> int:
    """Remove initial_h inputs of GRU nodes that are all zeros; return how many."""
    producers = {o: n for n in graph.node for o in n.output}
    consts = _constants(graph)
    count = 0
    for node in graph.node:
        initial = node.input[5] if node.op_type == "GRU" and len(node.input) > 5 else ""
        if initial and _is_zero(initial, producers, consts):
            inputs = list(node.input[:5])
            while inputs and not inputs[-1]:
                inputs.pop()
            del node.input[:]
            node.input.extend(inputs)
            count += 1
    return count


def _rename_uses(graph: onnx.GraphProto, old: str, new: str) -> None:
    for node in graph.node:
        for i, name in enumerate(node.input):
            if name == old:
                node.input[i] = new


def plain_softplus(graph: onnx.GraphProto) -> int:
    """Replace Where(Greater(x, t >= 15), x, Softplus(x)) by Softplus(x); return how many."""
    producers = {o: n for n in graph.node for o in n.output}
    consts = _constants(graph)
    outputs = {o.name for o in graph.output}
    count = 0
    for node in graph.node:
        if node.op_type != "Where" or node.output[0] in outputs:
            continue
        cond, other = producers.get(node.input[0]), producers.get(node.input[2])
        if (
            cond is not None
            and other is not None
            and cond.op_type == "Greater"
            and other.op_type == "Softplus"
            and cond.input[0] == node.input[1] == other.input[0]
            and cond.input[1] in consts
            and consts[cond.input[1]].size == 1
            and float(consts[cond.input[1]].reshape(())) >= SOFTPLUS_THRESHOLD_MIN
        ):
            _rename_uses(graph, node.output[0], other.output[0])
            count += 1
    return count


def prune(graph: onnx.GraphProto) -> int:
    """Drop nodes whose outputs nobody reads and unused initialisers; return nodes dropped."""
    dropped = 0
    while True:
        used = {o.name for o in graph.output}
        used.update(i for n in graph.node for i in n.input)
        dead = [n for n in graph.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            graph.node.remove(n)
        dropped += len(dead)
    used = {i for n in graph.node for i in n.input}
    for init in [i for i in graph.initializer if i.name not in used]:
        graph.initializer.remove(init)
    produced = {o for n in graph.node for o in n.output}
    for info in [v for v in graph.value_info if v.name not in produced]:
        graph.value_info.remove(info)
    return dropped


def simplify(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, int]]:
    """The model with constants folded and the clean-ups above; counts for bundle.json."""
    before = len(model.graph.node)
    folded: onnx.ModelProto = onnxscript.optimizer.optimize(
        model, input_size_limit=FOLD_SIZE_LIMIT, output_size_limit=FOLD_SIZE_LIMIT
    )
    graph = folded.graph
    counts = {
        "constant_nodes_folded": before - len(graph.node),
        "gru_initial_state_dropped": drop_zero_initial_state(graph),
        "softplus_where_dropped": plain_softplus(graph),
    }
    counts["nodes_removed"] = prune(graph)
    return folded, counts
