"""`--executor ray` against the local pool: same bytes, one-line errors, a killed worker retried.

Everything runs on one local Ray instance with 2 CPUs (the session fixture `ray_instance`);
the module is skipped without the ray extra, except the checks that need no Ray.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from forcewatch.cli import build_app
from pipeline.build import build_dataset
from pipeline.errors import ExecutorError
from pipeline.executor import LocalExecutor, RayExecutor
from sim_collect.collect import EpisodeJob, collect
from tests.synthetic.generator import Anomaly, make_episode
from tests.synthetic.writers import write_mcap_ros2

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group("ray")  # one worker, so one Ray instance per session


def make_sources(folder: Path, stem: str, n: int, seconds: float) -> Path:
    """n synthetic MCAP episodes folder/ep/<stem>NN.mcap and a copy of sim.yaml reading them."""
    (folder / "ep").mkdir(parents=True)
    for seed in range(n):
        anomalies = [Anomaly("spike", 0.8, 0.05)] if seed % 2 else []
        episode = make_episode(seed, seconds, anomalies=anomalies)
        write_mcap_ros2(folder / "ep" / f"{stem}{seed:02d}.mcap", episode)
    data = yaml.safe_load((REPO / "datasets" / "sim.yaml").read_text())
    data["sources"] = ["ep/*.mcap"]
    recipe = folder / "sim.yaml"
    recipe.write_text(yaml.safe_dump(data))
    return recipe


def folder_bytes(folder: Path) -> dict[str, bytes]:
    """Every file of a folder (relative name -> bytes), info.json left out."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != "info.json"
    }


def assert_same_dataset(a: Path, b: Path) -> None:
    """Equal info.json (it holds no timing fields) and byte-identical arrays and indexes."""
    assert json.loads((a / "info.json").read_text()) == json.loads((b / "info.json").read_text())
    assert folder_bytes(a) == folder_bytes(b) and folder_bytes(a)


