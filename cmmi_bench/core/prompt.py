"""The navigation prompt of a sample, and the driving command where a source logs none.

:func:`navigation_prompt` is the one builder of ``Sample.prompt``, in the WAM-Flow / CMMI agent's
wording (``wam_flow_agent.py``; the image and BEV placeholders of its chat template are the model's
business and not included): the navigation instruction (the command word where a source has no
route instruction), the ego position (the origin of the ego
frame, by definition), velocity and acceleration (longitudinal, lateral; m/s and m/s^2, two
decimals as the model's number tokens are), and the task. The conversion driver fills it for every
sample an adapter leaves without one (:func:`with_prompt`), so every source carries it; the
synthetic world passes its own route instruction ("turn left at the next intersection").

Sources without a driving command (nuScenes and its info pickles, Argoverse 2, MCAP recordings
without ``cmmi_bench.SampleInfo``) derive it from the logged future with
:func:`command_from_future`, the lateral-offset rule of the open-loop planners' nuScenes data
converters (VAD ``tools/data_converter/vad_nuscenes_converter.py``, after UniAD): the ego's lateral
offset at +3 s decides (>= 2 m left, <= -2 m right, else straight). Their manifests record it as
``source.options.command_rule`` = :data:`COMMAND_RULE`.

Examples
--------
>>> from cmmi_bench.core.schema import EgoState, Pose
>>> ego = EgoState(Pose.identity(), (8.314, 0.0), (-0.5, 0.012), 0.0)
>>> s = Sample("t", "synthetic", "val", "sc", "log", "town", 0, 0, ego)
>>> print(navigation_prompt(s, "turn left at the next intersection"))
The navigation information is: turn left at the next intersection. The current position is (0.00,0.00).
Current velocity is: (8.31,0.00) and current accelerate is: (-0.50,0.01).
Predict the optimal driving action for the next 4 seconds with 8 new waypoints.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cmmi_bench.core.schema import FUTURE_TIMES_S, DrivingCommand, Sample, Trajectory

#: The lateral-offset rule: the last valid logged future pose at or before this time (s) ...
COMMAND_HORIZON_S = 3.0
#: ... at least this far left (m, ego frame y) is ``left``, this far right ``right``, else ``straight``.
COMMAND_LATERAL_M = 2.0
#: Name of the rule, recorded in the manifest of every source that derives commands with it.
COMMAND_RULE = (
    f"vad-lateral-offset: y of the ego future at +{COMMAND_HORIZON_S:g} s, >= {COMMAND_LATERAL_M:g} m "
    f"left, <= -{COMMAND_LATERAL_M:g} m right, else straight"
)


def command_from_future(future: Trajectory) -> DrivingCommand:
    """The driving command of the lateral-offset rule (:data:`COMMAND_RULE`).

    ``future`` is a sample's ``ego_future`` (ego frame, x forward, y left, metres, at
    ``FUTURE_TIMES_S``). As in VAD's converter, whose zero-padded future displacements keep the
    last valid position, a future cut short before +3 s is judged by its last valid pose;
    ``unknown`` without any valid pose up to +3 s.

    Examples
    --------
    >>> poses = np.zeros((8, 3)); poses[:, 0] = np.arange(1, 9); poses[5:, 1] = 2.5
    >>> command_from_future(Trajectory(poses, np.ones(8, bool))).value
    'left'
    >>> command_from_future(Trajectory.invalid(8)).value
    'unknown'
    """
    within = np.flatnonzero(future.valid & (FUTURE_TIMES_S <= COMMAND_HORIZON_S + 1e-9))
    if len(within) == 0:
        return DrivingCommand.unknown
    lateral = float(future.poses[within[-1], 1])
    if lateral >= COMMAND_LATERAL_M:
        return DrivingCommand.left
    if lateral <= -COMMAND_LATERAL_M:
        return DrivingCommand.right
    return DrivingCommand.straight


def navigation_prompt(sample: Sample, instruction: str | None = None) -> str:
    """``sample``'s navigation prompt: ``instruction`` (default: its command word, ``left``,
    ``straight``, ``right`` or ``unknown``, as the WAM-Flow agent writes NAVSIM's command), its ego
    velocity and acceleration (ego frame).

    Examples
    --------
    >>> from cmmi_bench.core.schema import EgoState, Pose
    >>> s = Sample("t", "nuscenes", "val", "sc", "log", "boston-seaport", 0, 0,
    ...            EgoState(Pose.identity(), (4.0, 0.1), (0.5, 0.0), 0.0), command="right")
    >>> navigation_prompt(s)[:63]
    'The navigation information is: right. The current position is ('
    """
    text = sample.command.value if instruction is None else instruction
    (vx, vy), (ax, ay) = sample.ego.velocity, sample.ego.acceleration
    return (
        f"The navigation information is: {text}. The current position is (0.00,0.00). "
        f"Current velocity is: ({vx:.2f},{vy:.2f}) and current accelerate is: ({ax:.2f},{ay:.2f}). "
        "Predict the optimal driving action for the next 4 seconds with 8 new waypoints."
    )


def with_prompt(sample: Sample) -> Sample:
    """``sample`` with :func:`navigation_prompt` as its prompt when it has none (else unchanged)."""
    return sample if sample.prompt else replace(sample, prompt=navigation_prompt(sample))
