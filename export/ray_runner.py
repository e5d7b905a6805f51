"""Run a study's trials as Ray tasks: ``cade-study EXPERIMENT --ray [ADDRESS]``.

Each trial (one method and seed: its training run and its evaluations) becomes one Ray task that
asks for ``--cpus-per-trial`` CPUs; Ray places the tasks on the cluster's nodes. The task runs
the same trial function as the local runner, so the run folders, logs, checkpoints and the
report are the same files in the same places: ``--out`` must therefore be a folder every node
sees at the same path (a network file system), and every node needs cade installed at the same
path as the driver (one image for the whole cluster).

Resuming is the study's own: a trial's training resumes from the last checkpoint in its run
folder and an evaluation whose result is already there is skipped. A task whose worker is lost
(node gone, process killed) is retried by Ray up to ``--trial-retries`` times and resumes where
the lost one checkpointed; a restarted driver (the same command again) reruns nothing that
finished. Ray kills the processes a lost worker started (its process group), so a retried trial
never shares its folder with an orphaned one.

``ADDRESS`` is what ``ray.init`` takes (``auto``, ``HOST:6379``, ``ray://HOST:10001``); without
it the runner joins the cluster named by ``RAY_ADDRESS`` when set, else starts a Ray on this
machine bound to loopback only. The Ray package is the optional ``cluster`` extra
(``pip install 'cade[cluster]'``).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")

DEFAULT_CPUS_PER_TRIAL = 1.0
"""CPUs each trial asks Ray for (training runs one torch thread, see ``Args.torch_threads``)."""
DEFAULT_TRIAL_RETRIES = 3
"""Times Ray reruns a trial whose worker was lost (not one that failed by itself)."""
SINGLE_NODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch for single-node mode: "0" binds every Ray server to loopback (read when ``ray``
is imported)."""


class RayUnavailableError(RuntimeError):
    """The ``cluster`` extra is not installed."""


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def add_ray_arguments(p: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``, ``--cpus-per-trial``, ``--trial-retries`` (off unless ``--ray``)."""
    p.add_argument(
        "--ray", nargs="?", const="", default=None, metavar="ADDRESS",
        help="run every trial as a Ray task (ADDRESS as for ray.init, e.g. auto or "
             "HOST:6379; none: RAY_ADDRESS, else a Ray on this machine, loopback only); "
             "--out must be a folder all nodes share",
    )
    p.add_argument("--cpus-per-trial", type=_positive, default=DEFAULT_CPUS_PER_TRIAL,
                   help=f"CPUs a trial asks Ray for (default {DEFAULT_CPUS_PER_TRIAL:g})")
    p.add_argument("--trial-retries", type=_non_negative, default=DEFAULT_TRIAL_RETRIES,
                   help=f"reruns of a trial whose Ray worker was lost (default "
                        f"{DEFAULT_TRIAL_RETRIES})")


def _import_ray(local: bool) -> Any:
    if local:
        os.environ.setdefault(SINGLE_NODE_ENV, "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(
            "--ray needs the cluster extra: pip install 'cade[cluster]'"
        ) from None
    return ray


def connect(address: str) -> tuple[Any, bool]:
    """``(ray, started)``: join ``address`` (or ``RAY_ADDRESS``), else start a loopback Ray;
    a Ray already initialised in this process is used as it is (``started`` False)."""
    local = not address and not os.environ.get("RAY_ADDRESS")
    ray = _import_ray(local)
    if ray.is_initialized():
        return ray, False
    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": "WARNING"}
    if local:
        kwargs.update(include_dashboard=False, _node_ip_address="127.0.0.1")
    else:
        kwargs["address"] = address or None
    ray.init(**kwargs)
    return ray, True


def _first_line(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip()
    return text.splitlines()[-1] if text else type(cause).__name__


def run_trials(
    trial: Callable[[T], None],
    jobs: Sequence[T],
    address: str,
    cpus_per_trial: float = DEFAULT_CPUS_PER_TRIAL,
    retries: int = DEFAULT_TRIAL_RETRIES,
    label: Callable[[T], str] = str,
) -> None:
    """Run ``trial(job)`` for every job as a Ray task; prints ``done: <label>`` as each ends.

    Raises RuntimeError (one line) for the first trial that failed; the others still finish,
    so a rerun resumes only what is left.
    """
    ray, started = connect(address)
    try:
        cluster_cpus = ray.cluster_resources().get("CPU", 0.0)
        if cpus_per_trial > cluster_cpus:
            raise RuntimeError(f"--cpus-per-trial {cpus_per_trial:g} is more than the cluster "
                             f"has ({cluster_cpus:g} CPUs): no trial could start")
        remote = ray.remote(trial).options(
            num_cpus=cpus_per_trial, max_retries=retries, retry_exceptions=False,
            name="cade-study-trial",
        )
        pending = {remote.remote(job): job for job in jobs}
        print(f"ray: {len(pending)} trials on {cluster_cpus:g} CPUs, {cpus_per_trial:g} each",
              file=sys.stderr, flush=True)
        errors: list[str] = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ready[0])
            try:
                ray.get(ready[0])
            except Exception as exc:  # a RayTaskError wraps the trial's own error
                errors.append(f"{label(job)}: {_first_line(exc)}")
                continue
            print(f"done: {label(job)}", flush=True)
        if errors:
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise RuntimeError(errors[0] + more)
    finally:
        if started:
            ray.shutdown()
