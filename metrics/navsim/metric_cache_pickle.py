"""Unpickling NAVSIM metric caches and submissions without navsim, nuplan-devkit or their code.

A metric cache (``navsim/planning/metric_caching/metric_cache.py``, ``MetricCache.dump``) is
``lzma.compress(pickle.dumps(cache, HIGHEST_PROTOCOL), preset=0)``; a submission
(``navsim/planning/script/run_create_submission_pickle.py``) is a plain ``pickle.dump`` of a
dict. Both name navsim and nuPlan classes. :class:`NavsimUnpickler` resolves exactly the
globals in :data:`NAVSIM_CLASSES` (:data:`SUBMISSION_CLASSES` for submissions) (plus
:data:`cmmi_bench.core.safe_pickle.ALLOWED_GLOBALS`, the builtin containers and NumPy arrays) to inert
:class:`PickledObject` records that keep what the pickle stored, and refuses every other global with an
:class:`~cmmi_bench.core.errors.InputError` before anything is imported or called.

How each class pickles, and so what its record holds
----------------------------------------------------
Sources read (file @ commit; shapely 2.x ``Geometry.__reduce__`` checked on shapely 2.2):

* autonomousvision/navsim: ``planning/metric_caching/metric_cache.py`` and
  ``metric_cache_processor.py`` @ 0811876c (v1.x layout) and @ 4de93c56 (v2 layout);
  ``pdm_planner/observation/pdm_occupancy_map.py`` and ``utils/pdm_path.py`` @ 0811876c;
  ``pdm_planner/observation/pdm_observation.py`` @ 0811876c and @ cf08b01f;
  ``evaluate/pdm_score.py`` @ 0811876c and @ 4de93c56;
  ``planning/script/run_create_submission_pickle.py`` @ 0811876c;
  ``common/dataclasses.py`` (``Trajectory``) and ``common/enums.py`` (``SceneFrameType``),
  v2 versions as quoted by the code index;
* motional/nuplan-devkit: ``actor_state/ego_state.py``, ``oriented_box.py`` @ 684a6fb2;
  ``car_footprint.py``, ``dynamic_car_state.py``, ``scene_object.py``,
  ``geometry/transform.py`` @ d8c65c69; ``state_representation.py`` @ b0c093da;
  ``vehicle_parameters.py``, ``maps/maps_datatypes.py``,
  ``trajectory/interpolated_trajectory.py``, ``trajectory/trajectory_sampling.py`` @ 3966f555;
  ``agent.py`` @ 3a4dba5f; ``agent_temporal_state.py`` @ 3fe9d6a2;
  ``tracked_objects_types.py`` @ 630f9d32; ``tracked_objects.py`` @ d12f45b6;
  ``observation/observation_type.py`` @ 2ca07050. ``StaticObject``, ``PredictedTrajectory``
  and ``Waypoint`` are plain classes without pickling hooks there (state as ``__dict__``);
  they were not read line by line.

``__reduce__`` returning ``(cls, args)`` -- the record's ``args``:

* ``PDMOccupancyMap`` (``pdm_planner/observation/pdm_occupancy_map.py``):
  ``(tokens, geometries, node_capacity)``;
* ``PDMDrivableMap`` (same file): ``(tokens, map_types, geometries, node_capacity)``;
* ``PDMPath`` (``pdm_planner/utils/pdm_path.py``): ``(discrete_path,)``, a list of ``StateSE2``;
* ``InterpolatedTrajectory`` (``nuplan/planning/simulation/trajectory/interpolated_trajectory.py``):
  ``(trajectory,)``, a list of ``EgoState``;
* ``VehicleParameters`` (``nuplan/common/actor_state/vehicle_parameters.py``): ``(width,
  front_length, rear_length, cog_position_from_rear_axle, wheel_base, vehicle_name,
  vehicle_type, height)``;
* enums (``Enum.__reduce_ex__``: ``(cls, (value,))``): ``SemanticMapLayer``
  (``nuplan/common/maps/maps_datatypes.py``, IntEnum), ``TrafficLightStatusType`` (same file),
  ``TrackedObjectType`` (``nuplan/common/actor_state/tracked_objects_types.py``, values 0-7),
  ``SceneFrameType`` (``navsim/common/enums.py``, v2);
* ``shapely.strtree.STRtree``: ``(geometries,)`` or ``(geometries, node_capacity)``.

Default ``object.__reduce_ex__`` (``NEWOBJ`` then ``BUILD`` with ``__dict__``) -- the record's
``state`` (attribute names as the classes set them; ``functools.cached_property`` values that
were computed before pickling appear too, e.g. ``rear_axle`` of a ``CarFootprint``):

* navsim ``MetricCache`` (dataclass; v1.1: file_path, trajectory, ego_state, observation,
  centerline, route_lane_ids, drivable_area_map; v2 adds log_name, timepoint, scene_type,
  human_trajectory, past_human_trajectory, past_detections_tracks, current_tracked_objects,
  future_tracked_objects, map_parameters), ``MapParameters``, ``PDMObservation``
  (``_occupancy_maps``, ``_unique_objects``, v2 ``_occupancy_maps_tl`` and
  ``_detections_tracks``, ...), ``Trajectory`` (``navsim/common/dataclasses.py``: poses,
  trajectory_sampling);
* nuPlan ``EgoState`` (``_car_footprint``, ``_dynamic_car_state``, ``_tire_steering_angle``,
  ``_is_in_auto_mode``, ``_time_point``), ``CarFootprint`` (``OrientedBox`` fields plus
  ``_vehicle_parameters``), ``OrientedBox`` (``_center``, ``_length``, ``_width``, ``_height``),
  ``DynamicCarState``, ``StateVector2D`` (``_x``, ``_y``, ``_array``), ``StateSE2`` / ``Point2D``
  / ``TimePoint`` (dataclasses), ``Agent`` / ``StaticObject`` / ``SceneObject`` (``_box``,
  ``_tracked_object_type``, ``_metadata``, agents also ``_velocity``), ``SceneObjectMetadata``,
  ``TrackedObjects``, ``DetectionsTracks``, ``TrajectorySampling``, ``TrafficLightStatusData``,
  ``PredictedTrajectory`` / ``Waypoint`` (agent predictions, when present).

Functions the pickles call:

* ``shapely.io.from_wkb`` (shapely 2 geometries reduce to ``(from_wkb, (wkb,))``): resolved to
  ``memoryview``, so that a geometry is kept as a view of its WKB bytes -- a builtin type
  (no Python call per geometry; a metric cache holds hundreds) that takes nothing but a
  bytes-like object. The reader parses the geometries it needs in bulk: :func:`polygon_rings`
  reads box polygons' corners straight from their bytes, :func:`parse_geometries` calls
  ``shapely.from_wkb`` once for many;
* ``pathlib.PosixPath`` / ``WindowsPath`` (``MetricCache.file_path``): joined to a ``str``.

Examples
--------
>>> import pickle, io
>>> data = pickle.dumps({"poses": [1.0, 2.0]})
>>> NavsimUnpickler(io.BytesIO(data), "x.pkl").load()
{'poses': [1.0, 2.0]}
"""

