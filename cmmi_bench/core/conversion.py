"""Drive an :class:`~cmmi_bench.core.adapter.Adapter` into a dataset folder.

Scenes are converted by an :mod:`~cmmi_bench.core.executors` executor (this process, worker
processes with ``workers > 1``, or one Ray task per scene) and written by this process
in completion order through one :class:`~cmmi_bench.core.store.DatasetWriter`; the manifest
sorts them, so the result does not depend on scheduling. Scenes finished by an earlier
interrupted run of the same conversion are not converted again. A scene whose input is
bad (:class:`~cmmi_bench.core.errors.InputError`) stops the conversion under ``strict``;
otherwise it is skipped, counted and listed in the manifest with the reason. A keyframe
whose sensor file is not there is kept without it, and the absence counted in the manifest
(:class:`~cmmi_bench.core.adapter.SensorFiles`). A sample the adapter leaves without a
prompt gets the navigation prompt built from its fields (:func:`cmmi_bench.core.prompt.with_prompt`),
so every source carries one. A conversion that wrote no sample at all is an error for the
command line (:func:`require_samples`).
"""

from __future__ import annotations

from pathlib import Path

from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.console import progress_bar
from cmmi_bench.core.errors import CmmiBenchError, InputError
from cmmi_bench.core.executors import Executor, LocalExecutor
from cmmi_bench.core.prompt import with_prompt
from cmmi_bench.core.store import DatasetWriter, Manifest
from cmmi_bench.core.tables import ValueOutOfRange, samples_to_frames
from cmmi_bench.core.validate import check_scene_frames

#: How many skip reasons a :class:`NothingConverted` message quotes (the manifest has them all).
QUOTED_REASONS = 3


class NothingConverted(CmmiBenchError):
    """A conversion that wrote no samples: no scenes found, every scene skipped, or scenes without keyframes.

    The dataset's manifest is still written (it lists every skipped scene and why); the CLI
    exits 2 with this message on stderr instead of reporting success.
    """

    exit_code = 2

    def __init__(self, out: str | Path, manifest: Manifest) -> None:
        counts = manifest.counts
        source = manifest.source.get("path") or manifest.source.get("dataset")
        if counts["scenes"] + counts["skipped"] == 0:
            why = f"no scenes found in {source} (expected the {manifest.source.get('dataset')} layout there)"
        else:
            why = (
                f"{counts['scenes'] + counts['skipped']} scenes found in {source}: {counts['skipped']} skipped as "
                f"bad input, {counts['scenes']} without keyframes"
            )
        reasons = [f"  {s['scene']}: {s['reason']}" for s in manifest.skipped[:QUOTED_REASONS]]
        more = len(manifest.skipped) - len(reasons)
        if more:
            reasons.append(f"  ... and {more} more")
        super().__init__(
            "\n".join([f"{out}: the conversion wrote 0 samples: {why} (see {Path(out) / 'manifest.json'})", *reasons])
        )
        self.out = str(out)
        self.manifest = manifest


def require_samples(out: str | Path, manifest: Manifest) -> Manifest:
    """``manifest`` when its conversion wrote at least one sample; else raise :class:`NothingConverted`."""
    if manifest.counts["samples"] == 0:
        raise NothingConverted(out, manifest)
    return manifest


def _convert_one(adapter: Adapter, scene_id: str) -> tuple[str, SceneData | InputError]:
    try:
        return scene_id, adapter.convert_scene(scene_id)
    except InputError as exc:
        return scene_id, exc


def _referenced_maps(result: SceneData) -> list[str]:
    """Map ids the scene's samples reference and the scene did not ship, in a stable order."""
    return sorted({s.map_id for s in result.samples if s.map_id is not None} - set(result.maps))


def convert(
    adapter: Adapter,
    out: str | Path,
    *,
    workers: int = 1,
    strict: bool = False,
    progress: bool = True,
    executor: Executor | None = None,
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
        Show a rich progress bar on stderr (when it is a terminal).
    """
    if executor is not None and workers != 1:
        raise ValueError("pass workers or an executor, not both")
    executor = LocalExecutor(workers) if executor is None else executor
    source = adapter.source_info()
    writer = DatasetWriter(out, source, sensor_root=adapter.sensor_root)

    def bad(scene_id: str, error: InputError, record: str | int | None) -> None:
        """Stop (``strict``) or skip the scene and list it in the manifest with the reason."""
        if strict:
            raise error
        writer.skip(scene_id, None if record is None else str(record), str(error))

    done = writer.done()
    todo = [s for s in adapter.scenes() if s not in done]
    with progress_bar(f"convert {adapter.name}", len(todo), enabled=progress) as advance:
        for scene_id, result in executor.imap_unordered(_convert_one, adapter, todo):
            advance(1)
            if isinstance(result, InputError):
                bad(scene_id, result, result.record)
                continue
            try:
                # every value checked against its column, and by validate's record checks, before anything of the scene
                # is written
                frames = samples_to_frames([with_prompt(s) for s in result.samples])
            except ValueOutOfRange as exc:
                bad(
                    scene_id,
                    InputError(
                        source.path, f"{exc.table}.{exc.column}", exc.expected, record=exc.record, got=str(exc.value)
                    ),
                    exc.record,
                )
                continue
            problems = check_scene_frames(frames)
            if problems:
                first = problems[0]
                got = (
                    f"{first.check} ({first.count} "
                    f"record(s){f'; {len(problems) - 1} other check(s) failed' if len(problems) > 1 else ''})"
                )
                bad(
                    scene_id,
                    InputError(
                        source.path,
                        first.table,
                        "records that pass `cmmi-bench validate`",
                        record=first.examples[0],
                        got=got,
                    ),
                    first.examples[0],
                )
                continue
            try:
                shared = {m: adapter.load_map(m) for m in _referenced_maps(result) if not writer.has_map(m)}
            except InputError as exc:  # a bad shared map fails every scene that uses it
                bad(scene_id, exc, None)
                continue
            for map_id, elements in {**result.maps, **shared}.items():
                if not writer.has_map(map_id):
                    writer.write_map(map_id, elements)
            for rel, data in result.payloads.items():
                writer.add_payload(rel, data)
            writer.write_scene_frames(scene_id, frames, result.absent_sensors)
    return writer.commit()
