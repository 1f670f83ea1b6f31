"""Fault campaign: random kills of ``rcnmp-opt run`` and injected rollout and folder faults.

Kills. For each case (RC-NMP with a tiny config, CMA-ES; in process and with ``--workers 2``)
a CLI run is killed again and again at random moments (SIGKILL or SIGTERM to the process,
SIGINT to its process group as Ctrl-C sends it; before the first checkpoint, mid-generation,
mid-write), resumed with ``--resume`` after each kill, and finally resumed to the end. Its
history (``wall_time`` aside) and ``best.npy`` must equal those of an uninterrupted run; after
each kill no process of the killed run's session may stay alive (workers, forkserver, resource
tracker), and a process sent SIGINT or SIGTERM must exit within 20 s.

Faults (a bottle task whose rollouts misbehave for about one trajectory in 20, chosen by a hash
of the trajectory so that every backend and every resume sees the same ones):

- a rollout that hangs, with a rollout timeout: the run ends, those rollouts failed;
- a rollout returning 1e200, one calling ``sys.exit(3)``: failed rollouts, the same history in
  process and with workers;
- two writers on one folder (a fresh run and a ``--resume`` while a run is live): both refused
  at once naming the live run's PID, the live run undisturbed;
- ``--resume`` over a folder whose checkpoint is missing or a dangling symbolic link: refused,
  the folder untouched.

Prints what it did and what was lost; exits 1 unless runs lost or mixed, orphans and hangs are
all 0 and every fault was handled.

    PYTHONPATH=benchmarks .venv/bin/python benchmarks/fault_campaign.py --quick   # < 3 minutes
    PYTHONPATH=benchmarks .venv/bin/python benchmarks/fault_campaign.py --kills 12 --seed 1
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv

HERE = Path(__file__).resolve().parent
FAULT_ENV = "fault_campaign:rcnmp_fault/Fault-v0"  # the module imports itself in workers
ENV = "rcnmp/BottlePassing2D-v0"
CASES: dict[str, tuple[str, dict[str, Any], int]] = {
    # name: (algorithm, settings, budget)
    "rcnmp": (
        "rcnmp",
        dict(
            population_size=20,
            encoder_layers=[16],
            decoder_layers=[16],
            train_steps=40,
            train_steps_first=40,
        ),
        160,
    ),
    "cmaes": ("cmaes", dict(population_size=20, n_basis=5), 600),
}
SEED = 7


# ---------------------------------------------------------------------------------- the env


class FaultEnv(BottlePassing2DEnv):
    """The 2-D bottle task whose rollouts of some trajectories misbehave.

    Args:
        fault: ``"hang"`` (sleeps for an hour), ``"bomb"`` (reward 1e200), ``"exit"``
            (``sys.exit(3)``), ``"slow"`` (every rollout takes 10 ms more, no fault) or
            ``"none"``.
        rate: the share of trajectories that misbehave, chosen by a hash of their bytes.
    """

    def __init__(self, fault: str = "none", rate: float = 0.05, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if fault not in ("none", "hang", "bomb", "exit", "slow"):
            raise ValueError(f"unknown fault {fault!r}")
        self.fault, self.rate = fault, float(rate)

    def _faulty(self, reference: np.ndarray) -> bool:
        digest = hashlib.sha256(np.ascontiguousarray(reference).tobytes()).digest()
        chosen = int.from_bytes(digest[:4], "little") < self.rate * 2**32
        return self.fault not in ("none", "slow") and chosen

    def score(self, references: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        refs = np.asarray(references, dtype=np.float64)
        faulty = [self._faulty(r) for r in refs.reshape(-1, *refs.shape[-2:])]
        if self.fault == "slow":
            time.sleep(0.01 * len(faulty))
        if any(faulty) and self.fault == "hang":
            time.sleep(3600)
        if any(faulty) and self.fault == "exit":
            sys.exit(3)
        rewards, infos = super().score(references)
        rewards = np.array(rewards, dtype=np.float64)
        if self.fault == "bomb":
            rewards[faulty] = 1e200
        return rewards, infos


if "rcnmp_fault/Fault-v0" not in gym.registry:
    gym.register("rcnmp_fault/Fault-v0", entry_point=f"{__name__}:FaultEnv")


# ---------------------------------------------------------------------------------- helpers


def _cli_env() -> dict[str, str]:
    path = os.pathsep.join([str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])
    return {**os.environ, "PYTHONPATH": path}


def _argv(
    case: str, out: Path, *, workers: int = 1, env: str = ENV, kwargs: dict | None = None
) -> list[str]:
    algo, settings, budget = CASES[case]
    sets = [x for k, v in settings.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    argv = [sys.executable, "-m", "rcnmp_opt.cli", "run", "--env", env, "--algo", algo]
    argv += ["--budget", str(budget), "--seed", str(SEED), "--out", str(out), "-q", *sets]
    if workers > 1:
        argv += ["--workers", str(workers)]
    if kwargs:
        argv += ["--env-kwargs", json.dumps(kwargs)]
    return argv


def _rows(folder: Path) -> list[dict[str, Any]] | None:
    from rcnmp_opt.running.rundir import read_history

    try:
        rows, _ = read_history(folder / "history.jsonl")
    except (OSError, ValueError):
        return None
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _same_run(a: Path, b: Path) -> bool:
    try:
        best = np.array_equal(np.load(a / "best.npy"), np.load(b / "best.npy"))
    except OSError:
        return False
    return best and _rows(a) is not None and _rows(a) == _rows(b)


def _session(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid`` (``ps -s``, read from /proc)."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(p.name))
    return out


def _orphans(sid: int, timeout: float = 10.0) -> int:
    """Processes of the session left ``timeout`` s after its leader ended (then killed)."""
    deadline = time.monotonic() + timeout
    while _session(sid) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = _session(sid)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return len(left)


def _start(argv: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        argv,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=_cli_env(),
        start_new_session=True,  # its own session: what it leaves is found, and only that
        preexec_fn=_sigint_default,
    )


def _sigint_default() -> None:
    """In the child: SIGINT's default action even when the campaign runs as a background job
    (which a shell starts with SIGINT ignored, and the runs would inherit it)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Tally:
    """What the campaign did and what was lost."""

    def __init__(self) -> None:
        self.kills: Counter[str] = Counter()
        self.exits: Counter[str] = Counter()
        self.survived = 0
        self.finished_first = 0
        self.faults: Counter[str] = Counter()
        self.handled: Counter[str] = Counter()
        self.lost: list[str] = []
        self.mixed: list[str] = []
        self.orphans = 0
        self.hangs = 0
        self.notes: list[str] = []

    def fault(self, name: str, ok: bool, detail: str = "") -> None:
        self.faults[name] += 1
        if ok:
            self.handled[name] += 1
        else:
            self.notes.append(f"fault {name} not handled: {detail}")