from __future__ import annotations

import contextlib
import gc
import io
import operator
import pickle
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, TypeGuard

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.safe_pickle import ALLOWED_GLOBALS

_NUPLAN_ACTOR = "nuplan.common.actor_state"
_PDM = "navsim.planning.simulation.planner.pdm_planner"

#: (module, qualified name) of every navsim / nuPlan class the pickles may reference.
NAVSIM_CLASSES: frozenset[tuple[str, str]] = frozenset(
    {
        ("navsim.planning.metric_caching.metric_cache", "MetricCache"),
        ("navsim.planning.metric_caching.metric_cache", "MapParameters"),
        (f"{_PDM}.observation.pdm_observation", "PDMObservation"),
        (f"{_PDM}.observation.pdm_occupancy_map", "PDMOccupancyMap"),
        (f"{_PDM}.observation.pdm_occupancy_map", "PDMDrivableMap"),
        (f"{_PDM}.utils.pdm_path", "PDMPath"),
        ("navsim.common.dataclasses", "Trajectory"),
        ("navsim.common.enums", "SceneFrameType"),
        (f"{_NUPLAN_ACTOR}.ego_state", "EgoState"),
        (f"{_NUPLAN_ACTOR}.car_footprint", "CarFootprint"),
        (f"{_NUPLAN_ACTOR}.dynamic_car_state", "DynamicCarState"),
        (f"{_NUPLAN_ACTOR}.vehicle_parameters", "VehicleParameters"),
        (f"{_NUPLAN_ACTOR}.oriented_box", "OrientedBox"),
        (f"{_NUPLAN_ACTOR}.state_representation", "StateSE2"),
        (f"{_NUPLAN_ACTOR}.state_representation", "Point2D"),
        (f"{_NUPLAN_ACTOR}.state_representation", "StateVector2D"),
        (f"{_NUPLAN_ACTOR}.state_representation", "TimePoint"),
        (f"{_NUPLAN_ACTOR}.agent", "Agent"),
        (f"{_NUPLAN_ACTOR}.static_object", "StaticObject"),
        (f"{_NUPLAN_ACTOR}.scene_object", "SceneObject"),
        (f"{_NUPLAN_ACTOR}.scene_object", "SceneObjectMetadata"),
        (f"{_NUPLAN_ACTOR}.tracked_objects", "TrackedObjects"),
        (f"{_NUPLAN_ACTOR}.tracked_objects_types", "TrackedObjectType"),
        ("nuplan.common.maps.maps_datatypes", "SemanticMapLayer"),
        ("nuplan.common.maps.maps_datatypes", "TrafficLightStatusType"),
        ("nuplan.common.maps.maps_datatypes", "TrafficLightStatusData"),
        ("nuplan.planning.simulation.observation.observation_type", "DetectionsTracks"),
        ("nuplan.planning.simulation.trajectory.interpolated_trajectory", "InterpolatedTrajectory"),
        ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling"),
        ("nuplan.planning.simulation.trajectory.predicted_trajectory", "PredictedTrajectory"),
        ("nuplan.common.actor_state.waypoint", "Waypoint"),
        ("shapely.strtree", "STRtree"),
    }
)
#: The navsim classes a submission pickle may reference (a dict of ``Trajectory`` records).
SUBMISSION_CLASSES: frozenset[tuple[str, str]] = frozenset(
    {
        ("navsim.common.dataclasses", "Trajectory"),
        ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling"),
    }
)