class TaskKiller(threading.Thread):
    """Kills (SIGKILL) the first process whose title starts with `title`: a Ray worker
    running that task; records the pid and the title."""

    def __init__(self, title: str) -> None:
        super().__init__(daemon=True)
        self.title = title.encode()
        self.killed: list[tuple[int, str]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            for proc in Path("/proc").iterdir():
                if not proc.name.isdigit():
                    continue
                try:
                    cmdline = (proc / "cmdline").read_bytes()
                except OSError:
                    continue
                title = cmdline.split(b"\0")[0]  # a process title is padded with NULs
                if title.startswith(self.title):
                    os.kill(int(proc.name), signal.SIGKILL)
                    self.killed.append((int(proc.name), title.decode(errors="replace")))
                    return
            time.sleep(0.002)


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sources(tmp_path_factory.mktemp("sources"), "ep", 4, 4.0)  # ingest ~0.5 s each


@pytest.fixture(scope="module")
def local_dataset(sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("local") / "ds"
    build_dataset(sources, out, jobs=1)
    return out


@pytest.fixture(scope="module")
def slow_sources(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two long episodes for the kill tests: an ingest task runs for seconds, so the killer
    finds it running however fast the machine (4 s episodes were done before it looked, in
    CI's unloaded run)."""
    return make_sources(tmp_path_factory.mktemp("slow"), "ep", 2, 40.0)


@pytest.fixture(scope="module")
def slow_local_dataset(slow_sources: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("slow-local") / "ds"
    build_dataset(slow_sources, out, jobs=1)
    return out


def test_ray_dataset_matches_local_and_shares_the_cache(
    ray_instance: Any, sources: Path, local_dataset: Path, tmp_path: Path
) -> None:
    seen: list[tuple[int, int, str, bool]] = []
    out = tmp_path / "ray" / "ds"
    build_dataset(
        sources,
        out,
        executor=RayExecutor(2),
        cache_dir=tmp_path / "cache",
        progress=lambda *a: seen.append(a),
    )
    assert [s[0] for s in seen] == [1, 2, 3, 4] and {s[1] for s in seen} == {4}
    assert_same_dataset(local_dataset, out)
    # The CLI on the local build's cache: every source reused, the same arrays.
    again = tmp_path / "again"
    cache = local_dataset.parent / ".cache" / "canonical"
    res = CliRunner().invoke(
        build_app(),
        ["dataset", str(sources), "--out", str(again), "--executor", "ray", "--cache", str(cache)],
    )
    assert res.exit_code == 0, res.output
    assert "sources: 4 (4 reused from cache)" in res.output
    assert folder_bytes(again) == folder_bytes(local_dataset)


def test_ray_worker_killed_mid_ingest_is_retried(
    ray_instance: Any, slow_sources: Path, slow_local_dataset: Path, tmp_path: Path
) -> None:
    sources, local_dataset = slow_sources, slow_local_dataset
    killer = TaskKiller("ray::ingest ep")
    killer.start()
    out = tmp_path / "ray" / "ds"
    try:
        build_dataset(sources, out, executor=RayExecutor(2), cache_dir=tmp_path / "cache")
    finally:
        killer.stop.set()
        killer.join()
    assert len(killer.killed) == 1, "no ingest task was running to be killed"
    victim = killer.killed[0][1].split()[1]  # the source the killed worker was ingesting
    assert (sources.parent / "ep" / victim).is_file()
    assert_same_dataset(local_dataset, out)  # the killed task was rerun: same bytes


def test_ray_worker_killed_without_retries_fails_in_one_line_and_keeps_old(
    ray_instance: Any, slow_local_dataset: Path, tmp_path: Path
) -> None:
    # Sources of their own name, so the killer cannot take a worker of an earlier test's
    # ingest for one of this build's (that build then succeeded: DID NOT RAISE).
    sources = make_sources(tmp_path / "src", "nr", 2, 40.0)
    out = tmp_path / "ds"
    shutil.copytree(slow_local_dataset, out)  # an older dataset at out, marked
    (out / "older").write_text("a successful build would have replaced this folder")
    before = folder_bytes(out)
    killer = TaskKiller("ray::ingest nr")
    killer.start()
    try:
        with pytest.raises(ExecutorError) as err:
            build_dataset(sources, out, executor=RayExecutor(2, max_retries=0))
    finally:
        killer.stop.set()
        killer.join()
    assert len(killer.killed) == 1, "no ingest task was running to be killed"
    victim = killer.killed[0][1].split()[1]
    message = str(err.value)
    assert message.startswith(f"ray task ingest {victim} failed after max_retries=0: ")
    assert "\n" not in message
    assert folder_bytes(out) == before  # the partial build never became visible
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".ds.")]


def test_ray_failed_task_is_the_same_one_line_error_as_local(
    ray_instance: Any, tmp_path: Path
) -> None:
    recipe = make_sources(tmp_path, "bad", 2, 2.0)
    (tmp_path / "ep" / "bad01.mcap").write_bytes(b"\x89MCAP0\r\nnot really")
    results = {
        executor: CliRunner().invoke(
            build_app(),
            [
                *("dataset", str(recipe), "--out", str(tmp_path / executor)),
                *("--jobs", "2", "--executor", executor),
            ],
        )
        for executor in ("local", "ray")
    }
    for res in results.values():
        assert res.exit_code == 1 and "Traceback" not in res.output, res.output
        message = res.output.strip()  # the progress bar leaves a blank line before it
        assert message.startswith("error: ") and "\n" not in message, res.output
        assert "bad01.mcap" in res.output
    assert results["local"].output == results["ray"].output
    assert not (tmp_path / "ray").exists()


def _manifest_without_timing(folder: Path) -> dict[str, Any]:
    data = json.loads((folder / "manifest.json").read_text())
    for entry in data["episodes"]:
        entry.pop("real_time_factor")
    return dict(data)


def test_ray_collect_is_byte_identical_to_local(ray_instance: Any, tmp_path: Path) -> None:
    jobs = [EpisodeJob("flat", seed, 2.0) for seed in (3, 4)]
    collect(jobs, tmp_path / "local", workers=2, info={"seed": 3})
    res = CliRunner().invoke(
        build_app(),
        [
            *("collect", "--scenario", "flat", "--seed", "3", "--episodes", "2", "--duration", "2"),
            *("--out", str(tmp_path / "ray"), "--executor", "ray", "--jobs", "2"),
        ],
    )
    assert res.exit_code == 0, res.output
    local = sorted((tmp_path / "local").glob("*.mcap"))
    assert [p.name for p in local] == ["flat_s3.mcap", "flat_s4.mcap"]
    for path in local:
        assert path.read_bytes() == (tmp_path / "ray" / path.name).read_bytes()
    ray_manifest = _manifest_without_timing(tmp_path / "ray")
    local_manifest = _manifest_without_timing(tmp_path / "local")
    assert ray_manifest["episodes"] == local_manifest["episodes"]


def _ray_head_processes(driver_pid: int) -> list[str]:
    """Command lines of live processes of the local Ray head a forcewatch process started."""
    marker = f"fw-ray-{driver_pid}-"
    found = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmdline:
            found.append(cmdline)
    return found


def test_ray_collect_ctrl_c_keeps_finished_episodes(tmp_path: Path) -> None:
    """The local Ray head runs in a session of its own (pipeline.executor.LocalRayHead): a
    Ctrl-C to the terminal's process group reaches the driver only, which cancels the tasks,
    keeps the finished episodes and stops the head. Before, the SIGINT also reached Ray's
    services and sometimes crashed the driver's core worker (exit 1)."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    from tests.cli.test_interrupt import _ctrl_c, _group_gone, _start, _wait_for

    out, staged = tmp_path / "episodes", ".episodes.tmp-*"  # forcewatch.base.files.staging_dir
    args = ["collect", "--scenario", "flat", "--episodes", "40", "--duration", "1", "--jobs", "2"]
    proc = _start([*args, "--out", str(out), "--executor", "ray"], tmp_path)
    _wait_for(proc, lambda: len(list(tmp_path.glob(f"{staged}/*.mcap"))) >= 4)
    _ctrl_c(proc)  # to the whole process group: the local Ray instance's processes too
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    kept_dir = tmp_path / "episodes.interrupted"
    files = sorted(p.name for p in kept_dir.iterdir())
    episodes = [f for f in files if f.endswith(".mcap")]
    assert files == [*episodes, "manifest.json"] and 1 <= len(episodes) < 40
    assert err.strip().splitlines()[-1] == (
        f"interrupted: kept {len(episodes)} of 40 episodes (finished ones, listed in "
        f"manifest.json) in {kept_dir}"
    )
    manifest = json.loads((kept_dir / "manifest.json").read_text())
    assert sorted(e["file"] for e in manifest["episodes"]) == episodes
    assert not out.exists() and not list(tmp_path.glob(staged))
    assert _group_gone(proc.pid, 15.0), "a Ray process outlived the interrupted collect"
    deadline = time.monotonic() + 15.0
    while _ray_head_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _ray_head_processes(proc.pid), "the local Ray head outlived the collect"
    assert not list(Path(tempfile.gettempdir()).glob(f"fw-ray-{proc.pid}-*"))


def test_ray_head_stops_when_the_driver_is_killed(tmp_path: Path) -> None:
    """A driver killed outright (SIGKILL: no Ctrl-C handling, no LocalRayHead.stop) takes its
    local Ray instance down with it (PR_SET_PDEATHSIG on `ray start`); before, the head and its
    services ran on, in a session of their own, after the driver was gone."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    from tests.cli.test_interrupt import _start, _wait_for

    args = ["collect", "--scenario", "flat", "--episodes", "40", "--duration", "1", "--jobs", "2"]
    proc = _start([*args, "--out", str(tmp_path / "episodes"), "--executor", "ray"], tmp_path)
    _wait_for(proc, lambda: len(list(tmp_path.glob(".episodes.tmp-*/*.mcap"))) >= 2)
    assert _ray_head_processes(proc.pid), "no local Ray head found while collecting"
    proc.kill()  # the driver only: its head is in a session of its own
    proc.communicate(timeout=30)
    deadline = time.monotonic() + 30.0
    while _ray_head_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _ray_head_processes(proc.pid), "the local Ray head outlived its killed driver"


def _plain(value: Any) -> Any:
    """Dataclasses, dicts and lists with every array as (dtype, shape, bytes), for ==."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        return (str(value.dtype), value.shape, value.tobytes())
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def test_ray_scores_like_the_local_pool(ray_instance: Any, tmp_path: Path) -> None:
    from export.calibration.evaluate import score_files
    from pipeline.ingest import write_canonical
    from tests.bundle_factory import OracleScorer, make_module_bundle

    bundle = make_module_bundle(tmp_path / "bundle", OracleScorer())
    paths = []
    for seed, anomalies in ((0, []), (1, [Anomaly("force_step", 1.5)])):
        ep = make_episode(seed, 3.0, anomalies=anomalies)
        ep.metadata.update(rate_hz=1000.0, scenario="flat")
        paths.append(write_canonical(tmp_path / f"ep{seed}.parquet", ep))
    recipe = REPO / "datasets" / "sim.yaml"
    seen: list[int] = []
    on_ray = score_files(
        bundle,
        paths,
        recipe,
        None,
        baselines=False,
        executor=RayExecutor(2),
        on_done=lambda ep, n, total: seen.append(n),
    )
    local = score_files(bundle, paths, recipe, None, jobs=1, baselines=False)
    assert seen == [1, 2]
    assert [s.path for s in on_ray] == [str(p) for p in paths]  # input order
    assert _plain(on_ray) == _plain(local)


def test_local_executor_pool_returns_every_result_by_index() -> None:
    got: dict[int, str] = {}
    LocalExecutor(2).map_unordered(
        os.path.basename, ["/a/x", "/b/y", "/c/z"], lambda i, r: got.update({i: r})
    )
    assert got == {0: "x", 1: "y", 2: "z"}


@pytest.mark.parametrize("verb", ["collect", "dataset", "calibrate", "evaluate"])
def test_verbs_offer_the_executor_option(verb: str) -> None:
    res = CliRunner().invoke(build_app(), [verb, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "--executor" in res.output
    assert "'.[ray]'" in res.output  # the brackets survive rich's markup


def test_unknown_executor_is_a_one_line_error(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        build_app(),
        ["collect", "--scenario", "flat", "--out", str(tmp_path / "e"), "--executor", "spark"],
    )
    assert res.exit_code == 1
    assert res.output == "error: executor 'spark' is unknown (have: local, ray)\n"


def test_default_path_does_not_import_ray_and_missing_ray_is_one_line() -> None:
    code = (
        "import sys\n"
        "import forcewatch.cli, sim_collect.collect, pipeline.build, export.calibration.evaluate\n"
        "assert 'ray' not in sys.modules, 'ray imported on the default path'\n"
        "sys.modules['ray'] = None  # as if the extra were not installed\n"
        "from pipeline.executor import make_executor\n"
        "try:\n"
        "    make_executor('ray', 2)\n"
        "except Exception as exc:\n"
        "    print(type(exc).__name__, exc)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert out.stdout == (
        "ExecutorError --executor ray needs Ray, which is not installed: pip install '.[ray]'\n"
    )


def test_unreachable_ray_address_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    out = subprocess.run(
        [
            *(sys.executable, "-m", "forcewatch", "dataset", str(REPO / "datasets" / "sim.yaml")),
            *("--out", str(tmp_path / "ds"), "--executor", "ray"),
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO), "RAY_ADDRESS": "127.0.0.1:1"},
        timeout=60,
    )
    assert out.returncode == 1
    assert out.stderr == (
        "error: cannot reach the Ray cluster at RAY_ADDRESS=127.0.0.1:1: Connection refused "
        "(ray start --head there, or unset RAY_ADDRESS for a local instance)\n"
    )
    assert not (tmp_path / "ds").exists()
