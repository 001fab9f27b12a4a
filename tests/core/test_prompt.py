"""The one navigation-prompt builder and the lateral-offset command rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.prompt import (
    COMMAND_HORIZON_S,
    COMMAND_LATERAL_M,
    command_from_future,
    navigation_prompt,
    with_prompt,
)
from cmmi_bench.core.schema import FUTURE_TIMES_S, EgoState, Pose, Sample, Trajectory
from cmmi_bench.core.store import Dataset, SourceInfo

#: The WAM-Flow agent's prompt (``wam_flow_agent.py``) without its image placeholder, written out by hand.
WAM_FLOW = (
    "The navigation information is: {}. The current position is (0.00,0.00). Current velocity is: ({}) and current "
    "accelerate is: ({}). Predict the optimal driving action for the next 4 seconds with 8 new waypoints."
)


def _future(lateral_at: dict[float, float], valid_until_s: float = 4.0) -> Trajectory:
    poses = np.zeros((8, 3))
    poses[:, 0] = 4.0 * FUTURE_TIMES_S
    for t, y in lateral_at.items():
        poses[FUTURE_TIMES_S >= t, 1] = y
    return Trajectory(poses, FUTURE_TIMES_S <= valid_until_s)


@pytest.mark.parametrize(
    ("future", "command"),
    [
        (_future({3.0: COMMAND_LATERAL_M}), "left"),  # the threshold itself counts
        (_future({3.0: -COMMAND_LATERAL_M}), "right"),
        (_future({3.0: 1.99}), "straight"),
        (_future({3.5: 10.0}), "straight"),  # only the pose at +3 s decides, not later ones
        (_future({1.0: -3.0}, valid_until_s=1.5), "right"),  # cut short: the last valid pose before +3 s
        (_future({}, valid_until_s=0.0), "unknown"),
    ],
)
def test_lateral_offset_rule(future, command):
    assert COMMAND_HORIZON_S == 3.0
    assert command_from_future(future).value == command


def _sample(**kw) -> Sample:
    ego = EgoState(Pose.identity(), (7.256, -0.004), (-1.005, 0.3), 0.0)
    return Sample("t0", "navsim", "test", "sc", "log", "us-nv-las-vegas-strip", 0, 0, ego, **kw)


def test_prompt_is_the_wam_flow_wording_from_the_sample():
    assert navigation_prompt(_sample(command="left")) == WAM_FLOW.format("left", "7.26,-0.00", "-1.00,0.30")
    assert navigation_prompt(_sample(), "turn right at the next intersection") == WAM_FLOW.format(
        "turn right at the next intersection", "7.26,-0.00", "-1.00,0.30"
    )
    assert with_prompt(_sample(prompt="kept")).prompt == "kept"


class _NoPromptAdapter(Adapter):
    """Two samples without a prompt (as every real source leaves them) and one with its own."""

    name = "no-prompt"

    def source_info(self) -> SourceInfo:
        return SourceInfo("navsim", "test")

    def scenes(self) -> list[str]:
        return ["sc"]

    def convert_scene(self, scene_id: str) -> SceneData:
        return SceneData(
            [
                dataclasses.replace(_sample(command="right"), token="a"),
                dataclasses.replace(_sample(), token="b", prompt="own words"),
            ]
        )


def test_the_conversion_driver_gives_every_sample_without_one_a_prompt(tmp_path):
    convert(_NoPromptAdapter(), tmp_path / "ds", progress=False)
    a, b = Dataset(tmp_path / "ds").iter_samples()
    assert a.prompt == WAM_FLOW.format("right", "7.26,-0.00", "-1.00,0.30") and b.prompt == "own words"
