import json

import pytest

from vadv2.contract.manifest import Manifest, PostSolver


def test_the_post_solver_of_a_manifest_is_a_tolerance_the_service_can_refine_with(tiny_model_dir):
    raw = json.loads((tiny_model_dir / "manifest.json").read_text())
    assert Manifest.model_validate(raw).post_solver == PostSolver()  # named by none: refine when asked
    assert (
        Manifest.model_validate(
            {**raw, "post_solver": {"refine_tolerance": 1.0}}
        ).post_solver.refine_tolerance
        == 1.0
    )
    for bad in (0.005, 11.0, -1.0):
        with pytest.raises(ValueError, match="refine_tolerance"):
            Manifest.model_validate({**raw, "post_solver": {"refine_tolerance": bad}})
    # The solver starts from the ego's speed and acceleration: a model without them cannot have one.
    fields = ["speed", "yaw_rate"]
    config = {**raw["config"], "ego_state_fields": fields}
    assert Manifest.model_validate({**raw, "config": config}).post_solver.refine_tolerance == 0
    with pytest.raises(ValueError, match="accel_x"):
        Manifest.model_validate({**raw, "config": config, "post_solver": {"refine_tolerance": 1.0}})
