"""Time one RC-NMP generation (``ask`` + ``tell``, training included) with the bottle defaults.

T = 200, d = 2, 40 candidates per generation (``--population``; the defaults use 20); rewards
come from the planar bottle task, told with each rollout's ``success`` as the runner tells it,
so that the replay buffer holds what a real run holds (and the local search beside the model
starts at the first success, as in a run). Prints
the median and spread of the generation time, the training steps per second and the final
training loss (the model must still fit).

    .venv/bin/python benchmarks/bench_optimizer.py [--generations 12] [--seed 0]
    .venv/bin/python benchmarks/bench_optimizer.py --set decoder_basis=0   # a changed default

``--set KEY=VALUE`` (repeatable; VALUE as JSON, else a string) changes a config field, and then
the default configuration is timed too, alternating generation by generation on the same
machine, so the two medians and their ratio come from one run. ``--reference subnormal`` times
the defaults against themselves with subnormal floats left in, as the code computed before it
kept them out: no flush of tiny Adam moments (``FLUSH_EVERY = None``) and no floor on the
model's Gaussian bumps (``BUMP_FLOOR = 0``); the numbers are the same, only the time differs.

    .venv/bin/python benchmarks/bench_optimizer.py --reference subnormal

Target (docs/benchmarks.md): a median of 0.3 s or less per generation of 40 on 2 CPU cores
(1.0 s before), without losing the fit: compare the final NLL with the defaults'.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import rcnmp_opt  # noqa: F401  (registers the environments)
import rcnmp_opt.rcnmp.model as model_module
import rcnmp_opt.rcnmp.optimizer as rcnmp_module
from rcnmp_opt import RCNMPOptimizer


def _value(text: str) -> object:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _generation(opt: RCNMPOptimizer, env: gym.Env, guards: tuple[int | None, float]) -> float:
    rcnmp_module.FLUSH_EVERY, model_module.BUMP_FLOOR = guards
    start = time.perf_counter()
    cands = opt.ask()
    ask_done = time.perf_counter()
    rewards, info = env.unwrapped.score(np.stack([x.trajectory for x in cands]))
    score_done = time.perf_counter()
    infos = [{"success": bool(s)} for s in info["success"]]  # what the runner tells, per rollout
    opt.tell(cands, rewards.tolist(), infos)
    return (ask_done - start) + (time.perf_counter() - score_done)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--population", type=int, default=40, help="candidates a generation (the target's 40)"
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--reference",
        choices=("defaults", "subnormal"),
        default="defaults",
        help="what --set is compared with; subnormal: the defaults with subnormal floats left in",
    )
    args = parser.parse_args()
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set expects KEY=VALUE, got {item!r}")
        overrides[key] = _value(value)

    env = gym.make("rcnmp/BottlePassing2D-v0")
    size = {"population_size": args.population}
    guards = ref_guards = (rcnmp_module.FLUSH_EVERY, model_module.BUMP_FLOOR)
    if args.reference == "subnormal":
        ref_guards = (None, 0.0)
    opt = RCNMPOptimizer.from_env(env, seed=args.seed, **{**size, **overrides})
    compared = overrides or args.reference != "defaults"
    ref = RCNMPOptimizer.from_env(env, seed=args.seed, **size) if compared else None
    ref_name = "defaults" if args.reference == "defaults" else "with subnormals"
    c = opt.config
    times, ref_times, fits, steps, ref_steps = [], [], [], [], []
    for _ in range(args.generations):
        t = _generation(opt, env, guards)
        if ref is not None:
            t_ref = _generation(ref, env, ref_guards)
        if opt.generation > 1:  # generation 0 trains from scratch with train_steps_first
            times.append(t)
            steps.append(opt.last_train_steps)
            if ref is not None:
                ref_times.append(t_ref)
                ref_steps.append(ref.last_train_steps)
        fits.append(dict(opt.last_loss))
    med = statistics.median(times)
    print(
        f"machine: {platform.machine()}, {torch.get_num_threads()} torch threads available, "
        f"config num_threads={c.num_threads}"
    )
    print(
        f"setting: T={opt.horizon}, d={opt.dim}, population={c.population_size}, "
        f"train_steps={c.get('train_steps')} x batch {c.get('batch_size')} x "
        f"{c.get('n_targets')} targets" + (f", overrides {overrides}" if overrides else "")
    )
    print(
        f"generation ask+tell (training included), {len(times)} generations: "
        f"median {med:.3f} s, min {min(times):.3f} s, max {max(times):.3f} s"
    )
    if ref_times:
        ref_med = statistics.median(ref_times)
        print(
            f"{ref_name}, alternating with it: median {ref_med:.3f} s; "
            f"the timed setting takes {med / ref_med:.2f}x its time"
        )
    mean_steps = statistics.mean(steps)
    print(
        f"training steps per generation: mean {mean_steps:.0f} (configured "
        f"{c.get('train_steps')}), {mean_steps / med:.0f} steps/s (upper bound: ask included)"
    )
    last = fits[-1]
    print(
        f"final training loss: {last['loss']:.3f} (NLL per point {last['nll']:.3f}, "
        f"KL {last['kl']:.3f}); generation-1 loss: {fits[0]['loss']:.3f}"
    )
    if ref is not None:
        r = ref.last_loss
        print(f"final training loss, {ref_name}: {r['loss']:.3f} (NLL per point {r['nll']:.3f})")
        print(f"training steps per generation, {ref_name}: mean {statistics.mean(ref_steps):.0f}")
    print(f"first success told: {'yes' if opt.succeeded else 'no'}")
    verdict = "met" if med <= 0.3 else "MISSED"
    if ref_times:  # name what is judged: the timed setting, and the reference beside it
        ref_verdict = "met" if statistics.median(ref_times) <= 0.3 else "MISSED"
        verdict = f"the timed setting {verdict}, {ref_name} {ref_verdict}"
    print(f"target 0.3 s (1.0 s before): {verdict}")


if __name__ == "__main__":
    main()
