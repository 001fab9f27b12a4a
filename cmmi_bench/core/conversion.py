"""Drive an :class:`~cmmi_bench.core.adapter.Adapter` into a dataset folder.

Scenes are converted by an :mod:`~cmmi_bench.core.executors` executor (this process, worker
processes with ``workers > 1``, or one Ray task per scene) and written by this process
in completion order through one :class:`~cmmi_bench.core.store.DatasetWriter`; the manifest
sorts them, so the result does not depend on scheduling. Scenes finished by an earlier
interrupted run of the same conversion are not converted again. A scene whose input is
bad (:class:`~cmmi_bench.core.errors.InputError`) stops the conversion under ``strict``;
otherwise it is skipped, counted and listed in the manifest with the reason.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.executors import Executor, LocalExecutor
from cmmi_bench.core.store import DatasetWriter, Manifest


def _convert_one(adapter: Adapter, scene_id: str) -> tuple[str, SceneData | InputError]:
    try:
        return scene_id, adapter.convert_scene(scene_id)
    except InputError as exc:
        return scene_id, exc


def _referenced_maps(result: SceneData) -> list[str]:
    """Map ids the scene's samples reference and the scene did not ship, in a stable order."""
    return sorted({s.map_id for s in result.samples if s.map_id is not None} - set(result.maps))


def convert(
    adapter: Adapter, out: str | Path, *, workers: int = 1, strict: bool = False, progress: bool = True, executor: Executor | None = None
) -> Manifest:
    """Convert every scene of ``adapter`` into the dataset folder ``out``; returns its manifest.

    Parameters
    ----------
    adapter
        The source to convert.
    out
        Dataset folder; an interrupted conversion of the same source there is resumed.
    workers
        Worker processes converting scenes in parallel (1: in this process).
    executor
        Where the scenes are converted instead (e.g. :class:`~cmmi_bench.core.executors.RayExecutor`);
        the dataset written is the same. Not together with ``workers``.
    strict
        Raise on the first bad scene instead of skipping it.
    progress
        Show a rich progress bar on stderr.
    """
    if executor is not None and workers != 1:
        raise ValueError("pass workers or an executor, not both")
    executor = LocalExecutor(workers) if executor is None else executor
    writer = DatasetWriter(out, adapter.source_info(), sensor_root=adapter.sensor_root)
    done = writer.done()
    todo = [s for s in adapter.scenes() if s not in done]
    columns = (TextColumn(f"convert {adapter.name}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), disable=not progress, transient=True) as bar:
        task = bar.add_task("scenes", total=len(todo))
        for scene_id, result in executor.imap_unordered(_convert_one, adapter, todo):
            if isinstance(result, InputError):
                if strict:
                    raise result
                writer.skip(scene_id, result.record if result.record is None else str(result.record), str(result))
            else:
                try:
                    shared = {m: adapter.load_map(m) for m in _referenced_maps(result) if not writer.has_map(m)}
                except InputError as exc:  # a bad shared map fails every scene that uses it
                    if strict:
                        raise
                    writer.skip(scene_id, None, str(exc))
                    bar.advance(task)
                    continue
                for map_id, elements in {**result.maps, **shared}.items():
                    if not writer.has_map(map_id):
                        writer.write_map(map_id, elements)
                for rel, data in result.payloads.items():
                    writer.add_payload(rel, data)
                writer.write_scene(scene_id, result.samples)
            bar.advance(task)
    return writer.commit()
