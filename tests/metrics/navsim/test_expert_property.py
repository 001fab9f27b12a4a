"""The logged expert of the synthetic world is never at fault under NAVSIM's rules.

Scenes of several seeds are generated (without sensors), stored, read back by the ``--data``
path (:func:`~cmmi_bench.metrics.navsim.dataset.load_inputs`: the metric cache's contents
rebuilt from the dataset) and the expert's logged future of every NAVSIM scene (a frame with
1.5 s of history and a 4 s future) is simulated and scored alone by the real scorer. NC, DAC
and DDC must be 1 in v1 and v2, and TLC in v2. The human filter is not applied: it would turn
exactly these zeros of the expert into ones.

The default run scores 12 world scenes (444 NAVSIM scenes per version); the ``slow`` test
scores 57 (2,109 per version).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.metrics.navsim import dataset as navsim_dataset
from cmmi_bench.metrics.navsim.interpolation import reference_poses
from cmmi_bench.metrics.navsim.scorer import DAC, DDC, NC, TLC, score_proposals
from cmmi_bench.metrics.navsim.simulation import simulate
from cmmi_bench.metrics.protocols import NavsimVersion
from cmmi_bench.synth.world import SynthConfig, generate_scene

MULTIPLIERS = {NavsimVersion.V1: (NC, DAC, DDC), NavsimVersion.V2: (NC, DAC, DDC, TLC)}
SEEDS = (11, 12, 13)


def _world(root: Path, seeds: tuple[int, ...], scenes: int) -> Dataset:
    config = SynthConfig(sensors=False)
    with DatasetWriter(root, SourceInfo("synthetic", "expert-property")) as writer:
        for seed in seeds:
            for index in range(scenes):
                scene = generate_scene(seed, index, config)
                writer.write_map(scene.map_id, scene.map_elements)
                writer.write_scene(scene.scene_id, scene.samples)
    return Dataset(root)


def _expert_faults(dataset: Dataset, version: NavsimVersion) -> tuple[int, dict[str, list[str]]]:
    """(NAVSIM scenes scored, sub-score -> tokens where the expert scores below 1)."""
    tokens = navsim_dataset.navtest_tokens(dataset)
    inputs = navsim_dataset.load_inputs(dataset, tokens, version)
    poses = reference_poses(inputs.initial_states[:, :3], inputs.expert[:, None], inputs.timestamp_us)
    scores = score_proposals(simulate(inputs.initial_states, poses), inputs.scenes, version).proposal(0)
    faults = {name: [tokens[i] for i in np.flatnonzero(scores[name] < 1.0)] for name in MULTIPLIERS[version]}
    return len(tokens), {name: found for name, found in faults.items() if found}


def _check(tmp_path: Path, scenes: int, expected_tokens: int) -> None:
    dataset = _world(tmp_path / "world", SEEDS, scenes)
    for version in NavsimVersion:
        scored, faults = _expert_faults(dataset, version)
        assert scored == expected_tokens  # every frame with history and a 4 s future is a NAVSIM scene
        assert not faults, (
            f"{version.value}: the expert is at fault in {sum(map(len, faults.values()))} scenes: {faults}"
        )


def test_expert_is_never_at_fault(tmp_path):
    _check(tmp_path, scenes=4, expected_tokens=3 * 4 * 37)


@pytest.mark.slow  # 57 world scenes generated and scored twice: minutes on 2 cores
def test_expert_is_never_at_fault_in_2000_scenes(tmp_path):
    _check(tmp_path, scenes=19, expected_tokens=3 * 19 * 37)
