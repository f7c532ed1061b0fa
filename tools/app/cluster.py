"""Running a command's independent tasks (a report's replays, a folder's logs) in this process or
as dask.distributed tasks: `run_tasks(tasks, cluster)`.

A task is a top-level function and its arguments (picklable by reference: the workers import the
same fleetloc), a pure function of them that writes only its own report subfolder; the caller
writes the summary once every result is back, in the plan's order, so the output is the one of the
in-process run whatever the order the tasks finished in. `cluster`:

- None: one task after the other in this process, their output printed as they run (the default,
  what the commands did before there was a cluster);
- "local:N": a `distributed.LocalCluster` of N single-threaded worker processes on this machine
  (fewer when there are fewer tasks), started for the command and closed after it;
- "tcp://HOST:PORT": the workers of an existing Dask scheduler (`dask scheduler`, `dask worker`):
  they must run the same fleetloc and see the caller's files at the same paths (each task runs in
  the caller's working folder).

On a cluster each task's stdout and stderr are captured on its worker and printed here, in the
plan's order, once all are done. A task whose worker dies (killed, out of memory) is rescheduled by
the scheduler on another worker (up to distributed's `scheduler.allowed-failures`, 3 by default); a
task that raises is run again up to `retries` times (`Client.submit(retries=...)`) before its error
is the command's.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.app.code_fingerprint import code_fingerprint

#: `--cluster` as it is written: local:N, or a scheduler's tcp://HOST:PORT
CLUSTER_RE = re.compile(r"^(?:local:(?P<n>[0-9]+)|tcp://(?P<host>[^\s:/]+|\[[0-9a-fA-F:]+\]):(?P<port>[0-9]{1,5}))$")
#: how long a tcp:// scheduler is given to answer, and to have a worker attached [s]
CONNECT_TIMEOUT_S = 10.0
#: re-runs of a task that raised, before its error is the command's (a worker's death is not counted
#: here: the scheduler reschedules the tasks of a lost worker by itself)
RETRIES = 2

CLUSTER_HELP = ("local:N (a LocalCluster of N worker "
                "processes on this machine, started and closed by the command) or tcp://HOST:PORT (an existing "
                "Dask scheduler whose workers run the same fleetloc and see the same files at the same paths); "
                "results identical to the default, in-process run (docs/cluster.md)")


def cluster_option(text: str) -> str:
    """argparse `type=` of --cluster: local:N (N >= 1) or tcp://HOST:PORT (port 1..65535), as given."""
    m = CLUSTER_RE.match(text)
    if m is None:
        raise argparse.ArgumentTypeError(f"expected local:N or tcp://HOST:PORT, got {text!r}")
    if m["n"] is not None and int(m["n"]) < 1:
        raise argparse.ArgumentTypeError(f"local:N needs at least one worker, got {text!r}")
    if m["port"] is not None and not 1 <= int(m["port"]) <= 65535:
        raise argparse.ArgumentTypeError(f"the port must be in 1..65535, got {text!r}")
    return text


def add_cluster_option(p: argparse.ArgumentParser, what: str = "run the independent replays as dask.distributed "
                                                                 "tasks") -> None:
    """--cluster on a command whose runs are independent (default: in-process); `what` its help's start."""
    p.add_argument("--cluster", type=cluster_option, default=None, metavar="local:N|tcp://HOST:PORT",
                   help=f"{what}: {CLUSTER_HELP}")


@dataclass(frozen=True)
class Task:
    """One independent unit of work: `fn(*args, **kwargs)`; `label` names it in progress and errors."""

    label: str
    fn: Callable
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Outcome:
    """What a task returned, what it printed (on a cluster: captured there; in-process: already
    printed, empty here) and its wall time [s] where it ran."""

    value: object
    stdout: str
    stderr: str
    wall_s: float


@dataclass(frozen=True)
class Batch:
    """Every task's Outcome in the plan's order, `wall_s` the whole batch took here [s] and `workers`
    (0: in-process)."""

    outcomes: tuple[Outcome, ...]
    wall_s: float
    workers: int
    cluster: str | None

    @property
    def values(self) -> list:
        return [o.value for o in self.outcomes]

    @property
    def task_s(self) -> float:
        """The tasks' wall times added up [s]: what one worker would have taken, had they not shared the
        machine's cores (on a loaded machine each task runs slower beside the others)."""
        return sum(o.wall_s for o in self.outcomes)

    def line(self) -> str:
        """One line: where the tasks ran, the batch's wall time, the tasks' total and their ratio (how
        many ran at a time on average: not a speed-up over the in-process run, whose tasks each run
        faster alone; `fleetloc bench cluster` measures that)."""
        plural = "s" if self.workers != 1 else ""
        where = f"{self.cluster} ({self.workers} worker{plural})" if self.cluster else "this process"
        return (f"{len(self.outcomes)} tasks on {where}: {self.wall_s:.1f} s wall for {self.task_s:.1f} s of task time "
                f"({self.task_s / max(self.wall_s, 1e-9):.2f} running at a time)")


