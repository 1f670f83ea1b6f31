"""A sweep on a real two-node Ray cluster survives the loss of a node (slow; Linux).

The cluster runs on this machine: a head node and a second node on the loopback address
127.0.0.2, one CPU each, in a temporary folder of their own, so that this test finds (and at the
end stops) only the processes it started. Three sweeps of the same jobs run on it: one without
a kill (the reference time), then two in which the second node's raylet is SIGKILLed while a run
is in flight on it, once while that node's tasks write the run folders (the nodes see the same
folder) and once while they ship the run files back (``RCNMP_RAY_SHIP_FILES=1``, as a node without
the folder does). Every run must end with the history of an uninterrupted local run
(its times aside). What the losses cost is printed (``pytest -s``) for docs/ray.md.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from rcnmp_opt.running.rundir import read_history
from rcnmp_opt.running.runner import optimize
from rcnmp_opt.running.sweep import SHIP_ENV, Job, JobResult, run_sweep

ray = pytest.importorskip("ray")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc"),
]

ENV = "rcnmp/BottlePassingUR10-v0"
BUDGET = 400  # 20 generations of 20: about 8 s a run here
SEEDS = (0, 1, 2, 3)
RAY_CLI = str(Path(sys.executable).with_name("ray"))
SECOND = "127.0.0.2"


# ------------------------------------------------------------------------------ processes


def _table() -> dict[int, tuple[int, str, str]]:
    """pid -> (parent pid, start time, command line) of every process."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{name}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if fields[0] != "Z":
            out[int(name)] = (int(fields[1]), fields[19], cmd)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Cluster:
    """A Ray cluster of this test: its processes are those whose command line names its
    temporary folder, and their descendants (Ray's workers retitle themselves ``ray::...``)."""

    def __init__(self) -> None:
        # Short: Ray's socket paths under it must fit in 107 characters.
        self.temp = Path(tempfile.mkdtemp(prefix="rcnmp-rc-", dir="/tmp"))
        self.port = _free_port()
        self.seen: dict[int, str] = {}  # every process of the cluster seen: pid -> start time
        self.address = f"127.0.0.1:{self.port}"

    def _start(self, args: list[str], env: dict[str, str] | None = None) -> None:
        common = ["--num-cpus", "1", "--disable-usage-stats", "--temp-dir", str(self.temp)]
        ports = ["--dashboard-agent-listen-port", str(_free_port())]
        full = {**os.environ, **(env or {})}
        full.pop("RAY_ADDRESS", None)
        r = subprocess.run(
            [RAY_CLI, "start", *args, *ports, *common],
            capture_output=True,
            text=True,
            timeout=120,
            env=full,
        )
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        self.processes()

    def start_head(self) -> None:
        self._start(
            [
                "--head",
                "--node-ip-address",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--include-dashboard",
                "false",
                "--dashboard-port",
                str(_free_port()),
            ]
        )

    def add_node(self, ip: str = SECOND, env: dict[str, str] | None = None) -> None:
        # Its tasks' scratch folders in the cluster's folder (a killed task leaves its own).
        scratch = self.temp / "tmp"
        scratch.mkdir(exist_ok=True)
        self._start(
            ["--address", self.address, "--node-ip-address", ip],
            {"TMPDIR": str(scratch), **(env or {})},
        )

    def processes(self) -> dict[int, tuple[int, str, str]]:
        procs = _table()
        me = os.getpid()
        family = {p for p, (_, _, cmd) in procs.items() if str(self.temp) in cmd and p != me}
        grew = True
        while grew:
            more = {p for p, (ppid, _, _) in procs.items() if ppid in family} - family
            family |= more
            grew = bool(more)
        mine = {p: procs[p] for p in family}
        self.seen.update({p: v[1] for p, v in mine.items()})
        return mine

    def raylet(self, ip: str) -> int | None:
        for pid, (_, _, cmd) in self.processes().items():
            if cmd.split(" ", 1)[0].endswith("/raylet") and f"--node_ip_address={ip} " in cmd:
                return pid
        return None

    def tasks_under(self, raylet: int) -> list[int]:
        """The sweep tasks running under ``raylet`` (workers retitled ``ray::_ray_task``)."""
        procs = self.processes()
        return [p for p, (ppid, _, cmd) in procs.items() if ppid == raylet and "_ray_task" in cmd]

    def left(self) -> list[int]:
        """Processes of this cluster still alive (a reused PID is not one of them)."""
        now = _table()
        return [p for p, start in self.seen.items() if p in now and now[p][1] == start]

    def stop(self) -> None:
        """SIGTERM then SIGKILL every process of this cluster (and only those)."""
        self.processes()
        for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
            for pid in self.left():
                with contextlib.suppress(OSError):
                    os.kill(pid, sig)
            deadline = time.monotonic() + wait
            while self.left() and time.monotonic() < deadline:
                time.sleep(0.2)
                self.processes()
            if not self.left():
                break
        shutil.rmtree(self.temp, ignore_errors=True)