# ---------------------------------------------------------------------------------- kills


def _kill_round(
    argv: list[str], out: Path, rng: np.random.Generator, tally: Tally, max_delay: float
) -> bool:
    """Start ``argv``, kill it at a random moment with a random signal; False if it finished
    before the kill."""
    proc = _start(argv)
    sig = [signal.SIGKILL, signal.SIGTERM, signal.SIGINT][int(rng.integers(3))]
    history = out / "history.jsonl"
    before = history.read_bytes().count(b"\n") if history.exists() else 0
    mode = int(rng.integers(3))  # 0: a moment after the start; 1, 2: after 1 or 2 new rows
    delay = float(rng.uniform(0.0, max_delay if mode == 0 else max_delay / 8))
    t0, armed = time.monotonic(), None
    while True:
        if proc.poll() is not None:
            tally.finished_first += 1
            _, err = proc.communicate()
            if proc.returncode != 0:
                tally.lost.append(f"{out.name}: exited {proc.returncode}: {err.decode()[-300:]}")
            tally.orphans += _orphans(proc.pid)
            return False
        now = time.monotonic()
        if armed is None:
            rows = history.read_bytes().count(b"\n") if history.exists() else 0
            if mode == 0 or rows >= before + mode:
                armed = t0 if mode == 0 else now
        if armed is not None and now - armed >= delay:
            break
        time.sleep(0.005)
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)  # as Ctrl-C does
    else:
        os.kill(proc.pid, sig)
    tally.kills[sig.name] += 1
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        tally.hangs += 1
        tally.notes.append(f"{out.name}: did not exit within 20 s of {sig.name}")
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
    stderr = err.decode()
    if sig == signal.SIGINT and proc.returncode not in (130, 0):
        tally.notes.append(f"{out.name}: SIGINT gave exit {proc.returncode}: {stderr[-200:]}")
    if len(stderr.strip().splitlines()) > 3:
        tally.notes.append(f"{out.name}: {sig.name} printed {len(stderr.splitlines())} lines")
    tally.exits[f"{sig.name} -> {proc.returncode}"] += 1
    tally.orphans += _orphans(proc.pid)
    return True


