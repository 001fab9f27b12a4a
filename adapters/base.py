"""The adapter interface: what one source dataset must provide to be converted.

An adapter discovers the scenes of a source (deterministically), and converts one scene
at a time into :class:`SceneData`. Everything else, parallelism, resume, progress, skip
accounting, atomic writes and the manifest, is done once for all adapters by
:func:`cmmi_bench.conversion.convert`. A new dataset is one new module in ``adapters/``
with one subclass of :class:`Adapter`, plus its ``cmmi-bench convert NAME`` command.

Adapters must be picklable (hold paths and options, open files inside
:meth:`Adapter.convert_scene`) so that scenes can be converted in worker processes.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cmmi_bench.schema import MapElement, Sample
from cmmi_bench.store import SourceInfo


@dataclass(frozen=True, slots=True)
class SceneData:
    """One converted scene.

    Attributes
    ----------
    samples : the scene's keyframes in time order.
    maps : map elements (global frame) by ``map_id`` for maps this scene references; a map
        already written by an earlier scene is not written again.
    payloads : sensor files to store inside the dataset, keyed by their path relative to
        ``payloads/`` (the samples' ``SensorRef.path`` is :func:`cmmi_bench.store.payload_path` of it).
    """

    samples: Sequence[Sample]
    maps: Mapping[str, Sequence[MapElement]] = field(default_factory=dict)
    payloads: Mapping[str, bytes] = field(default_factory=dict)


class Adapter(abc.ABC):
    """Base class of every source-dataset adapter."""

    #: the ``cmmi-bench convert`` subcommand name and ``SourceInfo.dataset``
    name: str = ""

    @abc.abstractmethod
    def source_info(self) -> SourceInfo:
        """What is converted: dataset, version, path and every option that changes the output."""

    @property
    def sensor_root(self) -> Path | None:
        """Folder the samples' sensor paths are relative to; ``None`` when payloads are copied in."""
        return None

    @abc.abstractmethod
    def scenes(self) -> Sequence[str]:
        """The ids of all scenes to convert, in a deterministic order."""

    @abc.abstractmethod
    def convert_scene(self, scene_id: str) -> SceneData:
        """Convert one scene; raise :class:`cmmi_bench.errors.InputError` for bad input."""
