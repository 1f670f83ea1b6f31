"""``rcnmp-opt``: run, compare, plot and render from the command line.

::

    rcnmp-opt run --env rcnmp/BottlePassing2D-v0 --algo rcnmp --budget 400 --seed 0 --out runs/a
    rcnmp-opt compare --algos rcnmp,cmaes --envs rcnmp/BottlePassing2D-v0 --seeds 0-4 \\
        --budget 400 --out runs/cmp
    rcnmp-opt compare --algos rcnmp,cmaes --envs rcnmp/BottlePassingUR10-v0 --seeds 0-49 \\
        --budget 400 --out runs/sweep --backend ray --address auto     # one Ray task per run
    rcnmp-opt plot runs/cmp
    rcnmp-opt render --env rcnmp/BottlePassingUR10-v0 --trajectory runs/a/best.npy --out a.gif

Every subcommand has ``--help``. Exit status: 0 on success, 2 on a usage or input error, 130
when interrupted (a run folder can then be continued with ``--resume``).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rcnmp_opt.core.checkpoint import CheckpointError
from rcnmp_opt.running.evaluation import EvaluationError
from rcnmp_opt.running.runner import Terminated

__all__ = [
    "ProgressBar",
    "build_parser",
    "load_compare_config",
    "main",
    "parse_seeds",
    "print_summary",
]

PROG = "rcnmp-opt"
MAX_SEEDS = 100_000
"""Most seeds one ``compare`` takes (each is a run folder per algorithm and environment)."""


class UsageError(ValueError):
    """A command line or config file the CLI cannot use (reported without a traceback)."""


# ---------------------------------------------------------------------------------- helpers


def parse_seeds(text: str | int | Sequence[int]) -> list[int]:
    """``"0-4"``, ``"0,1,2"``, ``"0-2,7"`` or a list of ints as a list of distinct seeds.

    >>> parse_seeds("0-2,7")
    [0, 1, 2, 7]
    """
    seeds: list[int]
    if isinstance(text, bool) or not isinstance(text, (int, str, Sequence)):
        raise UsageError(f"seeds must be integers, got {text!r}")
    if isinstance(text, int):
        seeds = [text]
    elif not isinstance(text, str):
        seeds = list(text)
        if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
            raise UsageError(f"seeds must be integers, got {seeds!r}")
    else:
        seeds = []
        for part in text.split(","):
            part = part.strip()
            lo, sep, hi = part.partition("-")
            try:
                if sep:
                    a, b = int(lo), int(hi)
                    if b < a:
                        raise ValueError
                    if b - a + 1 + len(seeds) > MAX_SEEDS:
                        raise UsageError(
                            f"seeds {text!r} are {b - a + 1 + len(seeds)} runs per algorithm "
                            f"and environment; at most {MAX_SEEDS} in one sweep"
                        )
                    seeds += list(range(a, b + 1))
                else:
                    seeds.append(int(part))
            except UsageError:
                raise
            except ValueError:
                raise UsageError(
                    f"bad seeds {text!r}: use a range like 0-4 or a list like 0,1,2"
                ) from None
    if not seeds or any(s < 0 for s in seeds):
        raise UsageError(f"seeds must be non-negative integers, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"seeds repeat in {text!r}")
    return seeds


def _json_object(text: str | None, what: str) -> dict[str, Any]:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(
            f"{what} must be a JSON object, e.g. '{{\"n_points\": 2}}': {exc}"
        ) from None
    if not isinstance(value, dict):
        raise UsageError(f"{what} must be a JSON object, got {text!r}")
    return value


def _env_dirname(env_id: str) -> str:
    """A folder name for an environment id: ``rcnmp/X-v0`` is ``X-v0``; any other character
    that is not a letter, a digit, ``.``, ``-`` or ``_`` (``/`` and ``:`` of ``mod:ns/X-v0``,
    which break scp and Windows paths) becomes ``_``. The real id stays in ``config.json``."""
    name = env_id.removeprefix("rcnmp/")
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def check_env_kwargs(env_id: str, kwargs: dict[str, Any], where: str = "--env-kwargs") -> None:
    """Refuse keyword arguments the environment's constructor does not take, naming them and
    the ones it does (a constructor with ``**kwargs`` takes anything)."""
    import inspect

    import gymnasium as gym

    if not kwargs:
        return
    entry = env_spec(env_id).entry_point
    try:
        creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        params = inspect.signature(creator).parameters
    except (ValueError, TypeError, ImportError, AttributeError):
        return  # no signature to check against: the environment checks its own arguments
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    unknown = sorted(set(kwargs) - set(params))
    if unknown:
        known = ", ".join(n for n in params if n not in ("self", "render_mode"))
        raise UsageError(
            f"{where}: {env_id} takes no argument {unknown[0]!r}"
            + (f" (nor {', '.join(map(repr, unknown[1:]))})" if unknown[1:] else "")
            + f"; it takes: {known}"
        )


def env_spec(env_id: str) -> Any:
    """The registration of ``env_id`` (a registered id, or ``module:Env-v0`` whose module is
    imported first, from the current folder too), for every subcommand alike; a bad id is a
    :class:`UsageError` of one line with what to do."""
    import gymnasium as gym

    import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids)

    module, sep, name = str(env_id).rpartition(":")
    if sep:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise UsageError(
                f"environment {env_id!r}: cannot import module {module!r} ({exc}); run from the "
                "folder that holds it, or add its folder to PYTHONPATH"
            ) from None
    try:
        return gym.spec(name)
    except gym.error.Error as exc:
        ours = ", ".join(e for e in gym.registry if e.startswith("rcnmp/"))
        raise UsageError(
            f"unknown environment {env_id!r} ({exc}); this package registers {ours}; an "
            "environment of your own module is named module:Env-v0"
        ) from None


def _fmt(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4f}"


class ProgressBar:
    """A :class:`rcnmp_opt.running.runner.Callback` drawing a tqdm bar of rollouts (to stderr).

    Failed rollouts are reported above the bar. ``disable=True`` shows nothing.
    """

    def __init__(self, desc: str = "", *, disable: bool = False, leave: bool = True) -> None:
        self.desc, self.disable, self.leave = desc, disable, leave
        self._bar: Any = None
        self._done = 0

    def on_start(self, run: Any) -> None:
        from tqdm.auto import tqdm

        self._done = run.evaluations
        self._bar = tqdm(
            total=run.budget,
            initial=run.evaluations,
            desc=self.desc,
            unit="rollout",
            disable=self.disable,
            leave=self.leave,
            dynamic_ncols=True,
        )
        for note in run.notes:
            self._write(note)

    def on_generation(self, event: Any) -> None:
        row = event.row
        self._bar.update(row["evaluations"] - self._done)
        self._done = row["evaluations"]
        self._bar.set_postfix(
            best=_fmt(row["best_reward"]),
            success="yes" if row["first_success"] is not None else "no",
            refresh=False,
        )
        for f in event.failures:
            self._write(
                f"warning: rollout of candidate {f.candidate_id} (generation {f.generation}) "
                f"failed: {f.error}"
            )

    def on_end(self, result: Any) -> None:
        if self._bar is not None:
            self._bar.close()

    def _write(self, text: str) -> None:
        if not self.disable:
            from tqdm.auto import tqdm

            tqdm.write(text, file=sys.stderr)


def print_summary(result: Any, quiet: bool = False) -> None:
    """Print a run's outcome (success, best reward, rollouts used, output folder)."""
    if quiet:
        return
    success = f"yes (first after {result.first_success} rollouts)" if result.success else "no"
    print(f"success:       {success}")
    print(f"best reward:   {_fmt(result.best_reward)}")
    print(
        f"rollouts used: {result.evaluations} of {result.budget} ({result.generations} generations)"
    )
    if result.failures:
        print(f"failed rollouts: {len(result.failures)}")
    if result.out is not None:
        print(f"output folder: {result.out}")


