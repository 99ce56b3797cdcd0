import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from vadv2.contract.manifest import Manifest, sha256_file
from vadv2.exporter.export import main as export_main
from vadv2.exporter.graphs import RERANK_K
from vadv2.models.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def exported(tiny_model_dir):
    return tiny_model_dir


def _ancestors(graph, node_name_to_node, output_names, input_names):
    """Graph inputs reachable backwards from the given tensor names."""
    producers = {o: n for n in graph.node for o in n.output}
    seen, stack, found = set(), list(output_names), set()
    while stack:
        t = stack.pop()
        if t in seen:
            continue
        seen.add(t)
        if t in input_names:
            found.add(t)
        if t in producers:
            stack.extend(producers[t].input)
    return found


def test_directory_layout_and_manifest(exported, tiny_checkpoint):
    manifest = Manifest.load(exported)  # checks every file against its checksum
    assert manifest.name == "vadv2" and manifest.version == "1"
    assert set(manifest.files) >= {
        "planner",
        "encoder",
        "vocabulary",
        "planner_int8",
        "planner_optimized",
        "encoder_optimized",
    }
    assert manifest.source_checkpoint.sha256 == sha256_file(tiny_checkpoint)
    model, _ = load_checkpoint(tiny_checkpoint)
    assert manifest.config == model.config  # each fact once: classes, fields and groups come from here
    assert "scene_groups" not in json.loads((exported / "manifest.json").read_text())
    assert {s.name for s in manifest.planner.inputs} >= {
        "agent_tokens",
        "agent_mask",
        "navi",
        "ego_state",
        "candidates",
    }
    assert manifest.versions["onnxruntime"] and manifest.opset >= 17
    parity = manifest.parity
    assert parity.source == "validation samples"
    fp32 = parity.planner_fp32
    assert fp32.top1_agreement == 1.0 and fp32.max_abs_logit_diff < 1e-3 and not fp32.gate_failures()
    assert fp32.samples == parity.encoder.samples > 0 and fp32.delta_top1_probability_p99 < 1e-4
    assert fp32.decision_flips == 0
    int8 = parity.planner_int8  # written with --force; the figures say whether it passed the gate
    assert 0 <= int8.top1_agreement <= int8.near_tie_agreement <= 1
    assert int8.forced == bool(int8.gate_failures())
    vocab = np.load(exported / "vocabulary.npy")
    np.testing.assert_array_equal(vocab, model.vocabulary.numpy())


def test_planner_graph_encodes_no_vocabulary_at_run_time(exported):
    model = onnx.load(str(exported / "planner.onnx"))
    graph = model.graph
    inputs = {i.name for i in graph.input}
    trig = [n for n in graph.node if n.op_type in ("Sin", "Cos")]
    # Sinusoids exist only for the run-time candidates: every one depends on that input alone.
    for node in trig:
        assert _ancestors(graph, None, node.input, inputs) == {"candidates"}, node.name
    # The vocabulary's embeddings are a constant of the graph, and nothing is computed from
    # constants alone (the first stage's query projection of the vocabulary is folded too).
    n, d = 64, 32
    shapes = [tuple(init.dims) for init in graph.initializer]
    assert (n, d) in shapes
    constants = {init.name for init in graph.initializer} | {
        o for node in graph.node if node.op_type == "Constant" for o in node.output
    }
    for node in graph.node:
        if node.op_type in ("MatMul", "Gemm", "Add", "Mul", "Relu"):
            assert not all(i in constants for i in node.input if i), (
                f"{node.op_type} {node.name} computes from constants only"
            )


