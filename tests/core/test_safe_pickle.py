"""The restricted unpickler: data loads, code does not run."""

from __future__ import annotations

import os
import pickle
from collections import OrderedDict

import numpy as np
import pytest

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.safe_pickle import load_pickle


def test_real_info_pickles_load_as_plain_pickle_does(real_data):
    pkls = sorted((real_data / "nuscenes_keyframe").rglob("*.pkl")) + sorted(
        (real_data / "lyft_nuscenes_schema").glob("lyft_infos*.pkl")
    )
    assert len(pkls) == 3, pkls
    for path in pkls:
        with path.open("rb") as f:
            reference = pickle.load(f)  # trusted here: the checked-in third-party test files
        assert repr(load_pickle(path)) == repr(reference), path


def test_real_pickle_of_library_objects_is_refused(real_data):
    # mmdetection3d's sample_results.pkl holds mmdet3d objects: refused, and nothing imported.
    with pytest.raises(InputError, match=r"sample_results\.pkl.*global mmdet3d"):
        load_pickle(real_data / "lyft_nuscenes_schema" / "sample_results.pkl")


def test_containers_and_numpy_round_trip(tmp_path):
    data = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": [np.float64(1.5), np.int64(3), {1, 2}, frozenset({"x"})],
        "c": OrderedDict(k=np.array(["car", "truck"])),
        "d": (1 + 2j, None, True, b"bytes"),
    }
    path = tmp_path / "ok.pkl"
    for protocol in (2, 4, 5):
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        loaded = load_pickle(path)
        assert loaded["a"].dtype == np.float32 and np.array_equal(loaded["a"], data["a"])
        assert loaded["b"][2] == {1, 2} and loaded["c"]["k"].tolist() == ["car", "truck"]


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_code_is_refused_before_import(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"infos": [_Exploit()]}))
    with pytest.raises(InputError, match=r"evil\.pkl.*(posix|os)\.system"):
        load_pickle(path)


@pytest.mark.parametrize("cut", [1, 10, 50])
def test_truncated_and_missing(tmp_path, cut):
    good = pickle.dumps({"infos": [{"token": "t", "x": np.zeros(20)}]})
    path = tmp_path / "cut.pkl"
    path.write_bytes(good[:-cut])
    with pytest.raises(InputError, match="cut.pkl"):
        load_pickle(path)
    with pytest.raises(InputError, match="no such file"):
        load_pickle(tmp_path / "missing.pkl")