def _check_workers(workers: Any) -> int | None:
    if workers is None:
        return None
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise UsageError(f"workers must be a positive integer, got {workers!r}")
    return workers


def _connect_ray(args: argparse.Namespace) -> bool:
    """Join ``--address`` (or start a local Ray) for ``--backend ray``; True when connected here
    (the caller then shuts Ray down)."""
    if args.backend != "ray":
        if args.address is not None:
            raise UsageError("--address applies to --backend ray")
        if args.verbose:
            raise UsageError("--verbose applies to --backend ray")
        return False
    from rcnmp_opt.running import ray_backend

    try:
        ray_backend.require_ray()
    except ImportError as exc:
        raise UsageError(str(exc)) from None
    return ray_backend.init_ray(args.address, verbose=True if args.verbose else None)


def _shutdown_ray(started: bool) -> None:
    if started:
        import ray

        ray.shutdown()


# ---------------------------------------------------------------------------------- run


def _cmd_run(args: argparse.Namespace) -> int:
    from rcnmp_opt.algorithms import ALGORITHMS, get_algorithm, parse_settings
    from rcnmp_opt.running.runner import optimize

    settings = parse_settings(args.set)  # checked by optimize, before any file is written
    if args.algo.strip().lower() not in ALGORITHMS:
        get_algorithm(args.algo)  # raises UnknownAlgorithmError naming the known ones
    env_spec(args.env)
    if args.seed < 0:
        raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
    workers = _check_workers(args.workers)
    env_kwargs = _json_object(args.env_kwargs, "--env-kwargs")
    check_env_kwargs(args.env, env_kwargs)
    started = _connect_ray(args)
    try:
        bar = ProgressBar(f"{args.algo} {args.env} seed {args.seed}", disable=args.quiet)
        result = optimize(
            args.env,
            args.algo,
            budget=args.budget,
            seed=args.seed,
            out=args.out,
            workers=workers,
            backend=args.backend,
            resume=args.resume,
            env_kwargs=env_kwargs,
            settings=settings,
            reset_seed=args.reset_seed,
            rollout_timeout=args.rollout_timeout,
            callbacks=[bar],
        )
    finally:
        _shutdown_ray(started)
    print_summary(result, args.quiet)
    if result.all_failed:
        first = result.failures[0]
        print(
            f"{PROG} run: error: every rollout failed (the first, candidate {first.candidate_id}: "
            f"{first.error})",
            file=sys.stderr,
        )
        return 1
    if args.plot:
        from rcnmp_opt.running.plotting import plot_dir

        for path in plot_dir(args.out):
            if not args.quiet:
                print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------------- compare

