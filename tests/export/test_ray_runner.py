"""cade-study --ray on a local 2-CPU Ray (loopback only): same report as the local runner,
finished trials not rerun, a lost worker's trial retried, a failed trial reported."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cade.export import ray_runner, study

TINY = ["advantages", "--methods", "mgae", "--seeds", "1", "--steps", "1000", "--episodes", "1",
        "--update-mode", "batch", "--jobs", "1"]
"""One trial of the cliff world: a 1000-step training run and one evaluation episode per level."""


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(ray_runner.SINGLE_NODE_ENV, "0")  # every Ray server on 127.0.0.1
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            pytest.fail("the Ray tests need the cluster extra: scripts/bootstrap.sh "
                        "train,dev,cluster (scripts/test.sh installs it)")
        ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1",
                 log_to_driver=False, logging_level="WARNING")
        try:
            assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
            yield ray
        finally:
            ray.shutdown()


def _outputs(base: Path) -> tuple[dict[str, int], str]:
    """Modification times of a run's checkpoint and evaluation, and its training log's rows
    (a resumed run rewrites the log up to its checkpoint: same rows, new time)."""
    times = {n: (base / n).stat().st_mtime_ns for n in ("checkpoint.pt", "eval.json")}
    return times, (base / "progress.csv").read_text()


def test_ray_study_equals_local_and_resumes(tmp_path: Path, local_ray: Any,
                                            capsys: pytest.CaptureFixture) -> None:
    assert study.main([*TINY, "--out", str(tmp_path / "local")]) == 0
    assert study.main([*TINY, "--out", str(tmp_path / "ray"), "--ray"]) == 0
    out = capsys.readouterr().out
    run = tmp_path / "ray" / "cliff-1k" / "mgae" / "s1"
    assert f"done: {run}" in out
    local_report = (tmp_path / "local" / "cliff-1k" / "report-advantages.md").read_text()
    ray_report = (tmp_path / "ray" / "cliff-1k" / "report-advantages.md").read_text()
    assert ray_report == local_report
    assert "| mgae |" in ray_report
    evals = [json.loads((tmp_path / d / "cliff-1k" / "evals-advantages.json").read_text())
             for d in ("local", "ray")]
    assert evals[0] == evals[1]
    before = _outputs(run)
    # a restarted driver: the finished trial is neither retrained nor re-evaluated
    assert study.main([*TINY, "--out", str(tmp_path / "ray"), "--ray"]) == 0
    assert _outputs(run) == before
    assert (tmp_path / "ray" / "cliff-1k" / "report-advantages.md").read_text() == local_report


def test_lost_worker_is_retried_and_failures_reported(tmp_path: Path, local_ray: Any,
                                                      capsys: pytest.CaptureFixture) -> None:
    def trial(job: tuple[Path, int]) -> None:
        folder, n = job
        attempt = folder / f"attempt-{n}"
        if n == 0 and not attempt.exists():  # the first try of trial 0 loses its worker
            child = subprocess.Popen(["sleep", "60"])  # as a trial's cade-train would be
            attempt.write_text(str(child.pid))
            os._exit(1)
        if n == 2:
            raise RuntimeError(f"trial {n} failed; see its log")
        (folder / f"result-{n}").write_text(str(n * n))

    jobs = [(tmp_path, n) for n in range(3)]
    with pytest.raises(RuntimeError, match=r"2\): trial 2 failed; see its log$"):
        ray_runner.run_trials(trial, jobs, "", retries=1, label=lambda j: f"({j[1]})")
    assert [(tmp_path / f"result-{n}").read_text() for n in (0, 1)] == ["0", "1"]
    # Ray ends the lost worker's children: a retried trial never shares its folder with them
    orphan = Path(f"/proc/{(tmp_path / 'attempt-0').read_text()}/stat")
    deadline = time.monotonic() + 10
    while orphan.exists() and orphan.read_text().split()[2] != "Z":
        assert time.monotonic() < deadline, "the lost worker's child still runs"
        time.sleep(0.1)
    out = capsys.readouterr().out
    assert "done: (0)" in out and "done: (1)" in out and "done: (2)" not in out
    with pytest.raises(RuntimeError, match="more than the cluster has"):
        ray_runner.run_trials(trial, jobs[:1], "", cpus_per_trial=3.0)