class PickledObject:
    """An inert record of one pickled navsim / nuPlan object.

    Attributes
    ----------
    type_name : ``module.QualName`` of the original class.
    args : the constructor arguments of classes that pickle through ``__reduce__``
        (``()`` for the others).
    state : the ``__dict__`` (and ``__slots__`` values) of classes pickled by state.

    The record has no ``__setstate__``: the unpickler's own BUILD fills the record's ``__dict__``
    from the pickled state (a dict, or a (dict | None, slots dict) pair, whose slot values it sets
    as attributes, which land in the same ``__dict__``), without a Python call per object, and
    refuses any other state. So ``state`` is the record's ``__dict__``.
    """

    __slots__ = ("__dict__", "_args")
    type_name: str = ""

    def __init__(self, *args: Any) -> None:  # REDUCE: cls(*args)
        self._args = args

    @property
    def args(self) -> tuple[Any, ...]:
        try:
            return self._args
        except AttributeError:  # created by NEWOBJ (cls.__new__), not called
            return ()

    #: The record's ``__dict__``, read by a C getter (no Python frame: it is read thousands of times per cache).
    state: dict[str, Any] = property(operator.attrgetter("__dict__"))  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"<pickled {self.type_name}>"


def _record_class(module: str, name: str) -> type[PickledObject]:
    return type(name, (PickledObject,), {"type_name": f"{module}.{name}"})


_RECORD_CLASSES: dict[tuple[str, str], type[PickledObject]] = {key: _record_class(*key) for key in NAVSIM_CLASSES}


def record_type(module: str, name: str) -> type[PickledObject]:
    """The record class that :class:`NavsimUnpickler` makes for the navsim / nuPlan class ``module.name``."""
    return _RECORD_CLASSES[(module, name)]


#: The WKB of a polygon with one ring of 5 2-D points, little-endian, without SRID (as GEOS writes a
#: nuPlan ``OrientedBox.geometry``): byte order 1, type 3 (polygon), 1 ring, 5 points, then 10 float64.
_BOX_WKB_HEADER = np.array([1, 3, 0, 0, 0, 1, 0, 0, 0, 5, 0, 0, 0], dtype=np.uint8)
_BOX_WKB_SIZE = len(_BOX_WKB_HEADER) + 5 * 2 * 8


def parse_geometries(values: Sequence[Any]) -> NDArray[np.object_]:
    """(M,) shapely geometries of pickled ones (views of their WKB), parsed in one ``shapely.from_wkb`` call.

    Raises
    ------
    ValueError
        For a value that is not a pickled geometry, or WKB that GEOS cannot read.
    """
    if not all(type(value) is memoryview for value in values):
        raise ValueError("a value that is not a pickled shapely geometry")
    wkb = np.empty(len(values), dtype=object)
    wkb[:] = [value.tobytes() for value in values]
    try:
        parsed: NDArray[np.object_] = shapely.from_wkb(wkb)
    except shapely.errors.ShapelyError as exc:
        raise ValueError(f"WKB that GEOS cannot read: {exc}"[:200]) from None
    return parsed