_COMPARE_KEYS = ("algos", "envs", "seeds", "budget", "env_kwargs", "settings", "workers")


def _str_list(value: Any, key: str) -> list[str]:
    if isinstance(value, str):
        items = [v.strip() for v in value.split(",") if v.strip()]
    elif isinstance(value, list) and all(isinstance(v, str) for v in value):
        items = value
    else:
        raise UsageError(f"{key} must be a list of names or a comma-separated string")
    if not items:
        raise UsageError(f"give {key}: --{key} a,b or {key} = [...] in the --config file")
    return items


def load_compare_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a compare TOML file; an unknown key (top level, algorithm or setting) is refused.

    Keys: ``algos``, ``envs``, ``seeds`` (``"0-4"`` or a list), ``budget``, ``workers``,
    ``env_kwargs`` (a table per env id, or one flat table for every env) and
    ``[settings.<algo>]`` tables of algorithm settings.
    """
    import tomllib

    from rcnmp_opt.algorithms import ALGORITHMS, check_settings

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise UsageError(f"config file {p} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"config file {p} is not valid TOML: {exc}") from None
    unknown = [k for k in data if k not in _COMPARE_KEYS]
    if unknown:
        raise UsageError(
            f"unknown key {unknown[0]!r} in {p}; valid keys: {', '.join(_COMPARE_KEYS)}"
        )
    settings = data.get("settings", {})
    if not isinstance(settings, dict) or not all(isinstance(v, dict) for v in settings.values()):
        raise UsageError(f"{p}: settings must be tables [settings.<algo>]")
    for algo, values in settings.items():
        if algo not in ALGORITHMS:
            raise UsageError(
                f"unknown algorithm {algo!r} in [settings.{algo}] of {p}; "
                f"known algorithms: {', '.join(ALGORITHMS)}"
            )
        try:
            check_settings(algo, values)
        except ValueError as exc:
            raise UsageError(f"{p}: [settings.{algo}]: {exc}") from None
    env_kwargs = data.get("env_kwargs", {})
    if not isinstance(env_kwargs, dict):
        raise UsageError(f"{p}: env_kwargs must be a table")
    return data


def _per_env_kwargs(env_kwargs: dict[str, Any], envs: list[str]) -> dict[str, dict[str, Any]]:
    """``env_kwargs`` keyed by env id (tables) or one flat table for every env."""
    if not env_kwargs:
        return {e: {} for e in envs}
    tables = [isinstance(v, dict) for v in env_kwargs.values()]
    if all(tables):
        extra = [k for k in env_kwargs if k not in envs]
        if extra:
            raise UsageError(
                f"env_kwargs names {extra[0]!r}, which is not among the envs ({', '.join(envs)})"
            )
        return {e: dict(env_kwargs.get(e, {})) for e in envs}
    if any(tables):
        raise UsageError("env_kwargs must be one table per env id, or one flat table, not both")
    return {e: dict(env_kwargs) for e in envs}


def _cmd_compare(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from rcnmp_opt.algorithms import ALGORITHMS, as_setting_value, check_settings
    from rcnmp_opt.running import rundir
    from rcnmp_opt.running.plotting import plot_dir
    from rcnmp_opt.running.results import (
        origin_gains,
        summarize,
        write_summary_csv,
        write_summary_md,
    )
    from rcnmp_opt.running.sweep import Job, run_sweep

    cfg = load_compare_config(args.config) if args.config else {}
    algos = _str_list(args.algos if args.algos is not None else cfg.get("algos", ""), "algos")
    envs = _str_list(args.envs if args.envs is not None else cfg.get("envs", ""), "envs")
    for env in envs:
        env_spec(env)
    seeds = parse_seeds(args.seeds if args.seeds is not None else cfg.get("seeds", "0"))
    budget = args.budget if args.budget is not None else cfg.get("budget")
    workers = _check_workers(args.workers if args.workers is not None else cfg.get("workers"))
    if not isinstance(budget, int) or isinstance(budget, bool) or budget < 1:
        raise UsageError(f"give a positive --budget (or budget in the config), got {budget!r}")
    if not isinstance(args.jobs, int) or args.jobs < 1:
        raise UsageError(f"--jobs must be a positive integer, got {args.jobs!r}")
    if args.backend == "ray" and args.jobs != 1:
        raise UsageError("--jobs applies to --backend process (Ray schedules the runs itself)")
    if args.max_node_retries is not None and (args.backend != "ray" or args.max_node_retries < 0):
        raise UsageError("--max-node-retries takes a non-negative integer, with --backend ray")
    for a in algos:
        if a not in ALGORITHMS:
            raise UsageError(f"unknown algorithm {a!r}; known algorithms: {', '.join(ALGORITHMS)}")
    settings = {a: dict(cfg.get("settings", {}).get(a, {})) for a in algos}
    for a, st in settings.items():
        check_settings(a, st)
    env_kwargs = _per_env_kwargs(dict(cfg.get("env_kwargs", {})), envs)
    for env, kwargs in env_kwargs.items():
        check_env_kwargs(env, kwargs, f"env_kwargs in {args.config}")

    out = Path(args.out)
    jobs = [
        Job(
            env,
            algo,
            seed,
            budget,
            str(out / _env_dirname(env) / algo / f"seed{seed}"),
            env_kwargs=env_kwargs[env],
            settings={k: as_setting_value(v) for k, v in settings[algo].items()},
            workers=workers,
        )
        for env in envs
        for algo in algos
        for seed in seeds
    ]
    if not args.resume:
        taken = [j.out for j in jobs if rundir.holds_run(Path(j.out))]
        if taken:
            raise UsageError(
                f"{len(taken)} run folder(s) already exist (first: {taken[0]}); "
                "pass --resume to continue them or choose another --out"
            )
    started = _connect_ray(args)
    outer = tqdm(total=len(jobs), desc="runs", unit="run", disable=args.quiet, position=0)

    def bars(job: Job) -> list[Any]:
        desc = f"{job.algo} {_env_dirname(job.env)} seed {job.seed}"
        return [ProgressBar(desc, disable=args.quiet, leave=False)]

    try:
        results = run_sweep(
            jobs,
            parallel=args.jobs,
            backend=args.backend,
            existing="resume",
            check_code=False,
            on_done=lambda *_: outer.update(1),
            callbacks=bars,
            max_node_retries=3 if args.max_node_retries is None else args.max_node_retries,
            on_retry=None if args.quiet else (lambda _job, _n, msg: outer.write(msg)),
        )
    finally:
        outer.close()
        _shutdown_ray(started)
    finished = [r for r in results if r.ok]
    loaded = [rundir.load_run(r.job.out) for r in finished]
    rows = summarize(loaded)
    write_summary_csv(rows, out / "summary.csv")
    write_summary_md(rows, out / "summary.md", origin_gains(loaded))
    failed_runs = [r for r in results if not r.ok]
    if failed_runs:
        with open(out / "summary.md", "a") as f:
            f.write(f"\nRuns that failed ({len(failed_runs)} of {len(results)}):\n\n")
            f.writelines(f"- {r.job.name}: {r.error}\n" for r in failed_runs)
    retried = [r for r in results if r.ok and r.node_retries]
    if retried:
        with open(out / "summary.md", "a") as f:
            f.write(f"\nRuns started again after losing their Ray node ({len(retried)}):\n\n")
            f.writelines(f"- {r.job.name}: {r.node_retries} time(s)\n" for r in retried)
    figures = plot_dir(out) if finished else []
    failed_rollouts = sum(r.failed_rollouts for r in finished)
    if not args.quiet:
        print((out / "summary.md").read_text(), end="")
        if failed_rollouts:
            print(f"failed rollouts: {failed_rollouts} (see failed_ids in the histories)")
        for path in [out / "summary.csv", out / "summary.md", *figures]:
            print(f"wrote {path}")
    for r in failed_runs:
        print(f"{PROG} compare: error: run {r.job.name} failed: {r.error}", file=sys.stderr)
    return 1 if failed_runs else 0


# ---------------------------------------------------------------------------------- plot


def _cmd_plot(args: argparse.Namespace) -> int:
    from rcnmp_opt.running.plotting import plot_dir

    if not Path(args.dir).is_dir():
        raise UsageError(f"{args.dir} is not a folder")
    for path in plot_dir(args.dir):
        if not args.quiet:
            print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------------- render


def _ensure_offscreen_gl() -> None:
    """MuJoCo reads MUJOCO_GL when it first renders: without a display, pick OSMesa."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ.get("MUJOCO_GL") in ("osmesa", "egl"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def _has_ffmpeg_backend() -> bool:
    import importlib.util

    return any(importlib.util.find_spec(m) is not None for m in ("imageio_ffmpeg", "av"))


