"""The planner's int8 variants: dynamic quantisation of a whole graph (planner.int8.onnx) or of the
rerank graph's first pass only (planner.int8_rerank.onnx), as `vadv2-export` writes them before
their parity gate."""

from __future__ import annotations

from pathlib import Path


def quantize_int8(src: Path, dst: Path, nodes: list[str] | None = None) -> None:
    """Dynamic int8 (weights per tensor, activations per run) of `nodes`, or of every MatMul/Gemm."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, nodes_to_quantize=nodes)


def quantize_first_pass(src: Path, dst: Path, vocab_size: int) -> None:
    """Quantises RerankPlannerGraph's first pass only: the MatMul/Gemm nodes the TopK depends on
    and the exact pass does not. The exporter deduplicates equal initializers, so the two passes
    read the same weight tensors; the exact pass gets its own copies first, or quantising the
    first pass's weights would change its too (measured: candidate logits off by 0.17)."""
    import onnx

    model = onnx.load(str(src))
    graph = model.graph
    producer = {o: n for n in graph.node for o in n.output}
    inits = {i.name: i for i in graph.initializer}

    def ancestors(starts, stop: str | None = None) -> set[str]:
        seen, stack = set(), list(starts)
        while stack:
            node = stack.pop()
            if node.name == stop:
                continue
            for name in node.input:
                src_node = producer.get(name)
                if src_node is not None and src_node.name not in seen:
                    seen.add(src_node.name)
                    stack.append(src_node)
        return seen

    topk = next(n for n in graph.node if n.op_type == "TopK")
    exact = ancestors([producer["candidate_logits"]], stop=topk.name)  # the rescoring pass, up to the TopK
    first = ancestors([topk]) - exact
    # Only the products over the whole vocabulary pay for int8's per-call activation scaling: the
    # key/value projections of the few scene tokens and the score head's last (D -> 1) product
    # stay fp32 (cheaper so, and exact).
    over_vocab = {i for i in inits if vocab_size in inits[i].dims}  # the planning tokens, folded or not
    for node in graph.node:  # topological order: whatever these feed
        if any(i in over_vocab for i in node.input):
            over_vocab.update(node.output)
    nodes = [
        n.name
        for n in graph.node
        if n.op_type in ("MatMul", "Gemm")
        and n.name in first
        and n.input[0] in over_vocab
        and not (n.input[1] in inits and inits[n.input[1]].dims[-1] == 1)
    ]
    if not nodes:  # quantize_dynamic reads an empty list as "quantise everything"
        raise ValueError(f"{src}: no first-pass MatMul found before the TopK")
    quantised = set(nodes)
    shared = {i for n in graph.node if n.name in quantised for i in n.input if i in inits}
    for node in graph.node:
        if node.name in exact:
            for j, name in enumerate(node.input):
                if name in shared:
                    if f"{name}__exact" not in inits:
                        own = onnx.TensorProto()
                        own.CopyFrom(inits[name])
                        own.name = f"{name}__exact"
                        graph.initializer.append(own)
                        inits[own.name] = own
                    node.input[j] = f"{name}__exact"
    onnx.save(model, str(src))
    quantize_int8(src, dst, nodes)
