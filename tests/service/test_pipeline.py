"""decode and encode, the request pipeline's plain functions, without onnxruntime: a ModelInfo
for the tiny config (groups map 4, agent 4, image 32; D = 32; N = 64 trajectories of T = 6
waypoints) and synthetic model outputs in place of the planner graph's."""

from __future__ import annotations

import base64
import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError
from vadv2_client.codec import to_base64, write_safetensors

from vadv2.contract.config import tiny_config
from vadv2.contract.features import FeatureSpec, InputError
from vadv2.contract.manifest import Manifest, PostSolver, Switching
from vadv2.service.decoding import SAFETENSORS, decode_plan_body
from vadv2.service.engine import ModelInfo
from vadv2.service.lineup import Lineup
from vadv2.service.pipeline import PlanJob, decode
from vadv2.service.protocol import ImagePlanRequest, PlanRequest, ScenePlanRequest
from vadv2.service.response import encode
from vadv2.service.settings import Settings

CONFIG = tiny_config()
N, T, D = CONFIG.vocab_size, CONFIG.num_waypoints, CONFIG.d_model
GROUPS = [("map", 4), ("agent", 4), ("image", 32)]
EGO = {"speed": 12.0, "accel_x": 0.5, "accel_y": -0.25, "yaw_rate": 0.01, "steering": 0.02}


@pytest.fixture(scope="module")
def info() -> ModelInfo:
    # decode / encode read the manifest's name, version, checksum and config only; the rest of a
    # manifest (graph specs, files, parity) describes the ONNX files these tests do not load.
    manifest = Manifest.model_construct(name="tiny", version="7", checksum="c0ffee", config=CONFIG)
    steps = (np.arange(T) + 1) * CONFIG.dt
    speeds = np.linspace(0.0, 30.0, N)
    vocabulary = np.stack([speeds[:, None] * steps, np.broadcast_to(speeds[:, None] / 10, (N, T))], -1)
    info = ModelInfo(
        manifest=manifest,
        vocabulary=vocabulary.astype(np.float32),
        spec=FeatureSpec.from_config(CONFIG),
        groups=[(g.name, g.size) for g in CONFIG.active_groups],
    )
    assert info.groups == GROUPS and info.d_model == D
    return info


@pytest.fixture(scope="module")
def settings(tmp_path_factory) -> Settings:
    model_dir = tmp_path_factory.mktemp("model")
    (model_dir / "manifest.json").write_text("{}")  # Settings checks only that the file exists
    return Settings(
        model_dir=model_dir, confidence_threshold=0.15, threshold_min=0.0, threshold_max=0.5,
        max_top_k=64, max_candidates=256, deadline_ms=2000.0,
    )  # fmt: skip


def tokens(m: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(m, D)).astype(np.float32)


def scene_body(**changes) -> dict:
    body = {
        "navi": "turn_left",
        "ego_state": EGO,
        "scene": {
            "map": {"tokens": tokens(4, 0).tolist(), "mask": [True, True, False, True]},
            "agent": {"tokens": tokens(4, 1).tolist()},
            "image": {"tokens": tokens(32, 2).tolist()},
        },
    }
    body.update(changes)
    return body


def scene_job(info, settings, arrival=50.0, **changes) -> PlanJob:
    return decode(ScenePlanRequest.model_validate(scene_body(**changes)), {}, info, settings, arrival)


# ---------------------------------------------------------------------------------------- decode