def run_tasks(tasks: Sequence[Task], cluster: str | None = None, *, progress=None, retries: int = RETRIES) -> Batch:
    """Run `tasks` (module docstring) in-process or on `cluster`; their outcomes in the order given.
    `progress`: a tools.progress bar factory (counting finished tasks on a cluster; in-process the
    tasks show their own), or None."""
    t0 = time.perf_counter()
    if cluster is None:
        outcomes = [_timed(t) for t in tasks]
        return Batch(tuple(outcomes), time.perf_counter() - t0, 0, None)
    with _client(cluster, len(tasks)) as client:
        workers = len(client.scheduler_info()["workers"])
        outcomes = _on_cluster(client, tasks, cluster, progress, retries)
    return Batch(tuple(outcomes), time.perf_counter() - t0, workers, cluster)


def _timed(task: Task) -> Outcome:
    t0 = time.perf_counter()
    value = task.fn(*task.args, **task.kwargs)
    return Outcome(value, "", "", time.perf_counter() - t0)


def run_captured(fn: Callable, args: tuple, kwargs: dict, cwd: str, code: str) -> Outcome:
    """On a worker: `fn(*args, **kwargs)` in the caller's folder `cwd`, stdout and stderr captured;
    refused when the worker's fleetloc is not the caller's (`code`, its code_fingerprint): its results
    would not be the in-process run's."""
    import socket

    if code_fingerprint() != code:
        raise FleetlocError(f"worker {socket.gethostname()} runs other fleetloc code than this command "
                            f"(fingerprint {code_fingerprint()}, here {code}): install the same fleetloc on "
                            "every worker, and do not change it while a --cluster run is going")
    if not os.path.isdir(cwd):
        raise FleetlocError(f"worker {socket.gethostname()} has no folder {cwd}: the workers must see the "
                            "caller's files at the same paths")
    out, err = io.StringIO(), io.StringIO()
    before = os.getcwd()
    t0 = time.perf_counter()
    try:
        os.chdir(cwd)  # every task of a command asks for the same folder: threads of one worker agree
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            value = fn(*args, **kwargs)
    finally:
        os.chdir(before)
    return Outcome(value, out.getvalue(), err.getvalue(), time.perf_counter() - t0)


@contextlib.contextmanager
def _client(cluster: str, n_tasks: int):
    """A distributed.Client on `cluster` (a LocalCluster started here for local:N, closed after)."""
    import logging

    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")  # before distributed is imported, here and in
    from distributed import Client, LocalCluster  # the workers LocalCluster starts: its INFO lines are noise

    m = CLUSTER_RE.match(cluster)
    if m is None:  # cluster_option refused it already when it came from the command line
        raise FleetlocError(f"--cluster {cluster}: expected local:N or tcp://HOST:PORT")
    if m["n"] is not None:
        n = max(1, min(int(m["n"]), n_tasks))  # a worker without a task would only cost its start
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, silence_logs=logging.ERROR) as local, Client(local) as client:
            yield client
        return
    import socket

    try:  # a closed port is said at once: distributed's client would retry it until its timeout
        socket.create_connection((m["host"].strip("[]"), int(m["port"])), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise FleetlocError(f"--cluster {cluster}: no Dask scheduler there ({exc.strerror or exc})") from None
    try:
        client = Client(cluster, timeout=f"{CONNECT_TIMEOUT_S}s")
    except OSError as exc:
        raise FleetlocError(f"--cluster {cluster}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                            f"({exc})") from None
    with client:
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        except TimeoutError:
            raise FleetlocError(f"--cluster {cluster}: the scheduler has no worker (start some with "
                                f"`dask worker {cluster}`)") from None
        yield client


def _on_cluster(client, tasks: Sequence[Task], cluster: str, progress, retries: int) -> list[Outcome]:
    """Submit every task, wait for all (a bar counting them), their outcomes in the plan's order."""
    import uuid

    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    cwd = os.getcwd()
    run = uuid.uuid4().hex[:8]  # keys unique to this command: a shared scheduler may hold another's
    code = code_fingerprint()
    futures = [client.submit(run_captured, t.fn, t.args, t.kwargs, cwd, code, key=f"fleetloc-{run}-{i}-{t.label}",
                             retries=retries, pure=False) for i, t in enumerate(tasks)]
    labels = {f.key: t.label for f, t in zip(futures, tasks)}
    done = as_completed(futures)
    if progress is not None:
        done = progress(done, "tasks", len(futures))
    try:
        for future in done:
            if future.status == "error":
                future.result()  # the task's own error, raised here
    except KilledWorker as exc:
        raise FleetlocError(f"--cluster {cluster}: task {labels.get(exc.task, exc.task)} killed its worker each "
                            "time it ran (out of memory?)") from None
    except ImportError as exc:  # a worker without fleetloc
        raise FleetlocError(f"--cluster {cluster}: a worker could not run a fleetloc task ({exc}): the workers "
                            "need the same fleetloc installed") from None
    finally:
        client.cancel([f for f in futures if not f.done()])
    return client.gather(futures)