def test_dynamic_batch_and_token_counts(exported, tiny):
    sess = ort.InferenceSession(str(exported / "planner.onnx"), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    for b, m, k in [(1, 3, 0), (5, 11, 4)]:
        feeds = {
            "navi": np.eye(len(tiny.navi_classes), dtype=np.float32)[[0] * b],
            "ego_state": rng.normal(size=(b, 5)).astype(np.float32),
            "candidates": rng.normal(size=(b, k, tiny.num_waypoints, 2)).astype(np.float32),
        }
        for g in tiny.active_groups:
            feeds[f"{g.name}_tokens"] = rng.normal(size=(b, m, tiny.d_model)).astype(np.float32)
            feeds[f"{g.name}_mask"] = np.ones((b, m), bool)
        logits, probs, cand_logits, cand_probs = sess.run(None, feeds)
        assert logits.shape == (b, tiny.vocab_size) and cand_logits.shape == (b, k)
        np.testing.assert_allclose(probs.sum(-1) + cand_probs.sum(-1), 1.0, rtol=1e-5)


def test_candidate_equal_to_vocabulary_entry_scores_the_same(exported, tiny):
    sess = ort.InferenceSession(str(exported / "planner.onnx"), providers=["CPUExecutionProvider"])
    vocab = np.load(exported / "vocabulary.npy")
    rng = np.random.default_rng(1)
    feeds = {
        "navi": np.eye(len(tiny.navi_classes), dtype=np.float32)[[0, 1]],
        "ego_state": rng.normal(size=(2, 5)).astype(np.float32),
        "candidates": np.stack([vocab[[3, 10]], vocab[[7, 7]]]),
    }
    for g in tiny.active_groups:
        feeds[f"{g.name}_tokens"] = rng.normal(size=(2, 6, tiny.d_model)).astype(np.float32)
        feeds[f"{g.name}_mask"] = np.ones((2, 6), bool)
    logits, probs, cand_logits, cand_probs = sess.run(None, feeds)
    np.testing.assert_allclose(cand_logits[0], logits[0, [3, 10]], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cand_probs[1], probs[1, [7, 7]], rtol=1e-4, atol=1e-6)


def test_encoder_graph_matches_pytorch(exported, tiny_checkpoint, tiny):
    model, _ = load_checkpoint(tiny_checkpoint)
    images = np.random.default_rng(2).integers(
        0, 256, (3, tiny.image_history, tiny.image_height, tiny.image_width), dtype=np.uint8
    )
    sess = ort.InferenceSession(str(exported / "encoder.opt.onnx"), providers=["CPUExecutionProvider"])
    out = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"images": images}), strict=True))
    with torch.no_grad():
        scene, pred = model.scene_encoder(torch.from_numpy(images))
    np.testing.assert_allclose(out["image_tokens"], scene.tokens["image"].numpy(), atol=1e-4)
    np.testing.assert_allclose(out["agent_boxes"], pred["agent_boxes"].numpy(), atol=1e-3)