def polygon_rings(values: Sequence[Any]) -> NDArray[np.float64] | None:
    """(M, 5, 2) exterior rings of pickled polygons read straight from their WKB, or ``None``.

    Where every value is the WKB of a closed 5-point ring without holes (little-endian, 2-D, no
    SRID: an ``OrientedBox.geometry`` as shapely pickles it), the coordinates are the WKB's own
    doubles, as ``shapely.get_coordinates`` would return them; for anything else (another
    encoding, another shape, a value that is no geometry) ``None``: parse with :func:`parse_geometries`.
    """
    if set(map(type, values)) != {memoryview} or set(map(len, values)) != {_BOX_WKB_SIZE}:  # or no values
        return None
    table = np.frombuffer(b"".join(values), dtype=np.uint8).reshape(len(values), _BOX_WKB_SIZE)
    if not (table[:, : len(_BOX_WKB_HEADER)] == _BOX_WKB_HEADER).all():
        return None
    rings = table[:, len(_BOX_WKB_HEADER) :].copy().view("<f8").astype(np.float64).reshape(-1, 5, 2)
    if not (rings[:, 0] == rings[:, 4]).all():  # not closed (or NaN): GEOS decides
        return None
    return rings


def _path_from_parts(*parts: Any) -> str:
    if not all(isinstance(part, str) for part in parts):
        raise pickle.UnpicklingError("a path made of non-string parts")
    return "/".join(part.rstrip("/") for part in parts) if parts else ""


#: Functions a pickle may call, resolved to safe replacements.
_FUNCTIONS: Mapping[tuple[str, str], Callable[..., Any]] = {
    ("shapely.io", "from_wkb"): memoryview,
    **{
        (module, name): _path_from_parts
        for module in ("pathlib", "pathlib._local")
        for name in ("PosixPath", "WindowsPath")
    },
}


class NavsimUnpickler(pickle.Unpickler):
    """Unpickler that maps the navsim / nuPlan classes in ``allowed`` to :class:`PickledObject` records.

    Parameters
    ----------
    file : binary file object.
    path : the file's name, for error messages.
    allowed : the (module, name) class pairs accepted (default :data:`NAVSIM_CLASSES`).
    """

    def __init__(self, file: Any, path: str, allowed: frozenset[tuple[str, str]] = NAVSIM_CLASSES) -> None:
        super().__init__(file)
        self._path = path
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        if module == "__builtin__":
            module = "builtins"
        key = (module, name)
        if key in self._allowed:
            return _RECORD_CLASSES[key]
        if key in _FUNCTIONS and self._allowed is NAVSIM_CLASSES:
            return _FUNCTIONS[key]
        if key in ALLOWED_GLOBALS or (module == "numpy.dtypes" and name.endswith("DType")):
            return super().find_class(module, name)
        raise InputError(
            self._path,
            None,
            "a NAVSIM pickle referencing only navsim / nuPlan data classes, shapely geometries and NumPy arrays",
            got=f"a reference to the global {module}.{name}, refused without importing it",
        )


def unpickle(data: bytes, path: str, allowed: frozenset[tuple[str, str]] = NAVSIM_CLASSES) -> Any:
    """Unpickle ``data`` (the bytes of ``path``) with :class:`NavsimUnpickler`.

    Raises
    ------
    InputError
        When the bytes are not a complete pickle or reference a global outside ``allowed``.
    """
    with collection_paused():
        try:
            return NavsimUnpickler(io.BytesIO(data), path, allowed).load()
        except InputError:
            raise
        except Exception as exc:  # truncated or malformed opcodes, bad constructor arguments
            raise InputError(path, None, "a complete, valid pickle", got=f"{type(exc).__name__}: {exc}"[:300]) from None


@contextlib.contextmanager
def collection_paused() -> Iterator[None]:
    """Python's cyclic garbage collector paused for the block (left paused if it already was).

    Every object a load creates stays alive until the load ends (tens of thousands for a metric
    cache), and the records read from it until they are converted, so the collector would run
    many collections, some of them full, that free nothing; what the block leaves unreachable is
    collected once the collector runs again.
    """
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()


def is_record(value: Any, *names: str) -> TypeGuard[PickledObject]:
    """Whether ``value`` is a :class:`PickledObject` of one of the classes ``names`` (class names, no module)."""
    return isinstance(value, PickledObject) and type(value).__name__ in names
