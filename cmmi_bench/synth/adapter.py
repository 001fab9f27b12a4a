"""The synthetic driving world as an adapter: ``cmmi-bench convert synthetic OUT``.

Scene ``i`` of a dataset is a pure function of ``(seed, i, config)``
(:func:`cmmi_bench.synth.world.generate_scene`), so the conversion driver can generate
scenes in any order, in worker processes, and resume an interrupted run, with
byte-identical tables every time.
"""

from __future__ import annotations

from pathlib import Path

from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.schema import SourceDataset
from cmmi_bench.core.store import Manifest, SourceInfo
from cmmi_bench.synth.world import GENERATOR_VERSION, SynthConfig, generate_scene, scene_id


class SyntheticAdapter(Adapter):
    """``scenes`` synthetic scenes generated from ``seed`` with ``config``."""

    name = "synthetic"

    def __init__(self, scenes: int, seed: int = 0, config: SynthConfig | None = None) -> None:
        self.count = scenes
        self.seed = seed
        self.config = config or SynthConfig()

    def source_info(self) -> SourceInfo:
        return SourceInfo(
            SourceDataset.synthetic.value,
            GENERATOR_VERSION,
            options={"seed": self.seed, "scenes": self.count, **self.config.to_options()},
        )

    def scenes(self) -> list[str]:
        return [scene_id(self.seed, i) for i in range(self.count)]

    def convert_scene(self, scene: str) -> SceneData:
        generated = generate_scene(self.seed, int(scene.rsplit("-", 1)[1]), self.config)
        return SceneData(generated.samples, {generated.map_id: generated.map_elements}, dict(generated.payloads))


def generate_dataset(
    out: str | Path,
    scenes: int,
    seed: int = 0,
    config: SynthConfig | None = None,
    workers: int = 1,
    *,
    progress: bool = True,
) -> Manifest:
    """Generate ``scenes`` synthetic scenes into the dataset folder ``out`` (resumable, deterministic).

    Examples
    --------
    >>> import tempfile
    >>> config = SynthConfig(duration_s=1.0, sensors=False)
    >>> manifest = generate_dataset(tempfile.mkdtemp(), 2, seed=1, config=config, progress=False)
    >>> manifest.counts["scenes"], manifest.counts["samples"]
    (2, 4)
    """
    return convert(SyntheticAdapter(scenes, seed, config), out, workers=workers, progress=progress)