def _cmd_render(args: argparse.Namespace) -> int:
    import numpy as np

    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise UsageError(f"--out must end in .gif or .mp4, got {out.name!r}")
    if ext == ".mp4" and not _has_ffmpeg_backend():
        raise UsageError(
            "writing .mp4 needs an ffmpeg backend for imageio (pip install imageio-ffmpeg, or "
            "av); none is installed. Write a .gif instead (always available)."
        )
    if args.frames is not None and args.frames < 1:
        raise UsageError(f"--frames must be positive, got {args.frames}")
    if args.fps is not None and not args.fps > 0:
        raise UsageError(f"--fps must be positive, got {args.fps}")
    traj_path = Path(args.trajectory)
    env_id, env_kwargs, seed = args.env, {}, args.seed
    if traj_path.is_dir():  # a run folder: its best trajectory, env and seed
        from rcnmp_opt.running import rundir

        cfg_path = traj_path / rundir.CONFIG_FILE
        if cfg_path.is_file():
            cfg = json.loads(cfg_path.read_text())
            env_id = env_id or cfg["env"]["id"]
            env_kwargs = dict(cfg["env"].get("kwargs") or {})
            seed = cfg.get("seed") if seed is None else seed
        traj_path = traj_path / rundir.BEST_FILE
    if env_id is None:
        raise UsageError("give --env (or a run folder as --trajectory)")
    env_kwargs.update(_json_object(args.env_kwargs, "--env-kwargs"))
    check_env_kwargs(env_id, env_kwargs)
    try:
        trajectory = np.load(traj_path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read a trajectory from {traj_path}: {exc}") from None

    _ensure_offscreen_gl()
    import gymnasium as gym
    import imageio.v3 as iio

    import rcnmp_opt  # noqa: F401  (registers the ids)

    spec = env_spec(env_id)
    entry = spec.entry_point
    creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    env_class_modes = list(getattr(creator, "metadata", {}).get("render_modes", []))
    if "rgb_array_list" in env_class_modes:
        mode = "rgb_array_list"
    elif "rgb_array" in env_class_modes:
        mode = "rgb_array"
    else:
        raise UsageError(f"{env_id} cannot render offscreen (render modes: {env_class_modes})")
    env = gym.make(env_id, render_mode=mode, **env_kwargs)
    try:
        env.reset(seed=seed)
        _, reward, _, _, info = env.step(trajectory)
        rendered = env.render()
        fps = float(args.fps or env.metadata.get("render_fps", 10))
    finally:
        env.close()
    frames: list[Any] = list(rendered) if isinstance(rendered, list) else [rendered]
    if args.frames is not None and args.frames < len(frames):
        idx = np.unique(np.linspace(0, len(frames) - 1, args.frames).round().astype(int))
        frames = [frames[i] for i in idx]
    out.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames)
    if ext == ".gif":
        iio.imwrite(out, stack, duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(out, stack, fps=fps)
    if not args.quiet:
        print(
            f"wrote {out}: {len(frames)} frame(s) at {fps:g} fps "
            f"(reward {reward:.4f}, success {'yes' if info.get('success') else 'no'})"
        )
    return 0


# ---------------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    """The ``rcnmp-opt`` argument parser (one subparser per command)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Reward-conditioned trajectory optimization (RC-NMP) and baselines.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")

    def backend_options(p: argparse.ArgumentParser, process: str, ray: str) -> None:
        p.add_argument(
            "--backend",
            choices=("process", "ray"),
            default="process",
            help=f"process (default): {process}; ray: {ray} (needs the ray extra: "
            "pip install 'rcnmp-opt[ray]')",
        )
        p.add_argument(
            "--address",
            help="with --backend ray: the cluster to join (auto, HOST:6379 or ray://HOST:10001; "
            "default: start a local Ray of this command's own, whatever else runs here)",
        )
        p.add_argument(
            "--verbose",
            action="store_true",
            help="with --backend ray: let Ray's own log lines through (default quiet; also "
            "RCNMP_RAY_VERBOSE=1)",
        )

    from rcnmp_opt.algorithms import ALGORITHMS

    algos = ", ".join(ALGORITHMS)
    p = sub.add_parser(
        "run",
        help="optimize one algorithm on one environment",
        description="Optimize one algorithm on one environment for a rollout budget; writes "
        "config.json, history.jsonl, best.npy, population.npz and checkpoint.pt into --out.",
    )
    p.add_argument("--env", required=True, help="environment id, e.g. rcnmp/BottlePassing2D-v0")
    p.add_argument("--algo", required=True, help=f"algorithm: {algos}")
    p.add_argument("--budget", type=int, required=True, help="rollouts to spend")
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--env-kwargs", help="JSON object of environment keyword arguments")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        default=[],
        help="algorithm setting (value parsed as JSON, else a string; lists become tuples); "
        "repeatable",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="rollout worker processes (default 1: this process); with --backend ray, Ray "
        "actors (default: one per free CPU of the cluster)",
    )
    backend_options(p, "a process pool of --workers", "Ray actors holding an environment each")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--reset-seed",
        choices=("run", "candidate"),
        default="run",
        help="reset every rollout with the run seed (default) or a seed per candidate",
    )
    p.add_argument(
        "--rollout-timeout",
        type=float,
        metavar="SECONDS",
        help="fail a rollout that runs longer (its worker is replaced; with --workers 1 the "
        "rollouts then run in one worker process)",
    )
    p.add_argument("--plot", action="store_true", help="also write the figures into --out")
    common(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "compare",
        help="run algorithms x environments x seeds and summarize",
        description="Run every algorithm x environment x seed into OUT/<env>/<algo>/seed<k>/, "
        "then write OUT/summary.csv, OUT/summary.md and the figures. Command-line values win "
        "over the --config file.",
    )
    p.add_argument("--algos", help=f"comma-separated algorithms ({algos})")
    p.add_argument("--envs", help="comma-separated environment ids")
    p.add_argument("--seeds", help="seeds: a range 0-4 or a list 0,1,2 (default 0)")
    p.add_argument("--budget", type=int, help="rollouts per run")
    p.add_argument("--out", required=True, help="comparison folder")
    p.add_argument(
        "--config",
        help="TOML file with algos, envs, seeds, budget, workers, env_kwargs and "
        "[settings.<algo>] tables",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="rollout worker processes per run (default 1: the run's own process)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs at a time in worker processes (default 1: one after the other, here)",
    )
    backend_options(
        p,
        "--jobs runs at a time on this machine",
        "every run a Ray task reserving --workers CPUs; the run folders are gathered here",
    )
    p.add_argument(
        "--max-node-retries",
        type=int,
        metavar="N",
        help="with --backend ray: times a run lost with its node is started again on another "
        "node, from its last checkpoint (default 3)",
    )
    p.add_argument("--resume", action="store_true", help="continue (or skip) existing runs")
    common(p)
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser(
        "plot",
        help="figures of a run or comparison folder",
        description="Write learning_curve.png and population.png into DIR (a run folder or a "
        "comparison folder).",
    )
    p.add_argument("dir", metavar="DIR", help="run or comparison folder")
    common(p)
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser(
        "render",
        help="offscreen video of a trajectory",
        description="Execute a trajectory once and write the frames as a GIF (always) or an MP4 "
        "(needs imageio-ffmpeg or av). Sets MUJOCO_GL=osmesa when there is no display and it "
        "is unset.",
    )
    p.add_argument("--env", help="environment id (default: the run folder's)")
    p.add_argument(
        "--trajectory", required=True, help="a .npy of shape (T, d), or a run folder (best.npy)"
    )
    p.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    p.add_argument("--frames", type=int, help="keep this many evenly spaced frames")
    p.add_argument("--fps", type=float, help="frames per second (default: the environment's)")
    p.add_argument("--seed", type=int, help="reset seed (default: the run's, else none)")
    p.add_argument("--env-kwargs", help="JSON object of environment keyword arguments")
    common(p)
    p.set_defaults(func=_cmd_render)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcnmp-opt``; returns the exit status."""
    command = "run"
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        command = args.command
        if "" not in sys.path and os.getcwd() not in sys.path:
            # as `python -m` does: a `module:Env-v0` id imports a module of the current folder
            sys.path.insert(0, os.getcwd())
        from rcnmp_opt.running.runner import handle_sigterm

        with handle_sigterm():
            return int(args.func(args))
    except Terminated as exc:
        print(f"{PROG}: terminated (continue a run folder with --resume)", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted (continue a run folder with --resume)", file=sys.stderr)
        return 130
    except (UsageError, ValueError, FileExistsError, CheckpointError, EvaluationError) as exc:
        print(f"{PROG} {command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a folder we may not write: the run folder is whole
        what = "the disk is full" if exc.errno == errno.ENOSPC else "cannot write or read a file"
        print(f"{PROG} {command}: error: {what}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