def test_decode_scene_per_group(info, settings):
    candidates = np.random.default_rng(3).uniform(-20, 20, (2, T, 2)).astype(np.float32)
    job = scene_job(info, settings, arrival=50.0, candidates=candidates.tolist(), top_k=3, request_id="r1")
    assert list(job.scene) == ["map", "agent", "image"]  # cascade order
    for (name, size), seed in zip(GROUPS, range(3), strict=True):
        t, m = job.scene[name]
        assert t.dtype == np.float32 and t.shape == (size, D)
        np.testing.assert_array_equal(t, tokens(size, seed))
        assert m.dtype == np.bool_ and m.shape == (size,)
    np.testing.assert_array_equal(job.scene["map"][1], [True, True, False, True])
    assert job.scene["agent"][1].all()  # an omitted mask is all real tokens
    np.testing.assert_array_equal(job.navi, np.eye(6, dtype=np.float32)[1])  # turn_left
    np.testing.assert_array_equal(job.ego_state, np.float32([12.0, 0.5, -0.25, 0.01, 0.02]))  # field order
    assert job.ego_state.dtype == np.float32
    np.testing.assert_array_equal(job.candidates, candidates)
    assert job.num_candidates == 2 and job.images is None
    assert (job.request_id, job.top_k, job.threshold) == ("r1", 3, 0.15)
    assert job.deadline == pytest.approx(52.0)  # arrival + the server's 2000 ms
    assert job.return_distribution is False and job.rule_filter is False


def test_decode_defaults_and_overrides(info, settings):
    job = scene_job(info, settings)
    assert job.candidates.shape == (0, T, 2)  # no candidates: an empty (0, T, 2), not None
    assert len(job.request_id) == 32 and job.request_id != scene_job(info, settings).request_id
    job = scene_job(info, settings, arrival=1.0, deadline_ms=250, confidence_threshold=0.3, candidates=[])
    assert job.deadline == pytest.approx(1.25) and job.threshold == 0.3
    assert job.candidates.shape == (0, T, 2)


def test_decode_ungrouped_tokens_split_in_cascade_order(info, settings):
    flat = tokens(40, 9)
    mask = np.arange(40) % 3 != 0
    req = ScenePlanRequest.model_validate(
        {
            "navi": 0,
            "ego_state": list(EGO.values()),
            "scene_tokens": flat.tolist(),
            "scene_mask": mask.tolist(),
        }
    )
    job = decode(req, {}, info, settings, 0.0)
    np.testing.assert_array_equal(job.scene["map"][0], flat[:4])
    np.testing.assert_array_equal(job.scene["agent"][0], flat[4:8])
    np.testing.assert_array_equal(job.scene["image"][0], flat[8:])
    np.testing.assert_array_equal(np.concatenate([job.scene[g][1] for g, _ in GROUPS]), mask)


def test_decode_safetensors_body(info, settings):
    # The binary form end to end through the plain decoder: SDK writer, tensors reader, decode.
    arrays = {f"{g}_tokens": tokens(m, i) for i, (g, m) in enumerate(GROUPS)}
    arrays["agent_mask"] = np.array([True, False, True, True])
    arrays["candidates"] = np.ones((1, T, 2), np.float32)
    body = write_safetensors(arrays, {"navi": "go_straight", "ego_state": "[1, 2, 3, 4, 5]", "top_k": "2"})
    job = decode_plan_body(body, SAFETENSORS, 3.0, lineup=Lineup.of(info), settings=settings)
    for g, _ in GROUPS:
        np.testing.assert_array_equal(job.scene[g][0], arrays[f"{g}_tokens"])
    np.testing.assert_array_equal(job.scene["agent"][1], arrays["agent_mask"])
    assert job.scene["map"][1].all()
    np.testing.assert_array_equal(job.navi, np.eye(6, dtype=np.float32)[2])
    np.testing.assert_array_equal(job.ego_state, [1, 2, 3, 4, 5])
    assert job.top_k == 2 and job.num_candidates == 1


def test_decode_json_body_with_a_byte_order_mark_and_no_infinite_deadline(info, settings):
    # JSON bodies go through pydantic's parser: a UTF-8 BOM is allowed (RFC 8259), a deadline of
    # 1e400 ms (infinite: it would hold a queue slot forever) is refused naming the field.
    body = {"scene": grouped(), "navi": 0, "ego_state": EGO}
    job = decode_plan_body(
        b"\xef\xbb\xbf" + json.dumps(body).encode(),
        "application/json",
        3.0,
        lineup=Lineup.of(info),
        settings=settings,
    )
    np.testing.assert_allclose(job.scene["map"][0], tokens(4, 0))
    with pytest.raises(InputError) as e:
        decode_plan_body(json.dumps(body).replace('"navi"', '"deadline_ms": 1e400, "navi"', 1).encode(),
                         "application/json", 3.0, lineup=Lineup.of(info), settings=settings)  # fmt: skip
    assert e.value.field == "deadline_ms", e.value


