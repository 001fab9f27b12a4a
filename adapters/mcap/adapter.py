"""The MCAP adapter: ``cmmi-bench convert mcap SRC OUT`` over every recording under ``SRC``.

Scenes: one per ``.mcap`` file, one per rosbag2 folder (a folder with ``metadata.yaml``:
its split files together), and one per ``scene_token`` of the sample-info messages of a
file that ``export-mcap`` wrote with several scenes. A scene is the unit of work of
``--workers`` and ``--executor ray``: a task reads its recording's files, or, for an exported
scene, only the chunks of the file that the chunk index places in the scene's time window
(the windows are found once, by the driver, when it lists the scenes).
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

from cmmi_bench.adapters.mcap.files import LogTimeWindow, iter_messages
from cmmi_bench.adapters.mcap.recording import ReadOptions, padded_scene_window, read_recording
from cmmi_bench.adapters.mcap.topics import normalise_schema_name, read_channels
from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.mcap_layout import SAMPLE_INFO_SCHEMA
from cmmi_bench.core.schema import SourceDataset
from cmmi_bench.core.store import SourceInfo

ADAPTER_VERSION = "1"


def _natural_key(path: Path) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path.name)]


def discover_recordings(src: str | Path) -> list[tuple[str, tuple[Path, ...]]]:
    """(recording id, files) of every recording under ``src``: the file itself, each rosbag2
    folder (``metadata.yaml`` beside its split ``.mcap`` files) as one, each other ``.mcap`` alone."""
    src = Path(src)
    if src.is_file():
        return [(src.stem, (src,))]
    if not src.is_dir():
        raise InputError(src, None, "an .mcap file or a folder of recordings")
    out = []
    bag_dirs = sorted({p.parent for p in src.rglob("metadata.yaml")})
    for d in bag_dirs:
        files = tuple(sorted(d.glob("*.mcap"), key=_natural_key))
        if files:
            out.append((d.relative_to(src).as_posix() if d != src else d.name, files))
    for f in sorted(src.rglob("*.mcap")):
        if f.parent not in bag_dirs:
            out.append((f.relative_to(src).with_suffix("").as_posix(), (f,)))
    return sorted(out)


def _exported_scenes(path: Path) -> dict[str, LogTimeWindow]:
    """Scene token -> log-time window (:func:`~cmmi_bench.adapters.mcap.recording.padded_scene_window`) of each scene of
    a file written by ``export-mcap`` (empty for any other file)."""
    try:
        topics = [c.topic for c in read_channels(path) if normalise_schema_name(c.schema_name) == SAMPLE_INFO_SCHEMA]
        times: dict[str, list[int]] = defaultdict(list)
        for _, _, message in iter_messages(path, topics) if topics else ():
            times[str(json.loads(message.data).get("scene_token"))].append(message.log_time)
    except (InputError, json.JSONDecodeError, AttributeError):
        return {}  # convert_scene reports a corrupt file as a skipped scene
    return {scene: padded_scene_window(min(t), max(t)) for scene, t in sorted(times.items(), key=lambda kv: min(kv[1]))}


class McapAdapter(Adapter):
    """Every recording under ``src`` (see :func:`discover_recordings`), read with ``options``."""

    name = "mcap"

    def __init__(self, src: str | Path, options: ReadOptions = ReadOptions()) -> None:
        if options.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {options.rate_hz}")
        self.src = Path(src)
        self.options = options
        self._recordings = dict(discover_recordings(self.src))
        self._scene_index: dict[str, tuple[str, str | None, LogTimeWindow]] | None = None

    def source_info(self) -> SourceInfo:
        return SourceInfo(SourceDataset.mcap.value, ADAPTER_VERSION, str(self.src.resolve()), self.options.to_options())

    def recordings(self) -> dict[str, tuple[Path, ...]]:
        return dict(self._recordings)

    def _index(self) -> dict[str, tuple[str, str | None, LogTimeWindow]]:
        """Scene id -> (recording id, scene token and log-time window of an exported file's scene or
        ``None``); a scene id is the samples' ``scene_token``: the exported scene's own, else the recording id."""
        if self._scene_index is None:
            index: dict[str, tuple[str, str | None, LogTimeWindow]] = {}
            for rid, files in self._recordings.items():
                exported = _exported_scenes(files[0]) if len(files) == 1 else {}
                entries: list[tuple[str, tuple[str, str | None, LogTimeWindow]]] = [
                    (scene, (rid, scene, w)) for scene, w in exported.items()
                ] or [(rid.replace("/", "__"), (rid, None, None))]
                for scene, entry in entries:
                    if scene in index:
                        raise InputError(
                            files[0],
                            "scene_token",
                            "scene tokens found in one recording only",
                            record=scene,
                            got=f"also in {index[scene][0]}",
                        )
                    index[scene] = entry
            self._scene_index = index
        return self._scene_index

    def scenes(self) -> list[str]:
        return sorted(self._index())

    def convert_scene(self, scene_id: str) -> SceneData:
        rid, token, window = self._index()[scene_id]
        data = read_recording(
            self._recordings[rid], self.options, scene_token=token, scene_name=scene_id, window=window
        )
        return SceneData(data.samples, data.maps, data.payloads)