@pytest.fixture
def cluster() -> Iterator[Cluster]:
    if ray.is_initialized():
        ray.shutdown()
    c = Cluster()
    try:
        c.start_head()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.stop()
        assert not c.left(), f"processes of the test's Ray cluster left: {c.left()}"


# ------------------------------------------------------------------------------ sweeps


def _jobs(root: Path) -> list[Job]:
    return [Job(ENV, "cmaes", s, BUDGET, str(root / f"seed{s}")) for s in SEEDS]


TIMES = ("wall_time", "optimizer_time")  # seconds: the only columns that differ between runs


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMES} for r in rows]


def _rows(folder: Path) -> list[dict[str, Any]]:
    rows, torn = read_history(folder / "history.jsonl")
    assert torn is None
    return _strip(rows)


@dataclass
class Kill:
    """What the killer thread saw: the task in flight on the killed node, and its run."""

    raylet: int | None = None
    at: float | None = None  # seconds into the sweep
    tasks: list[int] = field(default_factory=list)
    folders: list[Path] = field(default_factory=list)  # the run folder(s) those tasks wrote
    rows_done: list[int] = field(default_factory=list)  # generations they had written


def _lock_folder(pid: int) -> Path | None:
    """The run folder whose lock the process ``pid`` holds open (not its scratch folder's)."""
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                target = Path(os.readlink(f"/proc/{pid}/fd/{fd}"))
                if target.name == ".lock" and not target.parent.name.startswith("rcnmp-ray-"):
                    return target.parent
    return None


def _written(folder: Path) -> int:
    """Generations a run folder's history holds now (0 before its first)."""
    try:
        return len(read_history(folder / "history.jsonl")[0])
    except OSError:
        return 0


def _killer(c: Cluster, t0: float, kill: Kill, stop: threading.Event) -> None:
    """SIGKILL the second node's raylet once a sweep task on it has written 2 generations of its
    run (its run folder: the one whose lock it holds)."""
    raylet = c.raylet(SECOND)
    assert raylet is not None
    while not stop.is_set():
        busy = {}
        for pid in c.tasks_under(raylet):
            folder = _lock_folder(pid)
            if folder is not None and _written(folder) >= 2:
                busy[pid] = folder
        if busy:
            os.kill(raylet, signal.SIGKILL)
            kill.raylet, kill.at = raylet, time.monotonic() - t0
            kill.tasks, kill.folders = list(busy), list(busy.values())
            deadline = time.monotonic() + 10
            while any(p in _table() for p in busy) and time.monotonic() < deadline:
                time.sleep(0.1)  # the task's worker dies with its raylet
            kill.rows_done = [_written(f) for f in kill.folders]
            return
        time.sleep(0.2)