def grouped(**groups) -> dict:
    """A `scene` value with the default groups, some replaced."""
    scene = {"map": {"tokens": tokens(4, 0).tolist()}, "agent": {"tokens": tokens(4, 1).tolist()},
             "image": {"tokens": tokens(32, 2).tolist()}}  # fmt: skip
    scene.update(groups)
    return {k: v for k, v in scene.items() if v is not None}


@pytest.mark.parametrize(
    "changes, field, fragment",
    [
        ({"scene": grouped(map={"tokens": tokens(4, 0)[:, :31].tolist()})}, "scene.map.tokens",
         "expected shape (M, 32) with 1 <= M <= 1024, got [4, 31]"),
        ({"scene": grouped(image={"tokens": tokens(1025, 0).tolist()})}, "scene.image.tokens",
         "expected shape (M, 32) with 1 <= M <= 1024, got [1025, 32]"),
        ({"scene": grouped(agent={"tokens": []})}, "scene.agent.tokens", "expected 2 dimensions, got shape [0]"),
        ({"scene": grouped(map={"tokens": (tokens(4, 0) * 1e5).tolist()})}, "scene.map.tokens",
         "values beyond +-10000"),
        # Checked as sent: float32 rounds 10000.0004 to 10000 and 1000.00003 to 1000.
        ({"scene": grouped(map={"tokens": np.full((4, 32), 10000.0004).tolist()})}, "scene.map.tokens",
         "values beyond +-10000"),
        ({"scene": grouped(agent={"tokens": tokens(4, 1).tolist(), "mask": [True] * 3})}, "scene.agent.mask",
         "expected shape (4,) to match the tokens, got [3]"),
        ({"scene": grouped(image=None)}, "scene", "expected exactly the groups ['map', 'agent', 'image']; got ['agent', 'map']"),
        ({"scene": grouped(traffic_element={"tokens": tokens(1, 0).tolist()})}, "scene", "expected exactly the groups"),
        ({"scene_tokens": tokens(40, 0).tolist()}, "scene_tokens", "either per group (scene) or ungrouped"),
        ({"scene": None, "scene_tokens": tokens(39, 0).tolist()}, "scene_tokens",
         "ungrouped tokens must hold the default group sizes {'map': 4, 'agent': 4, 'image': 32} (40 in all), got 39"),
        ({"scene": None}, "scene", "send exactly one of an encoded scene"),
        # A mask of the other form would be ignored and its padding read as real tokens.
        ({"scene_mask": [False] * 40}, "scene_mask", "goes with ungrouped scene_tokens"),
        ({"candidates": np.zeros((2, 5, 2)).tolist()}, "candidates", "expected shape (K, 6, 2) with K <= 256, got [2, 5, 2]"),
        ({"candidates": to_base64(np.zeros((T, 2), np.float32))}, "candidates", "expected 3 dimensions, got shape [6, 2]"),
        ({"candidates": np.full((1, T, 2), 2000.0).tolist()}, "candidates", "values beyond +-1000"),
        ({"candidates": np.full((1, T, 2), -1000.00003).tolist()}, "candidates", "values beyond +-1000"),
        ({"navi": [1e39, 0, 0, 0, 0, 0]}, "navi", "values beyond the float32 range"),
        ({"previous_plan": np.zeros((3, 2)).tolist()}, "previous_plan", "expected (M, 3) rows of t, x, y with 1 <= M <= 64, got [3, 2]"),
        ({"previous_plan": np.full((2, 3), 5000.0).tolist()}, "previous_plan", "values beyond +-1000"),
        ({"previous_plan": [[0.5, 1.0, float("nan")]]}, "previous_plan", "contains NaN or Inf"),
        ({"top_k": 65}, "top_k", "must be between 1 and 64"),
        ({"confidence_threshold": 0.9}, "confidence_threshold", "within the server's range [0.0, 0.5]"),
        ({"navi": "fly"}, "navi", "unknown navigation command 'fly'"),
        ({"navi": 6}, "navi", "navigation index 6 out of range 0..5"),
        ({"navi": [1.0, 1.0, 0, 0, 0, 0]}, "navi", "a one-hot navi must have 6 non-negative entries summing to 1"),
        ({"ego_state": {"speed": 1.0}}, "ego_state", "missing ['accel_x', 'accel_y', 'yaw_rate', 'steering']"),
        ({"ego_state": [1.0, 2.0]}, "ego_state", "expected 5 values"),
        ({"ego_state": [2e4, 0, 0, 0, 0]}, "ego_state", "values beyond +-10000"),
        ({"ego_state": [0, 0, 0, 0, -10000.0004]}, "ego_state", "values beyond +-10000"),
    ],
)  # fmt: skip
def test_decode_refusals_name_the_field(info, settings, changes, field, fragment):
    with pytest.raises(InputError) as e:
        scene_job(info, settings, **changes)
    assert e.value.field == field, e.value
    assert fragment in e.value.message, e.value.message


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_decode_refuses_non_finite_tokens_from_arrays(info, settings, bad):
    arrays = {f"{g}_tokens": tokens(m, 0) for g, m in GROUPS}
    arrays["agent_tokens"][2, 5] = bad
    with pytest.raises(InputError) as e:
        decode(PlanRequest(navi=0, ego_state=list(EGO.values())), arrays, info, settings, 0.0)
    assert (e.value.field, e.value.message) == ("scene.agent.tokens", "contains NaN or Inf")


