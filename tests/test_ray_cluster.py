"""``--executor ray --address HOST:PORT`` against a running Ray cluster, as a cluster user runs it.

The module starts its own two-node cluster with the ``ray start`` CLI of this environment: a
head node and a worker node of one CPU each, in a private ``--temp-dir``. Every command then
runs as a user would run it, ``python -m cmmi_bench ... --executor ray --address HOST:PORT``
in a subprocess (``convert mcap`` in this process, which then joins the cluster as its
driver), and its output must equal the local executor's byte for byte (the datasets) or
score for score (NAVSIM). The cluster is stopped by its own processes, never with
``ray stop`` (which stops every Ray instance of the machine): each node runs under
``ray start --block`` as the leader of its own process group and shuts its node down on
SIGTERM; what is still alive afterwards in the group, or names the temp dir, is killed.
"""

from __future__ import annotations

import json
import operator
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pytest
import ray
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parent / "core"))
sys.path.insert(0, str(Path(__file__).resolve().parent / "adapters"))
from test_executors import CONFIG, DURATION, IMAGE, SCENES, SEED, _files  # noqa: E402
from test_mcap import write_drive  # noqa: E402

from cmmi_bench.adapters.mcap import McapAdapter  # noqa: E402
from cmmi_bench.cli.app import app  # noqa: E402
from cmmi_bench.core.conversion import convert  # noqa: E402
from cmmi_bench.core.executors import ExecutorKind, LocalExecutor, RayClusterUnreachable, RayExecutor, executor_for  # noqa: E402
from cmmi_bench.core.store import MANIFEST_FILE  # noqa: E402
from cmmi_bench.metrics.navsim.dataset import evaluate  # noqa: E402
from cmmi_bench.metrics.protocols import NavsimVersion
from cmmi_bench.render.mcap_export import export_mcap  # noqa: E402
from cmmi_bench.synth.adapter import SyntheticAdapter  # noqa: E402

pytestmark = pytest.mark.slow  # a cluster of two nodes and three commands as subprocesses: about 30 s

RAY = Path(sys.executable).with_name("ray")
#: Node processes shut down at once on SIGTERM (Ray's default drains for 30 s first); no usage stats.
ENV = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"} | {
    "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
    "RAY_USAGE_STATS_ENABLED": "0",
    "OMP_NUM_THREADS": "1",
}
READY = "block forever"  # what `ray start --block` prints once its node has joined
START_TIMEOUT_S = 90.0
COMMAND_TIMEOUT_S = 120.0


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _start_node(args: list[str], temp_dir: Path, log: Path) -> subprocess.Popen[bytes]:
    """``ray start ARGS --block`` in its own process group, its output in ``log``."""
    with open(log, "wb") as out:
        return subprocess.Popen(
            [str(RAY), "start", *args, "--num-cpus=1", f"--temp-dir={temp_dir}", "--disable-usage-stats", "--block"],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=ENV,
            start_new_session=True,
        )


def _wait_joined(node: subprocess.Popen[bytes], log: Path, deadline: float) -> None:
    """Until ``ray start --block`` says its node has joined the cluster."""
    while READY not in log.read_text(errors="replace"):
        if node.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"{' '.join(map(str, node.args))} did not come up:\n{log.read_text(errors='replace')[-3000:]}")
        time.sleep(0.2)


def _stop_node(node: subprocess.Popen[bytes]) -> None:
    """SIGTERM to ``ray start --block`` (it stops its node's processes), then SIGKILL to its group's rest."""
    if node.poll() is None:
        node.send_signal(signal.SIGTERM)
        try:
            node.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(node.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass  # the group is gone: every process of the node has exited
    node.wait()


def _naming(text: str) -> list[int]:
    """Ids of the processes whose command line names ``text`` (the cluster's private temp dir)."""
    found: list[int] = []
    proc = Path("/proc")
    for entry in proc.iterdir() if proc.is_dir() else ():  # Linux; elsewhere the process groups must do
        try:
            if entry.name.isdigit() and text.encode() in (entry / "cmdline").read_bytes():
                found.append(int(entry.name))
        except OSError:
            continue  # exited while we looked
    return found


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """The address (HOST:PORT) of a running two-node Ray cluster, stopped after the module."""
    temp_dir = Path(tempfile.mkdtemp(prefix="cmmi-ray-"))  # short: Ray's socket paths live under it
    address = f"127.0.0.1:{_free_port()}"
    nodes: list[subprocess.Popen[bytes]] = []
    try:
        started = time.monotonic()
        # started together: the worker node's ray start retries the head until it answers
        logs = {"head": temp_dir / "head.log", "worker": temp_dir / "worker.log"}
        nodes.append(
            _start_node(
                ["--head", f"--port={address.rsplit(':', 1)[1]}", "--include-dashboard=false"], temp_dir, logs["head"]
            )
        )
        nodes.append(_start_node([f"--address={address}"], temp_dir, logs["worker"]))
        for node, log in zip(nodes, logs.values(), strict=True):
            _wait_joined(node, log, started + START_TIMEOUT_S)
        print(f"two-node cluster up in {time.monotonic() - started:.1f} s")
        yield address
    finally:
        for node in reversed(nodes):
            _stop_node(node)
        left = _naming(str(temp_dir))
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp_dir, ignore_errors=True)
        assert not left, f"processes of the test cluster outlived their node: {left}"