def _kill_case(
    case: str, workers: int, kills: int, root: Path, full: Path, rng: np.random.Generator,
    tally: Tally,
) -> None:  # fmt: skip
    out = root / f"kill-{case}-w{workers}"
    argv = _argv(case, out, workers=workers)
    max_delay = 4.0 if case == "rcnmp" else 2.5
    for k in range(kills):
        if not _kill_round(argv + (["--resume"] if k else []), out, rng, tally, max_delay):
            break
        tally.survived += 1
    done = subprocess.run([*argv, "--resume"], capture_output=True, env=_cli_env())
    if done.returncode != 0:
        tally.lost.append(f"{out.name}: final resume exited {done.returncode}: "
                          f"{done.stderr.decode()[-300:]}")  # fmt: skip
    elif not _same_run(out, full):
        tally.mixed.append(out.name)
    elif list(out.glob(".*.tmp")):
        tally.notes.append(f"{out.name}: temporary files left: {list(out.glob('.*.tmp'))}")


# ---------------------------------------------------------------------------------- faults

_TIMEOUT_DRIVER = """
import sys, json
from rcnmp_opt.running.runner import optimize
if __name__ == "__main__":
    res = optimize("{env}", "cmaes", budget=60, seed={seed}, workers={workers},
                   env_kwargs={{"fault": "hang", "rate": 0.05}}, settings={{"population_size": 20}},
                   rollout_timeout=2.0, out={out!r})
    print(json.dumps([f.error for f in res.failures]))
"""


def _hang_with_timeout(root: Path, workers: int, tally: Tally) -> None:
    out = root / f"hang-w{workers}"
    help_text = subprocess.run(
        [sys.executable, "-m", "rcnmp_opt.cli", "run", "--help"], capture_output=True, text=True
    ).stdout
    if "--rollout-timeout" in help_text:
        argv = _argv("cmaes", out, workers=workers, env=FAULT_ENV, kwargs={"fault": "hang"})
        argv[argv.index("--budget") + 1] = "60"
        argv += ["--rollout-timeout", "2"]
    else:  # the command line has no flag for it yet: the library directly
        code = _TIMEOUT_DRIVER.format(env=FAULT_ENV, seed=SEED, workers=workers, out=str(out))
        argv = [sys.executable, "-c", code]
    t0 = time.monotonic()
    proc = _start(argv)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        tally.fault("hanging rollout + timeout", False, f"workers={workers}: hung")
        return
    tally.orphans += _orphans(proc.pid)
    rows = _rows(out) or []
    failed = sum(r["failed"] for r in rows)
    ok = proc.returncode == 0 and rows and rows[-1]["evaluations"] == 60 and failed > 0
    tally.fault(
        "hanging rollout + timeout",
        bool(ok),
        f"workers={workers}: exit {proc.returncode}, {failed} failed, {err.decode()[-300:]}",
    )
    tally.notes.append(
        f"hang+timeout, workers={workers}: {failed} rollouts timed out, run took "
        f"{time.monotonic() - t0:.1f} s"
    )


def _rollout_faults(root: Path, fault: str, tally: Tally) -> None:
    runs = {}
    for workers in (1, 2):
        out = root / f"{fault}-w{workers}"
        argv = _argv("cmaes", out, workers=workers, env=FAULT_ENV, kwargs={"fault": fault})
        argv[argv.index("--budget") + 1] = "100"
        proc = _start(argv)
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            err = b"timed out"
        tally.orphans += _orphans(proc.pid)
        runs[workers] = (proc.returncode, _rows(out) or [], err.decode()[-300:])
    (rc1, rows1, err1), (rc2, rows2, err2) = runs[1], runs[2]
    failed = sum(r["failed"] for r in rows1)
    ok = rc1 == rc2 == 0 and rows1 == rows2 and failed > 0 and rows1[-1]["evaluations"] == 100
    name = {"bomb": "reward 1e200", "exit": "sys.exit in step"}[fault]
    for _ in (1, 2):
        tally.fault(name, ok, f"exits {rc1}/{rc2}, {failed} failed, same history: "
                              f"{rows1 == rows2}; {err1 or err2}")  # fmt: skip


