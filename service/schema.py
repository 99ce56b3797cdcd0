"""The OpenAPI document's request schemas with the served model's dimensions and the server's
limits written in, so that what the schema allows is what the server accepts (schemathesis checks)."""

from __future__ import annotations

from vadv2.contract.consistency import MAX_PREVIOUS_POINTS

from .protocol import MAX_COORD_M, MAX_INPUT_ABS, MAX_TOKENS_PER_GROUP

# How every base64 PNG (its 8-byte signature) and every base64 JPEG (its FF D8 FF start) begins.
PNG_B64, JPEG_B64 = "iVBORw0KGgo", "/9j/"


def _number(limit: float) -> dict:
    return {"type": "number", "minimum": -limit, "maximum": limit}


def _matrix(rows: tuple[int, int], width: int, item: dict) -> dict:
    return {
        "type": "array",
        "minItems": rows[0],
        "maxItems": rows[1],
        "items": {"type": "array", "minItems": width, "maxItems": width, "items": item},
    }


def served_schema(
    components: dict,
    *,
    groups: list[tuple[str, int]],
    d_model: int,
    navi_classes: list[str],
    ego_fields: list[str],
    image_shape: tuple[int, int, int],
    num_waypoints: int,
    max_candidates: int,
    max_top_k: int,
    threshold_range: tuple[float, float],
) -> None:
    """Writes the served model's dimensions and the server's limits into the generated components
    (in place): the nested-list forms get their exact shapes, names and ranges."""
    b64 = {"$ref": "#/components/schemas/B64Tensor"}
    flag = {"type": "boolean"}
    tokens = _matrix((1, MAX_TOKENS_PER_GROUP), d_model, _number(MAX_INPUT_ABS))
    group = components["SceneGroupInput"]["properties"]
    group["tokens"] = {"anyOf": [tokens, b64], "description": group["tokens"]["description"]}
    group["mask"] = {
        "anyOf": [
            {"type": "array", "items": flag, "minItems": 1, "maxItems": MAX_TOKENS_PER_GROUP},
            b64,
            {"type": "null"},
        ],
        "description": group["mask"]["description"],
    }
    total = sum(size for _, size in groups)
    one_hots = [[1.0 if i == j else 0.0 for j in range(len(navi_classes))] for i in range(len(navi_classes))]
    navi = {
        "anyOf": [
            {"type": "string", "enum": navi_classes},
            {"type": "integer", "minimum": 0, "maximum": len(navi_classes) - 1},
            {"type": "array", "enum": one_hots},
        ],
        "description": "class name, class index, or one-hot vector",
    }
    ego = {
        "anyOf": [
            {
                "type": "object",
                "properties": {f: _number(MAX_INPUT_ABS) for f in ego_fields},
                "required": ego_fields,
                "additionalProperties": False,
            },
            {
                "type": "array",
                "items": _number(MAX_INPUT_ABS),
                "minItems": len(ego_fields),
                "maxItems": len(ego_fields),
            },
        ],
        "description": f"ego state: {ego_fields} by name or as a vector in that order",
    }
    trajectory = _matrix((num_waypoints, num_waypoints), 2, _number(MAX_COORD_M))
    candidates = {
        "anyOf": [{"type": "array", "maxItems": max_candidates, "items": trajectory}, b64, {"type": "null"}],
        "description": f"(K, {num_waypoints}, 2) extra trajectories, K <= {max_candidates}",
    }
    previous_plan = {
        "anyOf": [_matrix((1, MAX_PREVIOUS_POINTS), 3, _number(MAX_COORD_M)), b64, {"type": "null"}],
        "description": "(M, 3) rows of t (s from now), x, y (m, the current ego frame): the plan being driven",
    }
    history, height, width = image_shape
    pixel = {"type": "integer", "minimum": 0, "maximum": 255}
    frames = {
        "type": "array",
        "minItems": history,
        "maxItems": history,
        "items": _matrix((height, height), width, pixel),
    }
    encoded = {
        "type": "array",
        "minItems": history,
        "maxItems": history,
        # The base64 of the PNG signature or of a JPEG's start-of-image marker: the server decodes
        # nothing else (an empty string is no frame).
        "items": {"type": "string", "format": "byte", "pattern": f"^({PNG_B64}|{JPEG_B64})"},
        "description": f"{history} base64 PNG/JPEG frames of {width}x{height}, 8 bits per channel, oldest first",
    }
    for name in ("ScenePlanRequest", "ImagePlanRequest", "PlanRequest"):
        props = components[name]["properties"]
        props["top_k"]["maximum"] = max_top_k
        threshold = props["confidence_threshold"]["anyOf"][0]
        threshold["minimum"], threshold["maximum"] = threshold_range
        if name != "PlanRequest":
            props["navi"], props["ego_state"], props["candidates"] = navi, ego, candidates
            props["previous_plan"] = previous_plan
    scene = components["ScenePlanRequest"]["properties"]
    scene["scene"] = {
        "anyOf": [
            {
                "type": "object",
                "properties": {g: {"$ref": "#/components/schemas/SceneGroupInput"} for g, _ in groups},
                "required": [g for g, _ in groups],
                "additionalProperties": False,
            },
            {"type": "null"},
        ],
        "description": scene["scene"]["description"],
    }
    scene["scene_tokens"] = {
        "anyOf": [_matrix((total, total), d_model, _number(MAX_INPUT_ABS)), b64, {"type": "null"}],
        "description": f"ungrouped ({total}, {d_model}) tokens in cascade order {dict(groups)}",
    }
    scene["scene_mask"] = {
        "anyOf": [
            {"type": "array", "items": flag, "minItems": total, "maxItems": total},
            b64,
            {"type": "null"},
        ],
        "description": scene["scene_mask"]["description"],
    }
    # An encoded scene comes either per group or ungrouped: exactly one of the two, and scene_mask
    # only with the ungrouped form (per-group masks sit beside their tokens). null is absent, as
    # for every optional field: the form chosen is the key with a value.
    given, absent = {"not": {"type": "null"}}, {"type": "null"}
    components["ScenePlanRequest"]["oneOf"] = [
        {
            "required": ["scene"],
            "properties": {"scene": given, "scene_tokens": absent, "scene_mask": absent},
        },
        {"required": ["scene_tokens"], "properties": {"scene_tokens": given, "scene": absent}},
    ]
    components["ImagePlanRequest"]["properties"]["images"] = {
        "anyOf": [frames, {"$ref": "#/components/schemas/B64Tensor"}, encoded],
        "description": "sensor stack, oldest frame first",
    }


def served_paths(paths: dict, model_name: str) -> None:
    """Writes the served model's name into the v2 routes' {name} (in place): any other is a 404."""
    for operations in paths.values():
        for operation in operations.values():
            for parameter in operation.get("parameters", []):
                if parameter["in"] == "path" and parameter["name"] == "name":
                    parameter["schema"]["enum"] = [model_name]
