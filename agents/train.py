"""Online ADHDP training on SpacecraftAttitude with every step recorded, K agents in lockstep.

``train_agents`` runs any mix of (variant, seed) agents together: one batched environment step and
one batched learner update per lockstep step; each agent writes its own recording (MCAP, and .rrd
unless disabled). An agent whose losses or weights turn non-finite ends cleanly with a ``diverged``
event; the others go on.

What a record at step t holds (stream ``train``): the transition (x_t, u_t) → x_{t+1}: ``state`` is
x_t, ``action`` the applied (clipped) torque u_t, ``noise`` the exploration noise added to π(x_t),
``cost`` c_t (terminal penalty included), ``scaled_cost`` c_t / α_cost, ``td_target`` y_t,
``critic_value`` J(x_t, u_t) and ``td_error`` y_t − J(x_t, u_t), both with the critic weights
*before* this step's update; ``terminal`` the termination flag of x_{t+1}. Vectors recorded at step
t are the weights *after* the update of step t.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents.config import ADHDPConfig
from agents.networks import layout, num_params
from agents.stacked import StackedADHDP, compile_kernels, select_agents
from dynamics import AttitudeTask, SpacecraftBatch
from telemetry import FieldSpec, Recorder, RecorderGroup
from telemetry.errors import RecordingExistsError

TRAIN_FIELDS = [
    FieldSpec("state", (7,)),
    FieldSpec("action", (3,)),
    FieldSpec("noise", (3,)),
    FieldSpec("cost"),
    FieldSpec("scaled_cost"),
    FieldSpec("td_error"),
    FieldSpec("td_target"),
    FieldSpec("critic_value"),
    FieldSpec("attitude_error"),
    FieldSpec("terminal", (), "bool"),
    FieldSpec("actor_updated", (), "bool"),
]
EPISODE_FIELDS = [
    FieldSpec("steps", (), "int64"),
    FieldSpec("total_cost"),
    FieldSpec("terminated", (), "bool"),
    FieldSpec("final_attitude_error"),
    FieldSpec("saturation_fraction"),
    FieldSpec("mean_abs_td"),
    FieldSpec("mean_td"),
    FieldSpec("std_td"),
]
#: |torque| at or above this fraction of the limit counts as saturated.
SATURATION_THRESHOLD = 0.99


@dataclass
class AgentSpec:
    """One agent of a lockstep run."""

    config: ADHDPConfig
    seed: int
    path: Path  # its MCAP; the .rrd goes beside it

    @property
    def label(self) -> str:
        return f"{self.config.name}-seed{self.seed}"


@dataclass
class EpisodeStats:
    """Running statistics of an agent's current episode."""

    steps: int = 0
    total_cost: float = 0.0
    saturated: int = 0
    td_sum: float = 0.0
    td_sq: float = 0.0
    td_abs: float = 0.0


@dataclass
class RunSummary:
    label: str
    path: Path
    episodes: int = 0
    steps: int = 0
    final_attitude_error: float = float("nan")
    saturation_fraction: float = float("nan")
    mean_abs_td: float = float("nan")
    terminated: bool = False
    diverged: str | None = None
    seconds: float = 0.0


