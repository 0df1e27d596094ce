"""Record anyone's actor-critic training loop (TD3, DDPG, SAC, ...) for ``landscape analyze``.

A few lines in a CleanRL-style loop::

    with ActorCriticRecorder(
        "runs/td3.mcap", actor=actor, critic=qf1, critic2=qf2, target_actor=target_actor,
        target_critic=qf1_target, target_critic2=qf2_target,
        observation_space=envs.single_observation_space, action_space=envs.single_action_space,
        objective="reward", gamma=args.gamma, config=vars(args), seed=args.seed,
    ) as rec:
        for global_step in range(args.total_timesteps):
            ...
            next_obs, rewards, terminations, truncations, infos = envs.step(actions)
            rec.record(obs, actions, rewards, real_next_obs, terminations, truncations)
            ...  # the update

What is written (the same format as ``landscape train``, see docs/recording-format.md): the MCAP
archive at ``path`` and, with ``rrd=True``, a Rerun recording at ``path.with_suffix(".rrd")``;

- step stream ``train``: one record per transition, in call order and, within a batch from a vector
  env, in env order. Fields ``state`` (obs), ``action``, ``next_state`` (next obs), ``reward`` (the
  per-step value as the env gives it: a reward for ``objective="reward"``, a cost for ``"cost"``),
  ``terminal`` (terminated), ``truncated``, ``td_target``, ``critic_value``, ``td_error``
  (= ``td_target`` − ``critic_value``) and ``env`` (the index in the vector env). Timelines: ``step``
  the global transition counter (0, 1, 2, ...), ``episode`` that env's episode index, ``sim_time``
  the transitions before this one in that env's episode × ``dt``.
- step stream ``episodes``: one record per ended episode (terminated or truncated), at the step of
  its last transition: ``steps``, ``total_reward`` (Σ ``reward``), ``terminated``, ``mean_td``,
  ``std_td`` (population), ``mean_abs_td`` (of ``td_error`` over the episode) and ``env``.
- vector streams ``actor``, ``critic`` and each optional network given (``critic2``,
  ``target_actor``, ``target_critic``, ``target_critic2``):
  ``parameters_to_vector(module.parameters())`` as float32 (named-parameter order), taken when
  :meth:`~ActorCriticRecorder.record` is called, at the first transition, at every step that is a
  multiple of ``weights_every`` and at every step where an episode ends. The transitions of one call
  share one moment of the weights, so a call records each network at most once, at the last of its
  steps that qualifies. Beside each stream its layout (names, shapes and offsets of the tensors) and
  the module's computation exported by :func:`telemetry.programs.export_program`, buffers (e.g.
  CleanRL's ``action_scale``) included: they are constants of the program, recorded once.

The TD target of a transition, when ``td_target`` is not given, is computed with the modules held
(under ``torch.no_grad``, in float32, one batched forward per network and call)::

    y = r + γ (1 − terminated) Q̄(s', π̄(s'))

with π̄ = ``target_actor`` if given, else ``actor``, Q̄ = ``target_critic`` if given, else
``critic``; with twin critics (``critic2`` or ``target_critic2`` given) Q̄ is the minimum of the two
for ``objective="reward"`` and the maximum for ``"cost"`` (the pessimistic one; the second is
``target_critic2`` if given, else ``critic2``). A truncated transition bootstraps (only ``terminated``
stops it). No target-policy smoothing noise and no entropy term: pass your own ``td_target`` (e.g.
SAC's soft target) to record what your algorithm uses. ``critic_value``, when not given, is
Q(s, a) with ``critic``.

A stochastic actor (SAC) is recorded as its deterministic form ``actor`` (e.g. tanh of the mean
action) and, optionally, as its distribution: ``policy_distribution`` is a module over the same
parameters returning ``(mean, log_std)`` of the Gaussian before the tanh squash, and the action is
tanh(u)·``action_scale`` + ``action_bias``. It is exported as a second program
(``program/actor_distribution.json``, named in the actor's layout under ``distribution``), and each
transition then also records ``entropy_coef``, the algorithm's α at that step, so that ``landscape
analyze --entropy`` can show SAC's own actor loss, mean α log π(ã|s) − Q(s, ã).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.views import actor_critic_views
from agents.watching import start_watcher, watch_arguments
from telemetry import FieldSpec, Recorder

#: The step stream of transitions and of ended episodes.
TRAIN_STREAM, EPISODE_STREAM = "train", "episodes"
#: The networks a recorder can hold, in the order their vector streams are declared.
NETWORKS = ("actor", "critic", "critic2", "target_actor", "target_critic", "target_critic2")
OBJECTIVES = ("reward", "cost")
PRODUCER = "agents.recorder"
TIMING = "the weights as they were when record() was called for the recorded step"
#: The program of a stochastic actor's distribution, beside the actor's (deterministic) one.
DISTRIBUTION_PROGRAM = "program/actor_distribution.json"
#: log π of a tanh-squashed Gaussian adds −Σ log(scale·(1 − tanh²u) + ε): SB3's and CleanRL's ε.
SQUASH_EPSILON = 1e-6


class RecorderInputError(ValueError):
    """Bad input to :class:`ActorCriticRecorder` (an option, a space, or a transition's shape), in one
    line naming what was expected and what was given."""


def _space_dims(name: str, space: Any) -> tuple[tuple[int, ...], int]:
    shape = getattr(space, "shape", None)
    if shape is None or not hasattr(space, "low") or not hasattr(space, "high"):
        raise RecorderInputError(f"{name} must be a gymnasium Box space, got {type(space).__name__}")
    shape = tuple(int(s) for s in shape)
    return shape, int(np.prod(shape, dtype=np.int64))


def _json_numbers(values: np.ndarray) -> list:
    """A flat list of floats for JSON; non-finite bounds as the strings "inf", "-inf", "nan"."""
    out = []
    for v in np.asarray(values, dtype=np.float64).reshape(-1).tolist():
        out.append(v if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")))
    return out


def _space_json(space: Any, shape: tuple[int, ...]) -> dict:
    return {
        "shape": list(shape),
        "low": _json_numbers(space.low),
        "high": _json_numbers(space.high),
        "dtype": str(np.dtype(space.dtype)) if getattr(space, "dtype", None) is not None else "float32",
    }


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _device(module: torch.nn.Module) -> torch.device:
    for p in module.parameters():
        return p.device
    return torch.device("cpu")


def tensor_table(module: torch.nn.Module) -> list[dict]:
    """``{name, shape, offset, size}`` of every parameter, in ``named_parameters`` order: where each
    tensor lies in ``parameters_to_vector(module.parameters())``."""
    tensors, offset = [], 0
    for name, p in module.named_parameters():
        size = int(p.numel())
        tensors.append({"name": name, "shape": list(p.shape), "offset": offset, "size": size})
        offset += size
    return tensors


def weight_vector(module: torch.nn.Module) -> np.ndarray:
    """The module's parameters as one fresh float32 vector (named-parameter order)."""
    with torch.no_grad():
        flat = torch.nn.utils.parameters_to_vector(module.parameters())
        return flat.detach().to("cpu", torch.float32).numpy().copy()


def _env_record(env_id, kwargs, scale, bias, act_dim: int) -> dict | None:
    """The recorded environment (config ``env``): its registered id, kwargs and action map."""
    if env_id is None:
        if kwargs is not None:
            raise RecorderInputError("env_kwargs needs env_id")
        return None
    import gymnasium as gym

    if not isinstance(env_id, str) or env_id not in gym.registry:
        raise RecorderInputError(
            f"env_id {env_id!r} is not registered with gymnasium (gymnasium.register it first, so that "
            "an analysis can make the environment by its id)"
        )
    kwargs = dict(kwargs or {})
    try:
        json.dumps(kwargs, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise RecorderInputError(f"env_kwargs must be JSON values: {exc}") from None
    maps = {}
    for what, value in (("env_action_scale", scale), ("env_action_bias", bias)):
        arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (act_dim,))
        if not np.isfinite(arr).all():
            raise RecorderInputError(f"{what} must be finite")
        maps[what.removeprefix("env_")] = arr.tolist()
    return {"id": env_id, "kwargs": kwargs, **maps}


class ActorCriticRecorder:
    """Records an actor-critic training loop, transition by transition, to MCAP (+ Rerun).

    Args:
        path: the MCAP file to write (its folder is created). The Rerun recording goes beside it at
            ``path.with_suffix(".rrd")``. Existing files are refused (``RecordingExistsError``)
            unless ``overwrite``.
        actor: the policy π(s), a ``torch.nn.Module`` taking a float32 batch (B, obs_dim) and
            returning (B, act_dim).
        critic: the (first) critic Q(s, a), taking (B, obs_dim) and (B, act_dim) and returning (B, 1)
            or (B,).
        observation_space: the env's (single) observation space, a gymnasium ``Box``; observations
            are flattened to obs_dim = prod(shape) values.
        action_space: the env's (single) action space, a gymnasium ``Box`` (act_dim = prod(shape)).
        objective: ``"reward"`` (the env's per-step value is a reward, to be maximised, as
            Gymnasium returns it) or ``"cost"`` (a cost, to be minimised, as in the paper).
        gamma: the discount factor γ of the TD target.
        config: your hyperparameters (a JSON-serialisable mapping, or a dataclass such as CleanRL's
            ``Args``), archived under ``"user"`` in the recording's config.
        target_actor: the target policy π̄, if your algorithm has one.
        target_critic: the target of ``critic``, if any.
        critic2: the second critic of a twin-critic algorithm (TD3, SAC), if any.
        target_critic2: the target of ``critic2``, if any.
        weights_every: record the weights every this many transitions (global steps), besides at the
            first transition and at every episode end.
        rrd: also write the Rerun ``.rrd`` beside the MCAP.
        overwrite: replace existing recordings instead of refusing them.
        dt: simulated seconds per env step, for the ``sim_time`` timeline; None (default): sim_time
            counts steps (the config's ``task.time_unit`` says which).
        seed: the run's seed, stored in the run metadata.
        policy_distribution: for a stochastic actor (SAC), a module with the same parameters as
            ``actor`` (the same modules, e.g. a wrapper of it) mapping (B, obs_dim) to ``(mean,
            log_std)``, each (B, act_dim), of the Gaussian before the tanh squash. Then every
            :meth:`record` call needs ``entropy_coef``.
        action_scale, action_bias: the squashed action is tanh(u)·scale + bias (scalars or
            (act_dim,); CleanRL's SAC buffers of the same names; SB3: 1 and 0).
        env_id: the Gymnasium id of the environment the agent trains on (a registered one, e.g.
            ``"Pendulum-v1"``), and ``env_kwargs`` the keyword arguments it was made with (JSON
            values): recorded so that ``landscape analyze --truth`` can fly the recorded policies in
            it. An id that is not registered is refused here.
        env_action_scale, env_action_bias: how the actor's action becomes the environment's,
            ``a_env = a · scale + bias`` (scalars or (act_dim,); SB3's actors act in [-1, 1]).
        watch: start ``landscape watch`` on the recording once it is created (True, or a list of
            its arguments, e.g. ``["--spawn"]``): a separate process at the lowest priority that
            logs live landscapes and, when the recording is closed, its final analysis; its output
            goes to ``path.with_suffix(".watch.log")``. It only reads the recording.

    Every network is exported here (:func:`telemetry.programs.export_program`, at batch size 1),
    before any file is created: a module that cannot be exported raises
    :class:`telemetry.programs.ProgramError` naming it and the reason. Bad options raise
    :class:`RecorderInputError`.

    Use it as a context manager (the files are finished on exit, Ctrl-C included) or call
    :meth:`close`.

    Attributes:
        path, rrd_path: the files written.
        obs_dim, act_dim: the flattened sizes of an observation and an action.
        networks: the held modules by stream name, in declaration order.
        steps: transitions recorded so far (the next transition's ``step``).
        episodes_ended: episodes recorded in ``episodes`` so far.
        td_rule: how ``td_target`` is computed when it is not given, in words.
        recorder: the underlying :class:`telemetry.Recorder`.
        watcher: the ``landscape watch`` process (``subprocess.Popen``) of ``watch``, or None.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        actor: torch.nn.Module,
        critic: torch.nn.Module,
        observation_space: Any,
        action_space: Any,
        objective: str,
        gamma: float,
        config: Mapping[str, Any] | Any = None,
        target_actor: torch.nn.Module | None = None,
        target_critic: torch.nn.Module | None = None,
        critic2: torch.nn.Module | None = None,
        target_critic2: torch.nn.Module | None = None,
        weights_every: int = 1000,
        rrd: bool = True,
        overwrite: bool = False,
        dt: float | None = None,
        seed: int | None = None,
        policy_distribution: torch.nn.Module | None = None,
        action_scale: Any = 1.0,
        action_bias: Any = 0.0,
        env_id: str | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        env_action_scale: Any = 1.0,
        env_action_bias: Any = 0.0,
        watch: bool | Sequence[str] = False,
    ) -> None:
        watch_args = watch_arguments(watch)
        if objective not in OBJECTIVES:
            raise RecorderInputError(f"objective must be 'reward' or 'cost', got {objective!r}")
        if not (isinstance(gamma, (int, float)) and 0.0 <= float(gamma) <= 1.0):
            raise RecorderInputError(f"gamma must be a number in [0, 1], got {gamma!r}")
        if isinstance(weights_every, bool) or int(weights_every) != weights_every or weights_every < 1:
            raise RecorderInputError(f"weights_every must be a positive integer, got {weights_every!r}")
        self.time_unit = "steps" if dt is None else "s"
        dt = 1.0 if dt is None else dt
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise RecorderInputError(f"dt must be a positive number, got {dt!r}")
        self.obs_shape, self.obs_dim = _space_dims("observation_space", observation_space)
        self.act_shape, self.act_dim = _space_dims("action_space", action_space)
        self.env = _env_record(env_id, env_kwargs, env_action_scale, env_action_bias, self.act_dim)
        self._spaces = (observation_space, action_space)
        given = dict(
            actor=actor,
            critic=critic,
            critic2=critic2,
            target_actor=target_actor,
            target_critic=target_critic,
            target_critic2=target_critic2,
        )
        for name in ("actor", "critic"):
            if given[name] is None:
                raise RecorderInputError(f"{name} is required")
        for name, module in {**given, "policy_distribution": policy_distribution}.items():
            if module is not None and not isinstance(module, torch.nn.Module):
                raise RecorderInputError(f"{name} must be a torch.nn.Module, got {type(module).__name__}")
        self.networks: dict[str, torch.nn.Module] = {n: given[n] for n in NETWORKS if given[n] is not None}
        self.objective, self.gamma, self.dt = objective, float(gamma), float(dt)
        self.weights_every = int(weights_every)
        self.path = Path(path)
        self.rrd_path = self.path.with_suffix(".rrd") if rrd else None

        # The networks used for the TD target when it is not given.
        self._pi_bar = target_actor if target_actor is not None else actor
        self._q_bar = [target_critic if target_critic is not None else critic]
        names = ["target_actor" if target_actor is not None else "actor"]
        names.append("target_critic" if target_critic is not None else "critic")
        if critic2 is not None or target_critic2 is not None:
            self._q_bar.append(target_critic2 if target_critic2 is not None else critic2)
            names.append("target_critic2" if target_critic2 is not None else "critic2")
        pick = "min" if objective == "reward" else "max"
        q_words = names[1] if len(names) == 2 else f"{pick}({names[1]}, {names[2]})"
        self.td_rule = (
            f"given by the caller where record() received td_target; else computed: "
            f"y = r + gamma * (1 - terminated) * {q_words}(s', {names[0]}(s')) in float32; "
            f"critic_value given, else critic(s, a)"
        )

        self._devices = {
            "pi_bar": _device(self._pi_bar),
            "q_bar": [_device(q) for q in self._q_bar],
            "critic": _device(critic),
        }
        self.policy_distribution = policy_distribution
        self._squash = {
            "action_scale": self._squash_values("action_scale", action_scale),
            "action_bias": self._squash_values("action_bias", action_bias),
        }
        layouts = self._export_programs()  # raises ProgramError before any file exists
        archived = self._config(config, list(self.networks))
        self.recorder = Recorder(
            self.path,
            rrd_path=self.rrd_path,
            config=archived,
            seed=seed,
            weights_every=self.weights_every,
            extra_metadata={"producer": PRODUCER},
            overwrite=overwrite,
            views=actor_critic_views(list(self.networks), action_space, objective),
        )
        act_field = (self.act_dim,)
        obs_field = (self.obs_dim,)
        self.recorder.add_step_stream(
            TRAIN_STREAM,
            [
                FieldSpec("state", obs_field),
                FieldSpec("action", act_field),
                FieldSpec("next_state", obs_field),
                FieldSpec("reward"),
                FieldSpec("terminal", (), "bool"),
                FieldSpec("truncated", (), "bool"),
                FieldSpec("td_target"),
                FieldSpec("critic_value"),
                FieldSpec("td_error"),
                FieldSpec("env", (), "int64"),
                *([FieldSpec("entropy_coef")] if policy_distribution is not None else []),
            ],
        )
        self.recorder.add_step_stream(
            EPISODE_STREAM,
            [
                FieldSpec("steps", (), "int64"),
                FieldSpec("total_reward"),
                FieldSpec("terminated", (), "bool"),
                FieldSpec("mean_td"),
                FieldSpec("std_td"),
                FieldSpec("mean_abs_td"),
                FieldSpec("env", (), "int64"),
            ],
        )
        for name, layout in layouts.items():
            data = json.dumps(self._programs[name], separators=(",", ":")).encode()
            self.recorder.add_attachment(layout["program"], "application/json", data)  # the one it names
            if "distribution" in layout:
                data = json.dumps(self._programs["actor_distribution"], separators=(",", ":")).encode()
                self.recorder.add_attachment(DISTRIBUTION_PROGRAM, "application/json", data)
            self.recorder.add_vector_stream(name, layout["dim"], layout)
        self.recorder.start()
        self.watcher = None
        if watch_args is not None:
            log = self.path.with_suffix(".watch.log")
            try:
                self.watcher = start_watcher(self.path, [*watch_args, *(["--force"] if overwrite else [])],
                                             own_session=True, log=log)  # fmt: skip
            except BaseException:
                self.recorder.close()  # the recording is finished, not left half-written
                raise
        self.steps = 0
        self.episodes_ended = 0
        self._num_envs: int | None = None
        #: Vector-env autoreset steps left out (gymnasium's NEXT_STEP mode; see :meth:`record`).
        self.autoreset_steps = 0

    # --- set-up -------------------------------------------------------------------------------

    def _export_programs(self) -> dict[str, dict]:
        from telemetry.programs import export_program

        state = torch.zeros(1, self.obs_dim)
        action = torch.zeros(1, self.act_dim)
        layouts = {}
        self._programs: dict[str, dict] = {}
        for name, module in self.networks.items():
            is_actor = name.endswith("actor")
            inputs = (state,) if is_actor else (state, action)
            program = export_program(module, inputs, name=name)
            tensors, dim = program["tensors"], int(program["dim"])
            if tensors != tensor_table(module) or dim != sum(t["size"] for t in tensor_table(module)):
                raise RecorderInputError(
                    f"{name}: the exported program's parameter table differs from named_parameters()"
                )
            layouts[name] = {
                "network": name,
                "kind": "program",
                "program": f"program/{name}.json",
                "tensors": tensors,
                "dim": dim,
                "dtype": "float32",
                "order": "torch parameters_to_vector",
                "inputs": ["state"] if is_actor else ["state", "action"],
                "input_shapes": [[1, self.obs_dim]] if is_actor else [[1, self.obs_dim], [1, self.act_dim]],
                "timing": TIMING,
            }
            self._programs[name] = program
        if self.policy_distribution is not None:
            layouts["actor"]["distribution"] = self._export_distribution(state, layouts["actor"]["tensors"])
        return layouts

    def _squash_values(self, what: str, value: Any) -> list[float]:
        arr = _numpy(value).astype(np.float64).reshape(-1)
        if arr.size not in (1, self.act_dim) or not np.all(np.isfinite(arr)):
            raise RecorderInputError(f"{what} must be finite, a scalar or ({self.act_dim},), got {value!r}")
        return [float(x) for x in np.broadcast_to(arr, (self.act_dim,))]

    def _export_distribution(self, state: torch.Tensor, actor_tensors: list[dict]) -> dict:
        """Export ``policy_distribution`` (checked to share the actor's parameters and to return
        (mean, log_std) of the action's shape) and describe it for the actor's layout."""
        from telemetry.programs import export_program

        module = self.policy_distribution
        program = export_program(module, (state,), name="policy_distribution")
        same = [id(p) for p in module.parameters()] == [id(p) for p in self.networks["actor"].parameters()]
        if not same or program["tensors"] != actor_tensors:
            raise RecorderInputError(
                "policy_distribution must have the actor's parameters (the same tensors, in the same "
                "order; e.g. a wrapper of the actor module)"
            )
        with torch.no_grad():
            out = module(state.to(_device(module)))
        shapes = [tuple(t.shape) for t in out] if isinstance(out, (tuple, list)) else [tuple(out.shape)]
        if shapes != [(1, self.act_dim)] * 2:
            raise RecorderInputError(
                f"policy_distribution must return (mean, log_std), each (B, {self.act_dim}); "
                f"got shapes {shapes}"
            )
        self._programs["actor_distribution"] = program
        return {
            "kind": "squashed_gaussian",
            "program": DISTRIBUTION_PROGRAM,
            "outputs": ["mean", "log_std"],
            "action": "tanh(u) * action_scale + action_bias, u ~ N(mean, exp(log_std)^2)",
            **self._squash,
            "log_prob_epsilon": SQUASH_EPSILON,
            "entropy_coef": f"the train stream's entropy_coef field ({TRAIN_STREAM}/entropy_coef)",
        }

    def _config(self, config: Any, networks: list[str]) -> dict:
        if config is not None and dataclasses.is_dataclass(config) and not isinstance(config, type):
            config = dataclasses.asdict(config)
        if config is not None and not isinstance(config, Mapping):
            raise RecorderInputError(f"config must be a mapping or a dataclass, got {type(config).__name__}")
        return {
            "objective": self.objective,
            "gamma": self.gamma,
            "task": {"dt": self.dt, "time_unit": self.time_unit},
            "observation_space": _space_json(self._spaces[0], self.obs_shape),
            "action_space": _space_json(self._spaces[1], self.act_shape),
            "user": dict(config) if config is not None else {},
            "networks": networks,
            "weights_every": self.weights_every,
            "td_target": self.td_rule,
            **({"env": self.env} if self.env is not None else {}),
        }

    # --- recording ----------------------------------------------------------------------------

    def _batch(self, what: str, value: Any, shape: tuple[int, ...], n: int | None) -> np.ndarray:
        """``value`` as (n, prod(shape)) float64: one item of ``shape`` or a batch (n, *shape)."""
        arr = _numpy(value)
        if arr.shape == shape and (n is None or n == 1):
            return arr.reshape(1, -1).astype(np.float64)
        batched = arr.ndim == len(shape) + 1 and arr.shape[1:] == shape and arr.shape[0] >= 1
        if batched and (n is None or arr.shape[0] == n):
            return arr.reshape(arr.shape[0], -1).astype(np.float64)
        batch = "num_envs" if n is None else str(n)
        raise RecorderInputError(
            f"{what} has shape {arr.shape}, expected {shape} or ({batch}, {', '.join(map(str, shape))})"
        )

    def _column(self, what: str, value: Any, n: int, dtype: Any) -> np.ndarray:
        arr = _numpy(value)
        if arr.size == n and arr.ndim <= 2 and (arr.ndim == 0 or arr.shape[0] == n or n == 1):
            return arr.reshape(n).astype(dtype)
        raise RecorderInputError(f"{what} has shape {arr.shape}, expected ({n},) for {n} transition(s)")

    def _compute(self, obs, action, reward, next_obs, terminated, want_target: bool, want_value: bool):
        target = value = None
        with torch.no_grad():
            if want_target:
                s2 = torch.as_tensor(next_obs, dtype=torch.float32, device=self._devices["pi_bar"])
                next_action = self._pi_bar(s2)
                qs = []
                for q, device in zip(self._q_bar, self._devices["q_bar"]):
                    qs.append(q(s2.to(device), next_action.to(device)).reshape(-1).cpu())
                q = qs[0]
                if len(qs) == 2:
                    q = torch.minimum(qs[0], qs[1]) if self.objective == "reward" else torch.maximum(*qs)
                r = reward.astype(np.float32)
                live = (~terminated).astype(np.float32)
                target = (r + np.float32(self.gamma) * live * q.numpy()).astype(np.float64)
            if want_value:
                device = self._devices["critic"]
                s = torch.as_tensor(obs, dtype=torch.float32, device=device)
                a = torch.as_tensor(action, dtype=torch.float32, device=device)
                value = self.networks["critic"](s, a).reshape(-1).cpu().numpy().astype(np.float64)
        return target, value

    def record(
        self,
        obs: Any,
        action: Any,
        reward: Any,
        next_obs: Any,
        terminated: Any,
        truncated: Any,
        *,
        td_target: Any = None,
        critic_value: Any = None,
        entropy_coef: Any = None,
    ) -> None:
        """Record one transition (s, a, r, s') or a batch of them from a vector env.

        Args:
            obs: s, shape ``observation_space.shape`` or (num_envs, *shape) (numpy or torch).
            action: the action applied, shape ``action_space.shape`` or (num_envs, *shape).
            reward: the env's per-step value (a reward, or a cost for ``objective="cost"``): a scalar
                or (num_envs,).
            next_obs: s', the real next observation (for an episode that just ended, the final
                observation, e.g. ``infos["final_obs"]``, not the reset one).
            terminated: whether s' is terminal (no bootstrap), scalar or (num_envs,).
            truncated: whether the episode was cut at s' (e.g. a time limit; it still bootstraps).
            td_target: your algorithm's TD target of each transition, if it computes one; else it is
                computed (see the module docstring).
            critic_value: Q(s, a) of each transition as your algorithm has it; else ``critic(s, a)``.
            entropy_coef: SAC's entropy coefficient α now (a scalar or (num_envs,)); required with a
                ``policy_distribution``, refused without one.

        The weights are recorded as they are now (call this before or after your update, and keep to
        it). A vector env must keep its number of envs for the whole run.
        """
        s = self._batch("obs", obs, self.obs_shape, self._num_envs)
        n = s.shape[0]
        a = self._batch("action", action, self.act_shape, n)
        s2 = self._batch("next_obs", next_obs, self.obs_shape, n)
        r = self._column("reward", reward, n, np.float64)
        term = self._column("terminated", terminated, n, bool)
        trunc = self._column("truncated", truncated, n, bool)
        y = None if td_target is None else self._column("td_target", td_target, n, np.float64)
        v = None if critic_value is None else self._column("critic_value", critic_value, n, np.float64)
        if (entropy_coef is None) != (self.policy_distribution is None):
            raise RecorderInputError(
                "record(): entropy_coef is required with a policy_distribution"
                if entropy_coef is None
                else "record(): entropy_coef given, but the recorder has no policy_distribution"
            )
        alpha = None
        if entropy_coef is not None:  # one α for the whole batch, or one per env
            one = _numpy(entropy_coef).size == 1
            alpha = np.full(n, float(_numpy(entropy_coef).reshape(-1)[0])) if one else self._column(
                "entropy_coef", entropy_coef, n, np.float64)  # fmt: skip
        if self._num_envs is None:
            self._start_envs(n)
        # gymnasium's default vector-env autoreset (NEXT_STEP): the step after an episode ends only
        # resets that env (the final observation to the reset one, reward 0, no flags). It is not a
        # transition the agent learns from: leave it out.
        keep = ~(self._ended & (r == 0) & ~term & ~trunc & np.all(s == self._last_next_obs, axis=1))
        self._last_next_obs, self._ended = s2.copy(), term | trunc
        rows = np.flatnonzero(keep)
        if len(rows) < n:
            self.autoreset_steps += n - len(rows)
            s, a, s2, r, term, trunc = s[rows], a[rows], s2[rows], r[rows], term[rows], trunc[rows]
            y, v, alpha = (None if x is None else x[rows] for x in (y, v, alpha))
        if len(rows):
            self._record(rows, s, a, r, s2, term, trunc, y, v, alpha)

    def _record(self, rows, s, a, r, s2, term, trunc, y, v, alpha) -> None:
        """Record the transitions of the envs ``rows`` (indices into this run's envs)."""
        n = len(rows)
        if y is None or v is None:
            y_c, v_c = self._compute(s, a, r, s2, term, y is None, v is None)
            y = y if y is not None else y_c
            v = v if v is not None else v_c
        td = y - v
        rec = self.recorder
        steps = np.arange(self.steps, self.steps + n, dtype=np.int64)
        episodes = self._episode[rows]
        sim_times = self._ep_steps[rows] * self.dt
        now = rec.now_ns()
        values = dict(
            state=s,
            action=a,
            next_state=s2,
            reward=r,
            terminal=term,
            truncated=trunc,
            td_target=y,
            critic_value=v,
            td_error=td,
            env=self._envs[rows],
        )
        if alpha is not None:
            values["entropy_coef"] = alpha
        if n == 1:
            rec.record_step(
                TRAIN_STREAM,
                int(steps[0]),
                int(episodes[0]),
                float(sim_times[0]),
                **{k: x[0] for k, x in values.items()},
            )
        else:
            rec.record_steps(TRAIN_STREAM, steps, episodes, sim_times, np.full(n, now, np.int64), values)
        self._ep_steps[rows] += 1
        self._total[rows] += r
        self._td_sum[rows] += td
        self._td_sq[rows] += td * td
        self._td_abs[rows] += np.abs(td)
        ended = term | trunc
        qualifies = ended | (steps % self.weights_every == 0)
        if qualifies.any():
            row = int(np.flatnonzero(qualifies)[-1])
            step, episode, sim_time = int(steps[row]), int(episodes[row]), float(sim_times[row])
            for name, module in self.networks.items():
                rec.record_vector(name, step, episode, sim_time, weight_vector(module))
        for row in np.flatnonzero(ended):
            self._end_episode(int(rows[row]), int(steps[row]), bool(term[row]))
        self.steps += n

    def _start_envs(self, n: int) -> None:
        self._num_envs = n
        self._ended = np.zeros(n, bool)  # did each env's episode end at its last record?
        self._last_next_obs = np.full((n, int(np.prod(self.obs_shape, dtype=np.int64))), np.nan)
        self._envs = np.arange(n, dtype=np.int64)
        self._episode = np.zeros(n, np.int64)
        self._ep_steps = np.zeros(n, np.int64)
        self._total = np.zeros(n)
        self._td_sum = np.zeros(n)
        self._td_sq = np.zeros(n)
        self._td_abs = np.zeros(n)

    def _end_episode(self, row: int, step: int, terminated: bool) -> None:
        count = int(self._ep_steps[row])
        mean = float(self._td_sum[row]) / count
        var = float(self._td_sq[row]) / count - mean * mean
        self.recorder.record_step(
            EPISODE_STREAM,
            step,
            int(self._episode[row]),
            count * self.dt,
            steps=count,
            total_reward=float(self._total[row]),
            terminated=terminated,
            mean_td=mean,
            std_td=math.sqrt(var) if var > 0 else (0.0 if var == var else float("nan")),
            mean_abs_td=float(self._td_abs[row]) / count,
            env=row,
        )
        for arr in (self._ep_steps, self._total, self._td_sum, self._td_sq, self._td_abs):
            arr[row] = 0
        self._episode[row] += 1
        self.episodes_ended += 1

    # --- lifecycle ----------------------------------------------------------------------------

    def close(self) -> None:
        """Finish both files (index and footer). Safe to call twice."""
        self.recorder.close()

    def __enter__(self) -> ActorCriticRecorder:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


__all__ = [
    "EPISODE_STREAM",
    "NETWORKS",
    "TRAIN_STREAM",
    "ActorCriticRecorder",
    "RecorderInputError",
    "tensor_table",
    "weight_vector",
]