@pytest.fixture(scope="module")
def local_dataset(tmp_path_factory) -> Path:
    """The synthetic dataset of test_executors, converted in this process (the local executor)."""
    root = tmp_path_factory.mktemp("local") / "ds"
    convert(SyntheticAdapter(SCENES, SEED, CONFIG), root, executor=LocalExecutor(1), progress=False)
    return root


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``cmmi-bench ARGS`` in a subprocess, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "cmmi_bench", *args], capture_output=True, text=True, env=ENV, timeout=COMMAND_TIMEOUT_S
    )


def test_convert_on_a_running_cluster_writes_the_same_bytes(cluster, local_dataset, tmp_path):
    out = tmp_path / "ray"
    done = _cli(
        "convert",
        "synthetic",
        str(out),
        "--scenes",
        str(SCENES),
        "--seed",
        str(SEED),
        "--duration",
        str(DURATION),
        "--event-share",
        "1",
        "--image-size",
        f"{IMAGE[0]}x{IMAGE[1]}",
        "--executor",
        "ray",
        "--address",
        cluster,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    ray_files, local_files = _files(out), _files(local_dataset)
    assert any(name.startswith("payloads/") for name in ray_files) and len(ray_files) > 4 * SCENES
    assert sorted(ray_files) == sorted(local_files)
    assert ray_files == local_files


def test_navsim_eval_on_a_running_cluster_equals_local(cluster, local_dataset, tmp_path):
    local = evaluate(local_dataset, None, None, NavsimVersion.V2)
    assert local.summary()["scenes"] > 4  # more chunks than one
    out = tmp_path / "ray"
    done = _cli(
        "eval",
        "navsim",
        "--data",
        str(local_dataset),
        "--pred",
        "expert",
        "--version",
        "v2",
        "--out",
        str(out),
        "--executor",
        "ray",
        "--address",
        cluster,
        "--chunk-scenes",
        "3",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((out / "metrics.json").read_text())["summary"] == local.summary()
    assert pl.read_parquet(out / "per_sample.parquet").equals(local.per_scene())


def test_mcap_convert_on_a_running_cluster_writes_the_same_bytes(cluster, local_dataset, tmp_path):
    # five scenes, five tasks: two exported scenes in one file (each read over its own time
    # window), two hand-built ROS 2 recordings in a subfolder and a truncated one
    src = tmp_path / "recordings"
    (src / "drives").mkdir(parents=True)
    export_mcap(local_dataset, src / "exported.mcap", progress=False)
    write_drive(src / "drives" / "odom.mcap", seconds=2.0)
    write_drive(src / "drives" / "tf.mcap", pose_source="tf", seconds=2.0)
    # a recording cut short (a crash while recording): skipped, with its reason in the manifest,
    # which needs the worker's InputError to reach the driver intact
    (src / "drives" / "truncated.mcap").write_bytes((src / "drives" / "odom.mcap").read_bytes()[:4000])
    adapter = McapAdapter(src)
    assert len(adapter.scenes()) == 5
    local = tmp_path / "local"
    convert(adapter, local, executor=LocalExecutor(1), progress=False)
    out = tmp_path / "ray"
    # in this process (the subprocess path is the tests' above): this process joins the cluster as the driver
    done = CliRunner().invoke(app, ["convert", "mcap", str(src), str(out), "--executor", "ray", "--address", cluster])
    assert done.exit_code == 0, done.output
    assert not ray.is_initialized()  # the executor left the cluster it joined
    ray_files, local_files = _files(out), _files(local)
    counts = json.loads(ray_files[MANIFEST_FILE])["counts"]
    assert (counts["scenes"], counts["skipped"]) == (4, 1)
    assert any(name.startswith("payloads/") for name in ray_files)
    assert sorted(ray_files) == sorted(local_files)
    assert ray_files == local_files


def test_an_address_with_nothing_listening_is_exit_2_naming_it(tmp_path, monkeypatch):
    address = f"127.0.0.1:{_free_port()}"  # bound and closed: nothing listens there
    out = tmp_path / "never"
    # a subprocess with a timeout: Ray itself retries the connection for minutes, a regression must not hang the suite
    done = _cli("convert", "synthetic", str(out), "--scenes", "1", "--executor", "ray", "--address", address)
    assert done.returncode == 2, done.stderr[-3000:]
    assert address in done.stderr and "Traceback" not in done.stderr
    assert not out.exists()  # refused before anything is written
    # RAY_ADDRESS, the address the executor uses without --address, is checked the same way
    monkeypatch.setenv("RAY_ADDRESS", f"ray://{address}")
    with pytest.raises(RayClusterUnreachable, match=f"ray://{address}"):
        executor_for(ExecutorKind.ray)
    # "auto" is Ray's to resolve; when it finds no cluster, its ConnectionError becomes the same usage error
    monkeypatch.delenv("RAY_ADDRESS")

    def no_cluster(**_: object) -> None:
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "init", no_cluster)
    with pytest.raises(RayClusterUnreachable, match="'auto'.*Could not find any running Ray instance"):
        RayExecutor("auto").map(operator.add, 1, [1])
