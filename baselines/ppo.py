"""PPO (Schulman et al. 2017) from Stable-Baselines3 on the RBF parameter space, as ask/tell.

Not in the RC-NMP paper: what a practitioner would pick instead (``docs/architecture.md``). The
action is the ``BasisAction`` parameter vector (:class:`rcnmp_opt.envs.BasisAction`): ``d *
n_basis`` weights in ``[-1, 1]`` of the shared :class:`rcnmp_opt.core.basis.RBFBasis`, scaled by
``action_scale``
(trajectory units per unit of action) and added to the first initial trajectory. One rollout is a
one-step episode whose observation is the task context, a constant: ``env.reset(seed)``'s
observation when built with :meth:`PPO.from_env`, else ``config.observation`` (default: one zero,
a constant box of shape (1,)).

The loop uses SB3's own policy, rollout buffer and training step, never ``learn()``:

- ``ask``: ``policy(obs)`` (``ActorCriticPolicy.forward``, eval mode) samples the actions and
  gives their values and log-probabilities; the executed weights are clipped to ``[-1, 1]``, as
  SB3's ``collect_rollouts`` clips for a Box action space, and the unclipped action is kept.
- ``tell``: each told, non-failed candidate becomes one transition ``(obs, action, reward,
  episode_start=True, value, log_prob)``. Once ``n_steps`` are collected they fill the
  ``RolloutBuffer``; ``compute_returns_and_advantage(dones=True)`` makes the returns the rewards
  and the advantages ``reward - value``; ``PPO.train()`` then runs ``n_epochs`` of clipped
  surrogate updates (SB3 normalizes the advantages per mini-batch). Failed rollouts are dropped.
- Rewards are standardized per rollout (``normalize_reward``) so that the value loss, which
  shares ``max_grad_norm`` with the policy loss, stays of order one whatever the reward's scale.

Random state: SB3 draws from the global generators (torch for the policy's initialisation and
action sampling, numpy for the buffer's mini-batch permutation). Every SB3 call therefore runs
inside a bracket that saves the global torch (CPU) and numpy states, seeds them from ``self.rng``
and restores them afterwards, so runs are reproducible from our seed and the caller's global
state never changes. SB3's own ``seed`` is left None, so Python's ``random`` is never touched.

SB3 internals relied on (checked against stable-baselines3 2.9):

- ``PPO.train()`` reads ``self.rollout_buffer``, ``self.logger`` (set here to a
  :class:`~stable_baselines3.common.logger.Logger` without outputs: ``learn()`` normally makes
  one) and ``self._current_progress_remaining`` (left at 1.0: constant learning and clip rates);
  it increments ``self._n_updates``, which is saved and restored with the state.
- ``policy.set_training_mode`` (eval for sampling, as ``collect_rollouts`` does) and
  ``policy.optimizer`` (its state is saved).
- ``RolloutBuffer.reset`` / ``add`` / ``compute_returns_and_advantage``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO as SB3PPO
from stable_baselines3.common.logger import Logger

from rcnmp_opt.baselines._cnmp_net import (
    load_optimizer_state,
    module_state,
    optimizer_state,
)
from rcnmp_opt.core.basis import RBFBasis
from rcnmp_opt.core.config import BaseConfig, config
from rcnmp_opt.core.optimizer import BaseOptimizer, Evaluation, Proposal
from rcnmp_opt.core.torch_safety import avoid_llvm_clash

__all__ = ["PPO", "PPOConfig"]


def _positive_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and bool(value >= 1)


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and bool(math.isfinite(value))


@config
class PPOConfig(BaseConfig):
    """Settings of :class:`PPO` (names and meanings follow Stable-Baselines3's PPO)."""

    n_basis: int = 10
    """RBF basis functions per task-space dimension (the shared basis)."""
    action_scale: float = 0.2
    """Trajectory units per unit of action: weights lie in [-action_scale, action_scale]."""
    n_steps: int = 40
    """Rollouts (one-step episodes) per PPO update."""
    batch_size: int = 20
    """Mini-batch size of the PPO update; must divide ``n_steps``."""
    n_epochs: int = 10
    """Passes over each rollout buffer per update."""
    learning_rate: float = 3e-4
    """Adam learning rate of the policy and value networks."""
    net_arch: tuple[int, ...] = (32, 32)
    """Hidden sizes of the policy and of the value network (empty: linear)."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    log_std_init: float = -1.0
    """Initial log standard deviation of the Gaussian policy, in action units."""
    clip_range: float = 0.2
    """PPO clipping parameter of the probability ratio."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Gradient norm clipping of each update step."""
    normalize_reward: bool = True
    """Standardize the rewards of each rollout before they enter the buffer."""
    observation: tuple[float, ...] | None = None
    """Constant observation (task context) fed to the policy; None: (0.0,); from_env sets it."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("n_basis", "n_steps", "batch_size", "n_epochs"):
            if not _positive_int(getattr(self, name)):
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.n_basis < 2:
            raise ValueError(f"n_basis must be at least 2, got {self.n_basis}")
        if not 2 <= self.batch_size <= self.n_steps or self.n_steps % self.batch_size:
            raise ValueError(
                f"batch_size must be at least 2 and divide n_steps = {self.n_steps}, "
                f"got {self.batch_size}"
            )
        for name in ("action_scale", "learning_rate", "clip_range", "max_grad_norm"):
            value = getattr(self, name)
            if not _finite(value) or value <= 0:
                raise ValueError(f"{name} must be finite and positive, got {value!r}")
        for name in ("ent_coef", "vf_coef"):
            value = getattr(self, name)
            if not _finite(value) or value < 0:
                raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
        if not _finite(self.log_std_init):
            raise ValueError(f"log_std_init must be finite, got {self.log_std_init!r}")
        arch = tuple(self.net_arch)
        if not all(_positive_int(v) for v in arch):
            raise ValueError(f"net_arch must be a sequence of positive integers, got {arch!r}")
        object.__setattr__(self, "net_arch", tuple(int(v) for v in arch))  # lists from JSON
        if self.observation is not None:
            obs = np.asarray(self.observation, dtype=np.float64)
            if obs.ndim != 1 or obs.size < 1 or not np.all(np.isfinite(obs)):
                raise ValueError(
                    f"observation must be a non-empty flat sequence of finite numbers, "
                    f"got {self.observation!r}"
                )
            object.__setattr__(self, "observation", tuple(float(v) for v in obs))


class _ContextEnv(gym.Env):
    """The spaces SB3 builds its policy and buffer from: never stepped by the optimizer."""

    def __init__(self, observation: np.ndarray, n_params: int) -> None:
        self._obs = observation.astype(np.float32)
        shape = self._obs.shape
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_params,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return self._obs.copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return self._obs.copy(), 0.0, True, False, {}


class PPO(BaseOptimizer):
    """Stable-Baselines3 PPO over RBF weights, driven by ask/tell (one rollout = one episode).

    Args: as :class:`rcnmp_opt.core.optimizer.BaseOptimizer`; settings in :class:`PPOConfig`.

    Attributes:
        basis: the :class:`~rcnmp_opt.core.basis.RBFBasis`; candidates' ``params`` are the weights
            actually applied, shape (d * n_basis,), in trajectory units.
        model: the ``stable_baselines3.PPO`` instance.

    >>> import numpy as np
    >>> opt = PPO(np.zeros((50, 1)), seed=0, n_basis=5, n_steps=4, batch_size=2, n_epochs=1,
    ...           net_arch=(8,), population_size=4)
    >>> cands = opt.ask()
    >>> opt.tell(cands, [-float(np.abs(c.trajectory - 0.1).mean()) for c in cands])
    >>> cands[0].trajectory.shape, cands[0].params.shape, opt.model._n_updates
    ((50, 1), (5,), 1)
    """

    algorithm = "ppo"
    config_class = PPOConfig
    config: PPOConfig

    def __init__(
        self,
        initial_trajectories: Any,
        *,
        seed: int | None = None,
        config: BaseConfig | None = None,
        bounds: tuple[Any, Any] | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__(initial_trajectories, seed=seed, config=config, bounds=bounds, **overrides)
        c = self.config
        self.basis = RBFBasis(self.horizon, c.n_basis)
        self.n_params = self.basis.n_params(self.dim)
        obs = (0.0,) if c.observation is None else c.observation
        self._obs = np.asarray(obs, dtype=np.float32)
        avoid_llvm_clash()  # SB3 builds an Adam, which imports triton: core/torch_safety.py
        with self._sb3_random_state():
            self.model = SB3PPO(
                "MlpPolicy",
                _ContextEnv(self._obs, self.n_params),
                learning_rate=c.learning_rate,
                n_steps=c.n_steps,
                batch_size=c.batch_size,
                n_epochs=c.n_epochs,
                gamma=1.0,  # one-step episodes: no discounting, no bootstrapping
                gae_lambda=1.0,
                clip_range=c.clip_range,
                ent_coef=c.ent_coef,
                vf_coef=c.vf_coef,
                max_grad_norm=c.max_grad_norm,
                policy_kwargs={"net_arch": list(c.net_arch), "log_std_init": c.log_std_init},
                device="cpu",
                seed=None,  # seeding is ours (see _sb3_random_state)
            )
        self.model.set_logger(Logger(folder=None, output_formats=[]))
        # Candidates asked but not told: id -> (action, value, log_prob) of the behaviour policy.
        self._asked: dict[int, tuple[np.ndarray, float, float]] = {}
        # Told transitions waiting for a full rollout: actions (k, n_params), values, log-probs,
        # rewards (k,).
        self._rollout = _empty_rollout(self.n_params)

    @classmethod
    def from_env(cls, env: Any, seed: int | None = None, **overrides: Any) -> PPO:
        """As :meth:`BaseOptimizer.from_env`; the observation of ``env.reset(seed=seed)`` becomes
        the constant policy input unless ``observation`` is given."""
        if "observation" not in overrides:
            obs, _ = env.reset(seed=seed)
            try:
                flat = np.asarray(obs, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise ValueError(
                    f"PPO needs a numeric array observation, got {type(obs).__name__}; "
                    "pass observation=... explicitly"
                ) from None
            overrides["observation"] = tuple(float(v) for v in flat) if flat.size else None
        return cast(PPO, super().from_env(env, seed=seed, **overrides))

    @contextlib.contextmanager
    def _sb3_random_state(self) -> Iterator[None]:
        """Run SB3 code on global generators seeded from ``self.rng``, then restore them."""
        # The legacy global numpy state is exactly what SB3 draws from (NPY002 does not apply).
        torch_state = torch.random.get_rng_state()
        np_state = np.random.get_state()  # noqa: NPY002
        try:
            seed = int(self.rng.integers(2**32))
            torch.random.default_generator.manual_seed(seed)  # the CPU generator only
            np.random.seed(seed)  # noqa: NPY002
            yield
        finally:
            torch.random.set_rng_state(torch_state)
            np.random.set_state(np_state)  # noqa: NPY002

    # ------------------------------------------------------------------ hooks
    def _propose(self, n: int) -> list[Proposal]:
        obs = torch.as_tensor(np.repeat(self._obs[None], n, axis=0))
        policy = self.model.policy
        with self._sb3_random_state(), torch.no_grad():
            policy.set_training_mode(False)
            actions, values, log_probs = policy(obs)
        actions_np = actions.numpy().astype(np.float32)
        weights = self.config.action_scale * np.clip(actions_np.astype(np.float64), -1.0, 1.0)
        base = self.initial_trajectories[0]
        # BaseOptimizer.ask numbers the proposals in order from self._next_id.
        for i in range(n):
            self._asked[self._next_id + i] = (
                actions_np[i],
                float(values[i, 0]),
                float(log_probs[i]),
            )
        return [Proposal(self.basis.trajectory(w, base), "sample", w) for w in weights]

    def _update(self, batch: list[Evaluation]) -> None:
        rows = []
        for e in batch:
            rec = self._asked.pop(e.candidate.id, None)
            if rec is not None and not e.failed:  # failed rollouts are never trained on
                rows.append((*rec, e.reward))
        if rows:
            actions, values, log_probs, rewards = zip(*rows, strict=True)
            new = {
                "actions": np.stack(actions).astype(np.float32),
                "values": np.asarray(values, np.float32),
                "log_probs": np.asarray(log_probs, np.float32),
                "rewards": np.asarray(rewards, np.float64),
            }
            self._rollout = {k: np.concatenate([self._rollout[k], new[k]]) for k in new}
        n = self.config.n_steps
        while len(self._rollout["rewards"]) >= n:
            self._train_on({k: v[:n] for k, v in self._rollout.items()})
            self._rollout = {k: v[n:] for k, v in self._rollout.items()}

    def _train_on(self, rollout: dict[str, np.ndarray]) -> None:
        """Fill SB3's rollout buffer with ``n_steps`` one-step episodes and run ``train()``."""
        rewards = rollout["rewards"]
        if self.config.normalize_reward:
            rewards = (rewards - rewards.mean()) / (rewards.std() + 1e-8)
        buf = self.model.rollout_buffer
        buf.reset()
        start = np.ones(1, dtype=np.float32)
        for i in range(len(rewards)):
            buf.add(
                self._obs[None],
                rollout["actions"][i][None],
                np.array([rewards[i]], dtype=np.float32),
                start,  # every rollout is a whole episode
                torch.tensor([[rollout["values"][i]]]),
                torch.tensor([rollout["log_probs"][i]]),
            )
        # Terminal after one step: returns = rewards, advantages = rewards - values.
        buf.compute_returns_and_advantage(last_values=torch.zeros(1), dones=np.ones(1, bool))
        with self._sb3_random_state():
            self.model.train()
        self.model.num_timesteps += len(rewards)

    def _algo_state(self) -> dict[str, Any]:
        ids = sorted(self._asked)
        return {
            "policy": module_state(self.model.policy),
            "optimizer": optimizer_state(self.model.policy.optimizer),
            "n_updates": int(self.model._n_updates),
            "num_timesteps": int(self.model.num_timesteps),
            "rollout": dict(self._rollout),
            "asked": {
                "ids": np.asarray(ids, dtype=np.int64),
                "actions": np.asarray([self._asked[i][0] for i in ids], np.float32).reshape(
                    -1, self.n_params
                ),
                "values": np.asarray([self._asked[i][1] for i in ids], np.float64),
                "log_probs": np.asarray([self._asked[i][2] for i in ids], np.float64),
            },
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        self.model.policy.load_state_dict(state["policy"])
        load_optimizer_state(self.model.policy.optimizer, state["optimizer"])
        self.model._n_updates = int(state["n_updates"])
        self.model.num_timesteps = int(state["num_timesteps"])
        r = state["rollout"]
        self._rollout = {
            "actions": np.asarray(r["actions"], np.float32).reshape(-1, self.n_params),
            "values": np.asarray(r["values"], np.float32).reshape(-1),
            "log_probs": np.asarray(r["log_probs"], np.float32).reshape(-1),
            "rewards": np.asarray(r["rewards"], np.float64).reshape(-1),
        }
        a = state["asked"]
        self._asked = {
            int(i): (np.asarray(act, np.float32), float(v), float(lp))
            for i, act, v, lp in zip(
                a["ids"], a["actions"], a["values"], a["log_probs"], strict=True
            )
        }


def _empty_rollout(n_params: int) -> dict[str, np.ndarray]:
    return {
        "actions": np.zeros((0, n_params), np.float32),
        "values": np.zeros(0, np.float32),
        "log_probs": np.zeros(0, np.float32),
        "rewards": np.zeros(0, np.float64),
    }