def _sweep(root: Path, c: Cluster | None) -> tuple[list[JobResult], float, Kill, list[str]]:
    """The sweep (killing the second node mid-sweep when ``c`` is given): results, seconds,
    what was killed, the retry messages."""
    retries: list[str] = []
    kill = Kill()
    stop = threading.Event()
    t0 = time.monotonic()
    killer = None
    if c is not None:
        killer = threading.Thread(target=_killer, args=(c, t0, kill, stop), daemon=True)
        killer.start()
    try:
        results = run_sweep(
            _jobs(root),
            backend="ray",
            ship_every_s=0.0,
            on_retry=lambda job, n, msg: retries.append(msg),
        )
    finally:
        stop.set()
        if killer is not None:
            killer.join(timeout=30)
    return results, time.monotonic() - t0, kill, retries


def _wait_for_nodes(n: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while sum(bool(x["Alive"]) for x in ray.nodes()) != n:
        assert time.monotonic() < deadline, f"the cluster did not reach {n} live nodes"
        time.sleep(0.5)


def test_a_sweep_survives_the_loss_of_a_node(cluster: Cluster, tmp_path: Path) -> None:
    from rcnmp_opt.running.ray_backend import init_ray

    t_local = time.monotonic()
    local = {s: optimize(ENV, "cmaes", budget=BUDGET, seed=s).history for s in SEEDS}
    t_local = time.monotonic() - t_local
    want = {s: _strip(h) for s, h in local.items()}

    cluster.add_node(env={SHIP_ENV: "1"})
    assert init_ray(cluster.address)
    _wait_for_nodes(2)
    report = [
        f"{len(SEEDS)} runs of CMA-ES on {ENV}, budget {BUDGET}, one after the other "
        f"here: {t_local:.1f} s"
    ]

    base, t_base, _, retries = _sweep(tmp_path / "base", None)
    assert all(r.ok and r.node_retries == 0 for r in base), [r.error for r in base]
    assert not retries
    for s in SEEDS:
        assert _rows(tmp_path / "base" / f"seed{s}") == want[s], s
    report.append(f"the sweep on 2 nodes without a kill: {t_base:.1f} s")

    for mode in ("ship", "shared"):
        if mode == "shared":  # the second node again, its tasks writing the run folders
            cluster.add_node()
            _wait_for_nodes(2)
        root = tmp_path / mode
        results, seconds, kill, retries = _sweep(root, cluster)
        assert kill.raylet is not None and kill.tasks, "no run was in flight on the killed node"
        assert all(r.ok for r in results), [r.error for r in results]
        retried = [r for r in results if r.node_retries]
        assert retried and len(retries) == sum(r.node_retries for r in retried)
        for s in SEEDS:
            assert _rows(root / f"seed{s}") == want[s], (mode, s)
        kept = [int(m.rsplit("continuing after ", 1)[1].split()[0]) for m in retries]
        # Continued, not restarted: the run the killer saw had written 2 generations or more,
        # of which the driver holds all (shared folder) or all but the last (shipped files). A
        # second run lost with the node may have had less to keep.
        assert max(kept) >= (2 if mode == "shared" else 1), retries
        if mode == "shared":
            assert kill.folders and all(f.parent == root for f in kill.folders)
        lost = [d - k for d, k in zip(kill.rows_done, kept, strict=False)]
        report.append(
            f"{mode}: killed at {kill.at:.1f} s, {len(retried)} run(s) retried, generations "
            f"written by the lost try {kill.rows_done}, kept {kept} (complete generations done "
            f"again: {lost}, plus the one in flight), sweep {seconds:.1f} s "
            f"(+{seconds - t_base:.1f} s)"
        )
        if mode == "ship":  # its scratch folder, left by the killed task, in the cluster's
            assert kill.folders and all(cluster.temp in f.parents for f in kill.folders)
        assert cluster.raylet(SECOND) is None
    print("\n" + "\n".join(report))
