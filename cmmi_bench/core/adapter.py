"""The adapter interface: what one source dataset must provide to be converted.

An adapter discovers the scenes of a source (deterministically), and converts one scene
at a time into :class:`SceneData`. Everything else, parallelism, resume, progress, skip
accounting, atomic writes and the manifest, is done once for all adapters by
:func:`cmmi_bench.core.conversion.convert`. A new dataset is one new module in ``adapters/``
with one subclass of :class:`Adapter`, plus its ``cmmi-bench convert NAME`` command.

Adapters must be picklable (hold paths and options, open files inside
:meth:`Adapter.convert_scene`) so that scenes can be converted in worker processes.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapElement, Sample
from cmmi_bench.core.store import SourceInfo


@dataclass(frozen=True, slots=True)
class SceneData:
    """One converted scene.

    Attributes
    ----------
    samples : the scene's keyframes in time order.
    maps : map elements (global frame) by ``map_id`` for maps this scene brings itself (one per
        log, say); a map already written is not written again. Maps many scenes share come from
        :meth:`Adapter.load_map` instead.
    payloads : sensor files to store inside the dataset, keyed by their path relative to
        ``payloads/`` (the samples' ``SensorRef.path`` is :func:`cmmi_bench.core.store.payload_path` of it).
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
        """Convert one scene; raise :class:`cmmi_bench.core.errors.InputError` for bad input."""

    def load_map(self, map_id: str) -> Sequence[MapElement]:
        """The elements (global frame) of a map that many scenes share, such as a city map.

        The driver calls it once per dataset, in its own process, for a map that a converted
        scene references (``Sample.map_id``) and that no scene shipped in ``SceneData.maps``:
        a city map is then neither parsed for every scene nor lost when the first scene using
        it is skipped. Adapters whose scenes ship their own maps need not implement it.
        """
        raise InputError(None, "map_id", f"a map that the {self.name} adapter ships with its scenes", got=repr(map_id))
