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
from cmmi_bench.core.store import AbsentSensor, SourceInfo

__all__ = ["AbsentSensor", "Adapter", "SceneData", "SensorFiles"]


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
    absent_sensors : sensors the keyframes were kept without because their files are not there
        (:attr:`SensorFiles.absent`); the manifest counts them.
    """

    samples: Sequence[Sample]
    maps: Mapping[str, Sequence[MapElement]] = field(default_factory=dict)
    payloads: Mapping[str, bytes] = field(default_factory=dict)
    absent_sensors: Sequence[AbsentSensor] = ()


class SensorFiles:
    """The missing-sensor rule of every adapter, for the keyframes of one scene.

    A sensor file that is not there is bad input only when ``require`` (``--require-sensors``);
    otherwise the keyframe is kept without it and the absence is collected in :attr:`absent`
    (hand it to :class:`SceneData`). A file that is there but broken (truncated, not the format)
    is always bad input: that check stays with the adapter, which knows the format.

    Examples
    --------
    >>> import tempfile
    >>> files = SensorFiles(require=False)
    >>> files.present(Path(tempfile.mkdtemp()) / "x.jpg", sample_token="t0", channel="CAM_FRONT", rel="x.jpg")
    False
    >>> files.absent
    [AbsentSensor(sample_token='t0', channel='CAM_FRONT', path='x.jpg')]
    """

    def __init__(self, require: bool) -> None:
        self.require = require
        self.absent: list[AbsentSensor] = []

    def present(
        self,
        path: Path,
        *,
        sample_token: str,
        channel: str,
        rel: str,
        expected: str = "the sensor file",
        record: str | None = None,
    ) -> bool:
        """Whether ``path`` is a file; when it is not, raise (``require``) or note it as absent.

        ``rel`` is the path as the sample would store it, ``expected`` says in words what
        should have been there, ``record`` names the source record (default ``TOKEN/CHANNEL``).
        """
        if path.is_file():
            return True
        self.missing(path, sample_token=sample_token, channel=channel, rel=rel, expected=expected, record=record)
        return False

    def missing(
        self,
        path: Path,
        *,
        sample_token: str,
        channel: str,
        rel: str,
        expected: str = "the sensor file",
        record: str | None = None,
        got: str = "no such file",
    ) -> None:
        """Apply the rule to a sensor already known to be missing (an image outside the time tolerance, say)."""
        if self.require:
            raise InputError(path, None, expected, record=record or f"{sample_token}/{channel}", got=got)
        self.absent.append(AbsentSensor(sample_token, channel, rel))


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