def output_paths(out_dir: Path, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> list[AgentSpec]:
    return [AgentSpec(c, s, out_dir / f"{c.name}-seed{s}.mcap") for c in configs for s in seeds]


def check_outputs(agents: Sequence[AgentSpec], rrd: bool, force: bool) -> None:
    """Refuse before anything starts if an output exists (so nothing is half-overwritten)."""
    if force:
        return
    for agent in agents:
        for path in (agent.path, agent.path.with_suffix(".rrd") if rrd else None):
            if path is not None and path.exists():
                raise RecordingExistsError(path, "already exists; refusing to overwrite (use --force)")


def _recorder(
    agent: AgentSpec,
    task: AttitudeTask,
    episodes: int,
    weights_every: int,
    rrd: bool,
    force: bool,
    lockstep: list[str],
    live_url: str | None = None,
) -> Recorder:
    c = agent.config
    config = {
        "agent": c.to_dict(),
        "task": {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(task).items()
        },
        "episodes": episodes,
        "steps_per_episode": task.max_steps,
        "seed": agent.seed,
        "weights_every": weights_every,
        "lockstep_with": lockstep,
        "torch_threads": torch.get_num_threads(),
        "flush_denormal": True,
        "saturation_threshold": SATURATION_THRESHOLD,
        "record_semantics": "train[t]: transition x_t -> x_{t+1}; critic_value/td_error use the critic "
        "before the update of step t; vectors at step t are the weights after the update of step t",
    }
    rec = Recorder(
        agent.path,
        rrd_path=agent.path.with_suffix(".rrd") if rrd else None,
        config=config,
        seed=agent.seed,
        weights_every=weights_every,
        overwrite=force,
        extra_metadata={"variant": c.name, "producer": "agents.train"},
        live_url=live_url,
    )
    rec.add_step_stream("train", TRAIN_FIELDS)
    rec.add_step_stream("episodes", EPISODE_FIELDS)
    names = ["actor", "critic"] + (["target_critic"] if c.target_network else [])
    for name in names:
        kind_layout = layout(name, c.hidden, c.max_torque)
        kind_layout["timing"] = "after the update of the recorded step"
        rec.add_vector_stream(
            name, num_params("actor" if name == "actor" else "critic", c.hidden), kind_layout
        )
    return rec.start()


def train_agents(
    agents: Sequence[AgentSpec],
    *,
    episodes: int,
    steps: int,
    weights_every: int,
    rrd: bool = True,
    force: bool = False,
    progress: bool = True,
    on_step: Callable[[int], None] | None = None,
    step_limit: int | None = None,
    live_url: str | None = None,
) -> list[RunSummary]:
    """Train all ``agents`` in lockstep for ``episodes`` episodes of at most ``steps`` steps each
    (or until ``step_limit`` lockstep steps, for benchmarks). ``on_step(step)`` is called after each."""
    check_outputs(agents, rrd, force)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: threads only add overhead, and one thread is deterministic
    # Denormal Adam moments make every update ~2x slower and change nothing; flush them while
    # training, then restore the default (the flag is per thread and affects numpy too).
    torch.set_flush_denormal(True)
    try:
        return _train(
            agents, episodes, steps, weights_every, rrd, force, progress, on_step, step_limit, live_url
        )
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(threads)


def _prepare_kernels(config: ADHDPConfig) -> None:
    """Compile the learner's kernels now (numba caches them: only a machine's first run waits), and
    say so if it takes a while."""
    notice = threading.Timer(
        1.0,
        lambda: print(
            "compiling the learner's kernels for this machine (first run only, ~20 s) ...", file=sys.stderr
        ),
    )
    notice.start()
    try:
        compile_kernels(config)
    finally:
        notice.cancel()


def _train(agents, episodes, steps, weights_every, rrd, force, progress, on_step, step_limit, live_url):
    task = AttitudeTask(max_steps=steps, max_torque=agents[0].config.max_torque)
    _prepare_kernels(agents[0].config)
    labels = [a.label for a in agents]
    learner = StackedADHDP([a.config for a in agents], [a.seed for a in agents])
    summaries = [RunSummary(a.label, a.path) for a in agents]
    recorders: list[Recorder] = []
    try:
        for agent in agents:
            recorders.append(_recorder(agent, task, episodes, weights_every, rrd, force, labels, live_url))
        _loop(learner, agents, recorders, summaries, task, episodes, progress, on_step, step_limit)
    finally:
        for rec in recorders:
            rec.close()
    return summaries


def _loop(learner, agents, recorders, summaries, task, episodes, progress, on_step, step_limit) -> None:
    from tqdm import tqdm

    active = list(range(len(agents)))  # agent index of each learner row
    group = RecorderGroup([recorders[a] for a in active], "train")
    env = SpacecraftBatch(len(active), task)
    x = env.reset()
    k = len(active)
    episode = np.zeros(k, dtype=np.int64)
    stats = _EpisodeArrays(k)
    limit = task.max_torque * SATURATION_THRESHOLD
    bar = tqdm(
        total=len(agents) * episodes,
        unit="episode",
        disable=not progress,
        file=sys.stderr,
        desc="training",
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    step = 0
    try:
        while active and (step_limit is None or step < step_limit):
            actions, noise = learner.act(x, step)
            sane = np.isfinite(actions).all()  # a diverged actor must not reach the simulator
            if not sane:
                sane = np.logical_and.reduce(np.isfinite(actions), axis=1)
                actions = np.where(sane[:, None], actions, 0.0)
            x_next, cost, terminated, truncated, info = env.step(actions)
            out = learner.update(x, info["applied_torque"], cost, x_next, terminated, step)
            applied, error, td = info["applied_torque"], info["attitude_error"], out["td_error"]
            finite = np.isfinite(td) & sane  # a finite TD error means a finite value and target
            if step % 100 == 0 or not finite.all():
                finite &= learner.finite()
            sim_time = stats.steps * task.dt
            group.record(
                step,
                episode,
                sim_time,
                state=x,
                action=applied,
                noise=noise,
                cost=cost,
                scaled_cost=out["scaled_cost"],
                td_error=td,
                td_target=out["td_target"],
                critic_value=out["critic_value"],
                attitude_error=error,
                terminal=terminated,
                actor_updated=out["actor_updated"],
            )
            stats.add(cost, np.add.reduce(np.abs(applied) >= limit, axis=1), td)
            done = terminated | truncated
            ended = done | ~finite
            any_ended = ended.any()
            # Every recorder shares one weights_every: all rows at the stride, else the rows that ended.
            if recorders[active[0]].wants_vector(step):
                vector_rows = range(k)
            else:
                vector_rows = np.flatnonzero(done) if any_ended else ()
            finished: list[int] = []
            if len(vector_rows) or any_ended:
                group.flush()  # keep each recording in step order
            for row in vector_rows:
                if finite[row]:
                    a = active[row]
                    for name, vec in learner.vectors(row).items():
                        recorders[a].record_vector(name, step, int(episode[row]), sim_time[row], vec)
            for row in np.flatnonzero(ended) if any_ended else ():
                a = active[row]
                rec = recorders[a]
                if not finite[row]:
                    message = (
                        f"non-finite TD error or weights at step {step} (episode {episode[row]}); "
                        "run ended, recording kept"
                    )
                    rec.event("diverged", message, step, int(episode[row]), sim_time[row])
                    summaries[a].diverged = message
                    print(f"{agents[a].label}: diverged: {message}", file=sys.stderr)
                _end_episode(
                    rec,
                    summaries[a],
                    stats.row(row),
                    step,
                    int(episode[row]),
                    task,
                    terminated[row],
                    error[row],
                )
                stats.reset(row)
                episode[row] += 1
                bar.update(1)
                if episode[row] >= episodes or not finite[row]:
                    finished.append(int(row))
                    summaries[a].steps, summaries[a].seconds = step + 1, time.perf_counter() - t0
            step += 1
            if on_step is not None:
                on_step(step)
            if finished:
                keep = [r for r in range(k) if r not in finished]
                group.remove(finished)
                if not keep:
                    break
                learner = select_agents(learner, keep)
                active = [active[r] for r in keep]
                episode, stats = episode[keep], stats.select(keep)
                old_env, env = env, SpacecraftBatch(len(keep), task)
                env.q, env.omega = old_env.q[keep].copy(), old_env.omega[keep].copy()
                env.steps, env.done = old_env.steps[keep].copy(), old_env.done[keep].copy()
                x_next, done = x_next[keep], done[keep]
                k = len(keep)
            x = env.reset(mask=done) if any_ended and done.any() else x_next
            if step % 2000 == 0:
                bar.set_postfix_str(f"{step * k / (time.perf_counter() - t0):,.0f} agent-steps/s")
    finally:
        group.flush()
        bar.close()
        for a in active:  # still running at the end (step limit, interrupt)
            summaries[a].steps, summaries[a].seconds = step, time.perf_counter() - t0


class _EpisodeArrays:
    """Running per-agent statistics of the current episodes, as (K,) arrays."""

    def __init__(self, k: int) -> None:
        self.steps = np.zeros(k, np.int64)
        self.total_cost = np.zeros(k)
        self.saturated = np.zeros(k, np.int64)
        self.td_sum = np.zeros(k)
        self.td_sq = np.zeros(k)
        self.td_abs = np.zeros(k)

    def add(self, cost, saturated, td) -> None:
        self.steps += 1
        self.total_cost += cost
        self.saturated += saturated
        self.td_sum += td
        self.td_sq += td * td
        self.td_abs += np.abs(td)

    def row(self, r: int) -> EpisodeStats:
        return EpisodeStats(
            int(self.steps[r]),
            float(self.total_cost[r]),
            int(self.saturated[r]),
            float(self.td_sum[r]),
            float(self.td_sq[r]),
            float(self.td_abs[r]),
        )

    def reset(self, r: int) -> None:
        for arr in vars(self).values():
            arr[r] = 0

    def select(self, rows: list[int]) -> _EpisodeArrays:
        out = _EpisodeArrays(len(rows))
        for name, arr in vars(self).items():
            setattr(out, name, arr[rows].copy())
        return out


def _end_episode(rec, summary: RunSummary, st: EpisodeStats, step, episode, task, terminated, error) -> None:
    n = max(st.steps, 1)
    mean = st.td_sum / n
    row = dict(
        steps=st.steps,
        total_cost=st.total_cost,
        terminated=bool(terminated),
        final_attitude_error=float(error),
        saturation_fraction=st.saturated / (3 * n),
        mean_abs_td=st.td_abs / n,
        mean_td=mean,
        std_td=float(np.sqrt(max(st.td_sq / n - mean * mean, 0.0))),
    )
    rec.record_step("episodes", step, episode, st.steps * task.dt, **row)
    summary.episodes = episode + 1
    summary.final_attitude_error = row["final_attitude_error"]
    summary.saturation_fraction = row["saturation_fraction"]
    summary.mean_abs_td = row["mean_abs_td"]
    summary.terminated = row["terminated"]


def format_summary(summaries: Sequence[RunSummary]) -> str:
    """The one-screen table printed after training."""
    head = (
        f"{'run':<24} {'episodes':>8} {'final err [deg]':>15} {'saturation':>10} {'mean |TD|':>10} "
        f"{'last ep.':>10} {'steps/s':>9}"
    )
    lines = [head, "-" * len(head)]
    for s in summaries:
        state = "diverged" if s.diverged else ("terminated" if s.terminated else "ran out")
        rate = s.steps / s.seconds if s.seconds > 0 else float("nan")
        lines.append(
            f"{s.label:<24} {s.episodes:>8} {np.rad2deg(s.final_attitude_error):>15.2f} "
            f"{s.saturation_fraction:>10.1%} {s.mean_abs_td:>10.4f} {state:>10} {rate:>9,.0f}"
        )
    lines.append("steps/s is per agent; agents train in lockstep. Recordings:")
    lines += [f"  {s.path}" for s in summaries]
    return "\n".join(lines)