def _two_writers(root: Path, full: Path, tally: Tally) -> None:
    """A live CMA-ES run (slowed down: the same rewards as the reference), and a fresh run and
    a resume of its folder started while it runs."""
    out = root / "two-writers"
    argv = _argv("cmaes", out, env=FAULT_ENV, kwargs={"fault": "slow"})
    live = _start(argv)
    history = out / "history.jsonl"
    deadline = time.monotonic() + 60
    while not (history.exists() and history.read_bytes().count(b"\n") >= 1):
        if live.poll() is not None or time.monotonic() > deadline:
            tally.fault("two writers", False, "the first run ended before the second started")
            return
        time.sleep(0.01)
    results = []
    for extra in ([], ["--resume"]):
        t0 = time.monotonic()
        second = subprocess.run([*argv, *extra], capture_output=True, env=_cli_env())
        msg = second.stderr.decode()
        refused = second.returncode != 0 and f"PID {live.pid}" in msg and live.poll() is None
        results.append((refused, time.monotonic() - t0, msg.strip()[-200:]))
    _, err = live.communicate()
    tally.orphans += _orphans(live.pid)
    undisturbed = live.returncode == 0 and _same_run(out, full)
    for refused, seconds, msg in results:
        detail = f"{seconds:.1f} s, live run exit {live.returncode}: {msg} {err.decode()[-200:]}"
        tally.fault("two writers", refused and undisturbed, detail)
    tally.notes.append(f"two writers: the second was refused with: {results[0][2]}")


def _resume_without_checkpoint(root: Path, full: Path, tally: Tally) -> None:
    for how in ("missing", "dangling symlink"):
        out = root / f"nocheckpoint-{how.replace(' ', '-')}"
        shutil.copytree(full, out)
        (out / "checkpoint.pt").unlink()
        if how == "dangling symlink":
            (out / "checkpoint.pt").symlink_to(root / "nowhere.pt")
        before = {n: (out / n).read_bytes() for n in ("config.json", "history.jsonl", "best.npy")}
        argv = _argv("cmaes", out, workers=1)
        argv[argv.index("--algo") + 1] = "reps"  # another run, as in the issue
        proc = subprocess.run([*argv, "--resume"], capture_output=True, env=_cli_env())
        after = {n: (out / n).read_bytes() for n in before}
        msg = proc.stderr.decode().strip()
        ok = proc.returncode != 0 and before == after and "checkpoint" in msg
        tally.fault("resume without checkpoint", ok, f"exit {proc.returncode}: {msg[-200:]}")
        tally.notes.append(f"resume without checkpoint ({how}): {msg.splitlines()[-1][:160]}")


# ---------------------------------------------------------------------------------- main


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small campaign (< 3 minutes)")
    parser.add_argument("--kills", type=int, default=6, help="kills per case (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill schedule")
    parser.add_argument("--keep", action="store_true", help="keep the run folders")
    args = parser.parse_args()
    kills = 3 if args.quick else args.kills
    rng = np.random.default_rng(args.seed)
    from rcnmp_opt.running.runner import optimize

    root = Path(tempfile.mkdtemp(prefix="fault_campaign_"))
    tally = Tally()
    t0 = time.monotonic()
    try:
        fulls = {}
        for case, (algo, settings, budget) in CASES.items():
            fulls[case] = root / f"full-{case}"
            optimize(ENV, algo, budget=budget, seed=SEED, out=fulls[case], settings=settings)
        for case in CASES:
            for workers in (1, 2):
                _kill_case(case, workers, kills, root, fulls[case], rng, tally)
        for workers in (1, 2):
            _hang_with_timeout(root, workers, tally)
        for fault in ("bomb", "exit"):
            _rollout_faults(root, fault, tally)
        _two_writers(root, fulls["cmaes"], tally)
        _resume_without_checkpoint(root, fulls["cmaes"], tally)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    kill_list = ", ".join(f"{k} {v}" for k, v in sorted(tally.kills.items()))
    print(f"fault campaign ({'quick' if args.quick else f'{kills} kills per case'}, "
          f"seed {args.seed}, {time.monotonic() - t0:.0f} s)")  # fmt: skip
    print(f"  kills: {sum(tally.kills.values())} ({kill_list}); survived {tally.survived}; "
          f"runs that finished before their kill: {tally.finished_first}")  # fmt: skip
    exits = ", ".join(f"{k}: {v}" for k, v in sorted(tally.exits.items()))
    print(f"  exit statuses after a kill (signal -> status): {exits}")
    for name, n in sorted(tally.faults.items()):
        print(f"  fault {name}: injected {n}, handled {tally.handled[name]}")
    print(f"  faults injected: {sum(tally.faults.values())}, handled "
          f"{sum(tally.handled.values())}")  # fmt: skip
    print(f"  runs lost: {len(tally.lost)}, mixed: {len(tally.mixed)}")
    print(f"  orphan processes left: {tally.orphans}")
    print(f"  hangs after SIGINT/SIGTERM: {tally.hangs}")
    for line in tally.lost + tally.mixed + tally.notes:
        print(f"  - {line}")
    ok = (
        not tally.lost
        and not tally.mixed
        and tally.orphans == 0
        and tally.hangs == 0
        and tally.faults == tally.handled
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