def test_bad_inputs_give_one_line_and_nonzero_exit(tmp_path, capsys, tiny_checkpoint):
    assert export_main([str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage")
    assert export_main([str(junk), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("vadv2-export: error:") for line in err)
    assert export_main([str(tiny_checkpoint), "--out", str(tmp_path), "--version", "7"]) == 0
    assert export_main([str(tiny_checkpoint), "--out", str(tmp_path), "--version", "7"]) == 2
    assert "already exists" in capsys.readouterr().err
    for bad in ("0.005", "11", "nan"):  # a tolerance the service could not refine with
        with pytest.raises(SystemExit):
            export_main([str(tiny_checkpoint), "--out", str(tmp_path), "--refine-tolerance", bad])
    assert "--refine-tolerance" in capsys.readouterr().err


def test_int8_is_written_only_where_it_passes_the_gate(tiny_checkpoint, tiny_data, tmp_path):
    from vadv2.exporter.export import main as export

    assert (
        export(
            [
                *[
                    str(tiny_checkpoint),
                    "--out",
                    str(tmp_path),
                    "--data",
                    str(tiny_data),
                    "--parity-samples",
                    "32",
                ],
                *["--threshold", "0.05", "--conflict-threshold", "0.1", "--refine-tolerance", "1.5"],
            ]
        )
        == 0
    )
    manifest = Manifest.load(tmp_path / "vadv2" / "1")
    # The model's switching rule and post-solver, for the service; parity counts flipped decisions at the rule.
    assert (manifest.switching.confidence_threshold, manifest.switching.conflict_threshold) == (0.05, 0.1)
    assert manifest.post_solver.refine_tolerance == 1.5
    fp32 = manifest.parity.planner_fp32
    assert fp32.threshold == 0.05 and fp32.conflict_threshold == 0.1
    assert fp32.conflict_decision_flips == 0 and fp32.delta_conflict_mass_p99 < 1e-4
    passed = {}
    for variant in ("int8", "int8_rerank"):
        figures = getattr(manifest.parity, f"planner_{variant}")
        passed[variant] = not figures.gate_failures()
        assert not figures.forced and (manifest.variant_problem(variant) is None) == passed[variant]
        assert (f"planner_{variant}" in manifest.files) == passed[variant]
        assert (tmp_path / "vadv2" / "1" / f"planner.{variant}.onnx").exists() == passed[variant]
    assert manifest.parity.rerank_k == min(RERANK_K, manifest.config.vocab_size)
    assert not (tmp_path / "vadv2" / "1" / "planner.rerank.fp32.onnx").exists()  # the intermediate


def test_int8_rerank_scores_its_top_entries_and_the_candidates_in_fp32(tiny_model, tmp_path):
    """RerankPlannerGraph with its first pass quantised: k entries (and every candidate) carry
    fp32's logits, the rest the quantised pass's; one softmax spans all."""
    from vadv2.exporter.export import _planner_example, export_graph
    from vadv2.exporter.graphs import PlannerGraph, RerankPlannerGraph, planner_inputs, planner_outputs
    from vadv2.exporter.parity import parity_inputs
    from vadv2.exporter.quantize import quantize_first_pass

    model = tiny_model.float().eval()
    inputs = parity_inputs(model, None, 4)
    example = _planner_example(model, inputs)
    specs = planner_inputs(model), planner_outputs(model)
    export_graph(PlannerGraph(model), example, *specs, tmp_path / "fp32.onnx")
    export_graph(RerankPlannerGraph(model, k=8), example, *specs, tmp_path / "fused.onnx")
    quantize_first_pass(tmp_path / "fused.onnx", tmp_path / "int8_rerank.onnx", model.config.vocab_size)
    graph = onnx.load(str(tmp_path / "int8_rerank.onnx")).graph
    # Both passes, one quantised; the score head's last (D -> 1) product stays fp32 in both.
    assert {"MatMulInteger", "MatMul", "TopK"} <= {n.op_type for n in graph.node}
    quantised = [n.name for n in graph.node if n.op_type == "MatMulInteger"]
    assert any("ffn" in q for q in quantised) and not any("score.2" in q for q in quantised), quantised
    # The k entries' planning tokens are gathered, not encoded again: sinusoids see candidates only.
    names = {i.name for i in graph.input}
    for node in (n for n in graph.node if n.op_type in ("Sin", "Cos")):
        assert _ancestors(graph, None, node.input, names) == {"candidates"}, node.name
    feeds = {s["name"]: t.numpy() for s, t in zip(specs[0], example, strict=True)}
    fp32, rerank = (ort.InferenceSession(str(tmp_path / f)) for f in ("fp32.onnx", "int8_rerank.onnx"))
    for k in (feeds["candidates"].shape[1], 0):  # with candidates, and none (the common call)
        feeds["candidates"] = feeds["candidates"][:, :k]
        exact = fp32.run(None, feeds)
        logits, probs, cand_logits, cand_probs = rerank.run(None, feeds)
        assert cand_logits.shape == (logits.shape[0], k)
        np.testing.assert_allclose(cand_logits, exact[2], atol=1e-4)
        same = np.isclose(logits, exact[0], atol=1e-4).sum(axis=1)
        assert (same >= 8).all() and (same < logits.shape[1]).all(), same
        np.testing.assert_allclose(probs.sum(1) + cand_probs.sum(1), 1.0, atol=1e-5)