def test_rule_filter_needs_images(info, settings):
    arrays = {f"{g}_tokens": tokens(m, 0) for g, m in GROUPS}
    with pytest.raises(InputError) as e:
        decode(
            PlanRequest(navi=0, ego_state=list(EGO.values()), rule_filter=True), arrays, info, settings, 0.0
        )
    assert e.value.field == "rule_filter" and "needs images" in e.value.message


def png(pixels: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def test_decode_image_frames(info, settings):
    frames = np.random.default_rng(0).integers(0, 256, (2, 32, 64), np.uint8)
    req = ImagePlanRequest.model_validate({"navi": 0, "ego_state": EGO, "images": [png(f) for f in frames]})
    job = decode(req, {}, info, settings, 0.0)
    assert job.scene is None and job.images.dtype == np.uint8
    np.testing.assert_array_equal(job.images, frames)  # oldest first, lossless


def test_the_models_own_switching_rule_decides_unless_the_server_or_the_request_sets_one(info, settings):
    # A rule outside the range requests may ask for (threshold_max 0.5) is still the model's to set.
    own = Switching(confidence_threshold=0.6, conflict_threshold=0.1)
    manifest = Manifest.model_construct(
        name="tiny", version="8", checksum="c0ffee", config=CONFIG, switching=own
    )
    info8 = replace(info, manifest=manifest)
    unset = Settings(model_dir=settings.model_dir)
    frames = [png(f) for f in np.zeros((2, 32, 64), np.uint8)]
    image_req = ImagePlanRequest.model_validate({"navi": 0, "ego_state": EGO, "images": frames})

    job = decode(image_req, {}, info8, unset, 0.0)
    assert (job.threshold, job.conflict_threshold) == (0.6, 0.1)
    assert scene_job(info8, unset).conflict_threshold is None  # no conflict mass without images
    assert scene_job(info8, settings).threshold == 0.15  # the server's setting wins over the model's
    server = Settings(model_dir=settings.model_dir, conflict_threshold=0.3)
    assert decode(image_req, {}, info8, server, 0.0).conflict_threshold == 0.3
    assert scene_job(info8, unset, confidence_threshold=0.25).threshold == 0.25  # and the request's over both
    with pytest.raises(InputError) as exc:
        scene_job(info8, unset, confidence_threshold=0.6)
    assert exc.value.field == "confidence_threshold"
    # An export from before the rule was recorded keeps the old global default.
    assert (
        scene_job(info, unset).threshold == 0.2
        and decode(image_req, {}, info, unset, 0.0).conflict_threshold == 1.0
    )


@pytest.mark.parametrize(
    "images, field, fragment",
    [
        (lambda f: [png(f[0])], "images", "expected 2 encoded frames (oldest first), got 1"),
        (lambda f: [png(f[0]), png(f[1][:, :32])], "images[1]", "expected a 64x32 (width x height) image, got 32x32"),
        (lambda f: f[:, :, :32].tolist(), "images", "expected shape [2, 32, 64] (history, height, width), got [2, 32, 32]"),
    ],
)  # fmt: skip
def test_decode_refuses_bad_image_stacks(info, settings, images, field, fragment):
    frames = np.zeros((2, 32, 64), np.uint8)
    req = ImagePlanRequest.model_validate({"navi": 0, "ego_state": EGO, "images": images(frames)})
    with pytest.raises(InputError) as e:
        decode(req, {}, info, settings, 0.0)
    assert e.value.field == field and fragment in e.value.message, e.value


# ---------------------------------------------------------------------------------------- encode


def outputs(vocab_probs: np.ndarray, cand_probs: np.ndarray) -> dict[str, np.ndarray]:
    """One job's row of the planner's outputs, as run_batch hands it to encode."""
    vocab_probs, cand_probs = np.asarray(vocab_probs, np.float32), np.asarray(cand_probs, np.float32)
    return {
        "logits": np.log(np.maximum(vocab_probs, 1e-12)),
        "probabilities": vocab_probs,
        "candidate_logits": np.log(np.maximum(cand_probs, 1e-12)),
        "candidate_probabilities": cand_probs,
    }


def peaked() -> tuple[np.ndarray, np.ndarray]:
    """vocabulary 7: 0.3, candidate 1: 0.2, vocabulary 2: 0.1, candidate 0: 0.05, the rest even."""
    vocab = np.full(N, 0.35 / (N - 2))
    vocab[7], vocab[2] = 0.3, 0.1
    return vocab, np.array([0.05, 0.2])


@pytest.fixture
def job_with_candidates(info, settings):
    candidates = np.random.default_rng(4).uniform(-10, 10, (2, T, 2)).astype(np.float32)
    return scene_job(info, settings, arrival=10.0, candidates=candidates.tolist(), top_k=3, request_id="e1")


def test_encode_ranks_by_probability_with_waypoints(info, job_with_candidates):
    job = job_with_candidates
    job.timings.update(planner_ms=4.0, batch_size=3)
    resp = encode(job, outputs(*peaked()), info, started=job.arrival + 0.010)
    assert resp.request_id == "e1"
    got = [(t.rank, t.source, t.index) for t in resp.trajectories]
    assert got == [(1, "vocabulary", 7), (2, "candidate", 1), (3, "vocabulary", 2)]
    assert [t.probability for t in resp.trajectories] == pytest.approx([0.3, 0.2, 0.1])
    steps = (np.arange(T) + 1) * CONFIG.dt
    for traj, expected in zip(
        resp.trajectories, [info.vocabulary[7], job.candidates[1], info.vocabulary[2]], strict=True
    ):
        np.testing.assert_allclose([[w.x, w.y] for w in traj.waypoints], expected)
        np.testing.assert_allclose([w.t for w in traj.waypoints], steps)
    assert (resp.model.name, resp.model.version, resp.model.checksum) == ("tiny", "7", "c0ffee")
    assert resp.distribution is None and resp.rule_filter is None
    assert resp.timings.batch_size == 3 and resp.timings.planner_ms == 4.0
    assert resp.timings.queue_ms == pytest.approx(max(10.0 - job.decode_ms, 0.0))


def test_encode_confidence_and_learned_decision(info, job_with_candidates):
    vocab, cand = peaked()
    resp = encode(job_with_candidates, outputs(vocab, cand), info, started=10.0)
    probs = np.concatenate([vocab, cand]).astype(np.float32)
    assert resp.confidence.top1 == float(probs.max())
    assert resp.confidence.margin == pytest.approx(0.1, abs=1e-6)
    entropy = -(probs * np.log(probs)).sum() / math.log(N + 2)
    assert resp.confidence.normalized_entropy == pytest.approx(entropy, rel=1e-5)
    assert resp.decision.use == "learned" and resp.decision.threshold == 0.15
    assert resp.decision.reason == "top-1 probability 0.3000 >= threshold 0.1500"


def test_encode_falls_back_below_the_threshold(info, settings):
    job = scene_job(info, settings, confidence_threshold=0.4)
    vocab = np.full(N, 0.7 / (N - 1))
    vocab[5] = 0.3
    resp = encode(job, outputs(vocab, []), info, started=50.0)
    assert resp.decision.use == "fallback" and resp.decision.threshold == 0.4
    assert resp.decision.reason == "top-1 probability 0.3000 < threshold 0.4000"
    # The ranking is still returned: the fallback planner may use it.
    assert resp.trajectories[0].index == 5 and len(resp.trajectories) == 5


def test_encode_threshold_is_inclusive(info, settings):
    job = scene_job(info, settings, confidence_threshold=0.25)  # 0.25 is exact in float32
    vocab = np.full(N, 0.75 / (N - 1))
    vocab[0] = 0.25
    resp = encode(job, outputs(vocab, []), info, started=50.0)
    assert resp.confidence.top1 == 0.25 and resp.decision.use == "learned"


def test_encode_holds_to_the_previous_plan_by_the_consistency_weight(info, settings):
    # The tiny vocabulary is a ladder of speeds (entry i: 30 i / 63 m/s, y = speed / 10); the plan
    # being driven is entry 40's, and the model prefers entry 7 (0.3) to entry 40 (0.1).
    vocab, _ = peaked()
    vocab[40] = vocab[2]
    vocab[2] = vocab[3]
    t = np.arange(1, T) * CONFIG.dt
    previous = np.column_stack([t, 30.0 * 40 / 63 * t, np.full_like(t, 30.0 * 40 / 63 / 10)]).tolist()
    ranks = {}
    for weight in (None, 0.01, 5.0):
        job = scene_job(info, settings, previous_plan=previous, consistency_weight=weight, top_k=2)
        resp = encode(job, outputs(vocab, []), info, started=50.0)
        ranks[weight] = [tr.index for tr in resp.trajectories]
        # The probabilities and the confidence stay the model's, whatever the ranking.
        assert resp.confidence.top1 == pytest.approx(0.3) and resp.trajectories[
            0
        ].probability == pytest.approx(vocab[ranks[weight][0]])
    assert ranks[None][0] == 7 and ranks[0.01][0] == 7  # 0.01 x 23.6 m < log(0.3 / 0.1)
    assert ranks[5.0][0] == 40


def test_encode_refines_the_top1_from_the_ego_state_when_asked(info, settings):
    # The model prefers entry 40 (19 m/s); the car drives 12 m/s, accelerating at 0.5 m/s^2.
    vocab = np.full(N, 0.5 / (N - 1))
    vocab[40] = 0.5
    plain = encode(scene_job(info, settings), outputs(vocab, []), info, started=50.0)
    assert plain.refined is None
    resp = encode(scene_job(info, settings, refine_tolerance=1.0), outputs(vocab, []), info, started=50.0)
    entry = info.vocabulary[40]
    assert resp.trajectories[0].index == 40
    np.testing.assert_array_equal(
        [w.x for w in resp.trajectories[0].waypoints], entry[:, 0]
    )  # the entry as is
    refined = np.array([[w.x, w.y] for w in resp.refined])  # (T, 2)
    assert [w.t for w in resp.refined] == [w.t for w in resp.trajectories[0].waypoints]
    assert 12.0 < refined[0, 0] / CONFIG.dt < 19.0 - 2.0  # eased in from the car's own speed
    assert (refined[:, 0] <= entry[:, 0] + 1e-3).all()  # behind the faster entry all the way
    # The ranking, the confidence and the decision stay the model's.
    assert [t.index for t in resp.trajectories] == [t.index for t in plain.trajectories]
    assert resp.confidence == plain.confidence and resp.decision == plain.decision


def test_the_models_own_post_solver_refines_unless_the_request_says_otherwise(info, settings):
    own = Manifest.model_construct(
        name="tiny",
        version="8",
        checksum="c0ffee",
        config=CONFIG,
        post_solver=PostSolver(refine_tolerance=2.0),
    )
    info8 = replace(info, manifest=own)
    assert scene_job(info8, settings).refine_tolerance == 2.0
    assert scene_job(info8, settings, refine_tolerance=0.5).refine_tolerance == 0.5
    assert scene_job(info8, settings, refine_tolerance=0).refine_tolerance == 0  # 0: the entry as it is
    assert scene_job(info, settings).refine_tolerance == 0  # an export that names none: only when asked
    with pytest.raises(ValidationError, match="must be 0 .no refinement. or between 0.01 and 10 m"):
        scene_job(info8, settings, refine_tolerance=0.005)


def test_decode_refuses_refinement_for_a_model_without_the_motion_fields(info, settings):
    config = replace(CONFIG, ego_state_fields=("speed", "yaw_rate"))
    other = replace(info, spec=FeatureSpec.from_config(config))
    req = ScenePlanRequest.model_validate(scene_body(ego_state=[12.0, 0.0], refine_tolerance=1.0))
    with pytest.raises(InputError) as err:
        decode(req, {}, other, settings, 50.0)
    assert err.value.field == "refine_tolerance" and "accel_x" in err.value.message


def test_encode_top_k_beyond_n_plus_k_returns_everything_once(info, tmp_path):
    (tmp_path / "manifest.json").write_text("{}")
    wide = Settings(model_dir=tmp_path, max_top_k=200)
    job = scene_job(info, wide, top_k=200, candidates=np.zeros((3, T, 2)).tolist(), return_distribution=True)
    vocab = np.random.default_rng(5).dirichlet(np.ones(N + 3))
    resp = encode(job, outputs(vocab[:N], vocab[N:]), info, started=50.0)
    assert len(resp.trajectories) == N + 3
    assert [t.rank for t in resp.trajectories] == list(range(1, N + 4))
    assert {(t.source, t.index) for t in resp.trajectories} == (
        {("vocabulary", i) for i in range(N)} | {("candidate", i) for i in range(3)}
    )
    probs = [t.probability for t in resp.trajectories]
    assert probs == sorted(probs, reverse=True)
    np.testing.assert_allclose(resp.distribution, vocab[:N].astype(np.float32), rtol=1e-6)


# ---------------------------------------------------------------------------------- confidence_of


@pytest.mark.parametrize(
    "arrays, field",
    [
        ({"scene_tokens": tokens(40, 0), "map_mask": np.ones(4, bool)}, "map_mask"),
        ({**{f"{g}_tokens": tokens(m, 0) for g, m in GROUPS}, "scene_mask": np.ones(40, bool)}, "scene_mask"),
        ({"images": np.zeros((2, 32, 64), np.uint8), "agent_mask": np.ones(4, bool)}, "agent_mask"),
    ],
)  # fmt: skip
def test_decode_refuses_a_mask_of_the_other_form(info, settings, arrays, field):
    with pytest.raises(InputError) as e:
        decode(PlanRequest(navi=0, ego_state=list(EGO.values())), arrays, info, settings, 0.0)
    assert e.value.field == field, e.value
