"""Rewrites of an exported ONNX graph that keep its values: constant folding, int32 indices, and
no batch copy of index buffers for a single frame.

:func:`torchsss.deploy.onnx.export_onnx` applies them before its parity check, so every
rewrite is verified against eager torch like the exporter's own output. Each takes and returns an
``onnx.ModelProto`` and the number of things it changed; onnx and onnxruntime are imported on
first use.

Imports numpy, onnx and onnxruntime only; never torch, ``torchsss.render``, ``torchsss.demo`` or
``torchsss.cli``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fold_constants", "narrow_indices", "bypass_batch_expand"]


def fold_constants(model_proto):
    """Evaluate, once, every node of an ONNX graph that does not depend on the graph's inputs.

    The transfer model derives its kernels and throughputs from its parameters (dipole prior
    times learned residuals) inside ``forward``; exported as is, a runtime recomputes them on
    every call unless its own constant folding catches all of them (onnxruntime does not fold
    ``CastLike``). Here the input-independent part runs once in onnxruntime and its results
    become initializers, so the shipped graph holds only the ops applied to ``E``. Nodes with
    subgraphs are left alone.

    Returns:
        ``(new ModelProto, number of nodes folded)``.
    """
    import onnx
    import onnxruntime as ort
    from onnx import helper, numpy_helper

    g = model_proto.graph
    dynamic = {i.name for i in g.input}
    static_nodes, dynamic_nodes = [], []
    for n in g.node:
        has_graph = any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
                        for a in n.attribute)
        if has_graph or any(i in dynamic for i in n.input if i):
            dynamic_nodes.append(n)
            dynamic.update(o for o in n.output if o)
        else:
            static_nodes.append(n)
    if not static_nodes:
        return model_proto, 0
    static_out = {o for n in static_nodes for o in n.output if o}
    need: list[str] = []
    for name in [i for n in dynamic_nodes for i in n.input] + [o.name for o in g.output]:
        if name in static_out and name not in need:
            need.append(name)
    vals = []
    if need:
        sub = helper.make_graph(static_nodes, "fold", [],
                                [helper.make_empty_tensor_value_info(n) for n in need],
                                initializer=list(g.initializer))
        subm = helper.make_model(sub, opset_imports=model_proto.opset_import,
                                 ir_version=model_proto.ir_version)
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        sess = ort.InferenceSession(subm.SerializeToString(), opts,
                                    providers=["CPUExecutionProvider"])
        vals = sess.run(need, {})
    used = {i for n in dynamic_nodes for i in n.input} | {o.name for o in g.output}
    for n in dynamic_nodes:  # names read inside subgraphs (If branches) stay too
        for a in n.attribute:
            for sg in ([a.g] if a.type == onnx.AttributeProto.GRAPH else list(a.graphs)):
                used.update(i for sn in sg.node for i in sn.input)
    inits = [t for t in g.initializer if t.name in used]
    inits += [numpy_helper.from_array(np.asarray(v), name) for name, v in zip(need, vals,
                                                                               strict=True)]
    ng = helper.make_graph(dynamic_nodes, g.name, list(g.input), list(g.output),
                           initializer=inits)
    nm = helper.make_model(ng, opset_imports=model_proto.opset_import,
                           ir_version=model_proto.ir_version)
    nm.producer_name, nm.producer_version = model_proto.producer_name, \
        model_proto.producer_version
    return nm, len(static_nodes)


_INDEX_INPUT = {"Gather": 1, "GatherElements": 1, "ScatterElements": 1}


def narrow_indices(model_proto):
    """Store int64 index buffers of ``Gather``/``GatherElements``/``ScatterElements`` as int32.

    torch writes every index as int64; onnxruntime takes int32 indices for these ops and reads
    half the bytes. An int64 initializer is narrowed when all its values fit in int32 and every
    use is the indices input of one of those ops, directly or through ``Expand``/``Reshape``
    (whose outputs in turn are used only so).

    Returns:
        ``(ModelProto, number of initializers narrowed)`` (the proto is changed in place).
    """
    from onnx import TensorProto, numpy_helper

    g = model_proto.graph
    consumers: dict[str, list] = {}
    for n in g.node:
        for k, i in enumerate(n.input):
            consumers.setdefault(i, []).append((n, k))
    graph_out = {o.name for o in g.output}

    def index_only(name: str, depth: int = 0) -> bool:
        uses = consumers.get(name, [])
        if not uses or name in graph_out or depth > 4:
            return False
        for n, k in uses:
            if _INDEX_INPUT.get(n.op_type) == k:
                continue
            if n.op_type in ("Expand", "Reshape") and k == 0 and index_only(n.output[0],
                                                                            depth + 1):
                continue
            return False
        return True

    count = 0
    for i, t in enumerate(g.initializer):
        if t.data_type != TensorProto.INT64 or not index_only(t.name):
            continue
        a = numpy_helper.to_array(t)
        if a.size and (a.min() < -(2**31) or a.max() >= 2**31):
            continue
        g.initializer[i].CopyFrom(numpy_helper.from_array(a.astype(np.int32), t.name))
        count += 1
    if count:
        # value_info entries of the narrowed tensors (and the Expand/Reshape outputs) are stale
        del g.value_info[:]
    return model_proto, count


def bypass_batch_expand(model_proto):
    """Skip the per-call copy of index buffers broadcast to the batch when the batch is 1.

    ``torch.gather`` over a fixed index buffer exports as ``GatherElements(x,
    Expand(index, shape))``: onnxruntime then copies the whole buffer on every call (for the
    frozen transfer model at 1024^2 about a third of the run time). Each such pair whose index
    is an initializer becomes ``If(batch == 1, GatherElements(x, index),
    GatherElements(x, Expand(index, shape)))`` -- the same values, with no copy in the common
    single-frame case.

    Returns:
        ``(ModelProto, number of gathers rewritten)`` (the proto is changed in place).
    """
    from onnx import TensorProto, helper

    g = model_proto.graph
    inits = {t.name for t in g.initializer}
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    producer = {o: n for n in g.node for o in n.output}
    x_in = g.input[0].name
    pre = [helper.make_node("Shape", [x_in], ["_bx_shape"], start=0, end=1),
           helper.make_node("Constant", [], ["_bx_one"],
                            value=helper.make_tensor("_bx_one_v", TensorProto.INT64, [1], [1])),
           helper.make_node("Equal", ["_bx_shape", "_bx_one"], ["_bx_eq"]),
           helper.make_node("Squeeze", ["_bx_eq"], ["_bx_cond"])]
    new_nodes, moved = [], set()
    for n in g.node:
        ex = producer.get(n.input[1]) if n.op_type == "GatherElements" else None
        if (ex is None or ex.op_type != "Expand" or ex.input[0] not in inits
                or len(consumers.get(ex.output[0], [])) != 1):
            new_nodes.append(n)
            continue
        out = n.output[0]
        attrs = list(n.attribute)
        g1 = helper.make_graph([helper.make_node("GatherElements", [n.input[0], ex.input[0]],
                                                 [out + "_b1"])], f"{n.name}_b1", [],
                               [helper.make_empty_tensor_value_info(out + "_b1")])
        g1.node[0].attribute.extend(attrs)
        gn = helper.make_graph([helper.make_node("GatherElements", [n.input[0], ex.output[0]],
                                                 [out + "_bn"])], f"{n.name}_bn", [],
                               [helper.make_empty_tensor_value_info(out + "_bn")])
        gn.node[0].attribute.extend(attrs)
        # the Expand moves into the else branch (it reads outer-scope names)
        gn.node.insert(0, ex)
        new_nodes.append(helper.make_node("If", ["_bx_cond"], [out], then_branch=g1,
                                          else_branch=gn, name=f"{n.name}_if"))
        moved.add(ex.output[0])
    if moved:
        keep = [n for n in new_nodes if not (n.op_type == "Expand" and n.output[0] in moved)]
        del g.node[:]
        g.node.extend(pre + keep)
    return model_proto, len(moved)
