"""The typed errors survive the trip from a worker process (or a Ray task) back to the driver."""

from __future__ import annotations

import pickle
from concurrent.futures import ProcessPoolExecutor

import pytest

from cmmi_bench.core.errors import InputError, MissingExtra


def _raise_input_error(path: str) -> None:
    raise InputError(path, "ego_rotation", "a unit quaternion", record="tok1", got="norm 2.0")


def test_input_error_pickles_by_its_fields() -> None:
    error = InputError("ds/samples.parquet", "ego_rotation", "a unit quaternion", record="tok1", got="norm 2.0")
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is InputError and str(copy) == str(error)
    assert (copy.path, copy.field, copy.expected, copy.record, copy.got) == (
        "ds/samples.parquet",
        "ego_rotation",
        "a unit quaternion",
        "tok1",
        "norm 2.0",
    )
    missing = pickle.loads(pickle.dumps(MissingExtra("ray", "ray", "--executor ray")))
    assert type(missing) is MissingExtra and (missing.extra, missing.package, missing.what) == (
        "ray",
        "ray",
        "--executor ray",
    )
    assert missing.exit_code == 2


def test_an_input_error_in_a_worker_process_reaches_the_driver_as_itself() -> None:
    with ProcessPoolExecutor(1) as pool, pytest.raises(InputError) as caught:
        pool.submit(_raise_input_error, "scene-7/odom.mcap").result()
    assert caught.value.path == "scene-7/odom.mcap" and caught.value.record == "tok1"
