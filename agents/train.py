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

Units: the recorded fields are SI (``attitude_error`` and ``final_attitude_error`` in radians, rates in
rad/s); what a run returns (:class:`RunSummary`) and prints carries attitude errors in degrees,
suffixed ``_deg``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents import block, kernels
from agents.config import ADHDPConfig
from agents.learners import Learner, learner_kind
from agents.networks import layout
from agents.views import adhdp_views
from dynamics import ACTION_DIM, STATE_DIM, AttitudeTask, SpacecraftBatch, default_start, random_starts
from telemetry import DEFAULT_WEIGHTS_EVERY, FieldSpec, Recorder, RecorderGroup
from telemetry.files import refuse_existing

TRAIN_FIELDS = [
    FieldSpec("state", (STATE_DIM,)),
    FieldSpec("action", (ACTION_DIM,)),
    FieldSpec("noise", (ACTION_DIM,)),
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
#: The greedy evaluation episode after training: the actor's own torque, no noise, no
#: learning, from the paper's start state, recorded as stream ``evaluation`` at global steps after the
#: last training step (episode = the number of training episodes). As in ``train``, record t is the
#: transition x_t → x_{t+1}: ``attitude_error`` and ``angular_rate`` (‖ω‖) are those of x_{t+1}.
EVALUATION_FIELDS = [
    FieldSpec("state", (STATE_DIM,)),
    FieldSpec("action", (ACTION_DIM,)),
    FieldSpec("cost"),
    FieldSpec("attitude_error"),
    FieldSpec("angular_rate"),
    FieldSpec("terminal", (), "bool"),
]
#: |torque| at or above this fraction of the limit counts as saturated.
SATURATION_THRESHOLD = 0.99
#: Weights are checked for non-finite values this often (and at once when a TD error is not finite).
FINITE_CHECK_EVERY = 100
#: The progress bar's rate is refreshed this often (steps).
PROGRESS_EVERY = 2000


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
class RunSummary:
    """How one agent's run went (printed by :func:`format_summary`)."""

    label: str
    path: Path
    episodes: int = 0
    steps: int = 0
    final_attitude_error_deg: float = float("nan")  # of the last ended episode
    saturation_fraction: float = float("nan")
    mean_abs_td: float = float("nan")
    terminated: bool = False
    diverged: str | None = None
    seconds: float = 0.0
    #: The greedy evaluation episode: ``steps``, ``final_attitude_error_deg`` (degrees),
    #: ``final_angular_rate`` (‖ω‖, rad/s), ``saturation_fraction``, ``terminated`` (None: not
    #: evaluated: diverged, interrupted or stopped at a step limit).
    evaluation: dict | None = None


def output_paths(out_dir: Path, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> list[AgentSpec]:
    return [AgentSpec(c, s, out_dir / f"{c.name}-seed{s}.mcap") for c in configs for s in seeds]


@dataclass(frozen=True)
class TrainOptions:
    """How a lockstep run trains and what it records (the keywords of :func:`train_agents`)."""

    #: Episodes per agent.
    episodes: int
    #: Steps per episode (an episode that does not terminate is truncated here).
    steps: int
    #: Weight vectors are recorded every this many global steps, and at every episode end.
    weights_every: int = DEFAULT_WEIGHTS_EVERY
    #: Also write a Rerun ``.rrd`` beside each MCAP.
    rrd: bool = True
    #: Replace existing recordings (else refuse before anything starts).
    force: bool = False
    #: Show a progress bar on stderr.
    progress: bool = True
    #: Stop after this many lockstep steps (benchmarks), whatever the episodes.
    step_limit: int | None = None
    #: Also stream every .rrd to a Rerun viewer at this gRPC URL.
    live_url: str | None = None
    #: Called with the number of lockstep steps done after each block of steps (each step in Python).
    on_step: Callable[[int], None] | None = None
    #: Called after every agent's episode end (progress shown by another process: ``landscape study``).
    on_episode: Callable[[], None] | None = None
    #: Record one greedy evaluation episode per agent after its training (stream ``evaluation``).
    evaluate: bool = True
    #: Steps 1-4 of the loop (act, simulate, learn, record) as one compiled pass over a block of steps
    #: (:mod:`agents.block`, the same numbers as every spacecraft stepped ``per_row``); False: in
    #: Python, one step at a time (the benchmarks' baseline).
    compiled: bool = True
    #: In the Python loop (and the greedy evaluation), step each spacecraft as it is stepped alone
    #: (:class:`dynamics.SpacecraftBatch` ``per_row``), so that each agent's numbers equal its run
    #: alone to the bit, as the compiled pass always does (sweeps); slower beyond 2 agents.
    per_row: bool = False


def check_outputs(agents: Sequence[AgentSpec], rrd: bool, force: bool) -> None:
    """Refuse before anything starts if an output exists (so nothing is half-overwritten)."""
    for agent in agents:
        refuse_existing(agent.path, force)
        if rrd:
            refuse_existing(agent.path.with_suffix(".rrd"), force)


def training_loss(config: ADHDPConfig, network: str) -> dict:
    """What ``network`` ("actor", "critic", "target_critic") is trained to minimise, as recorded in its
    layout (docs/recording-format.md): the critic ``huber`` (κ) or ``half_squared`` (½e²) on
    e = J(x, u) − y per sample; the actor the critic's value of its own action plus ½ λ ‖w‖² (as AdamW's
    decoupled decay with ``l2_mode: decoupled``) and, when set, the effort and saturation penalties on
    r = π(x) / max_torque: ½ ρ ‖r‖² + ½ μ Σ max(0, |r| − margin)² per sample."""
    if network == "actor":
        loss = {"kind": "critic_value", "l2": config.actor_l2}
        if config.actor_l2_mode != "loss":
            loss["l2_mode"] = config.actor_l2_mode
        if config.effort_penalty or config.saturation_penalty:
            loss.update(
                max_torque=config.max_torque,
                effort_penalty=config.effort_penalty,
                saturation_penalty=config.saturation_penalty,
                saturation_margin=config.saturation_margin,
            )
        return loss
    return learner_kind(config).critic_training_loss(config)


def _recorder(agent: AgentSpec, task: AttitudeTask, options: TrainOptions, lockstep: list[str]) -> Recorder:
    c = agent.config
    config = {
        "agent": c.to_dict(),
        "task": {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(task).items()
        },
        "episodes": options.episodes,
        "steps_per_episode": task.max_steps,
        "seed": agent.seed,
        "weights_every": options.weights_every,
        "lockstep_with": lockstep,
        "flush_denormal": True,
        "saturation_threshold": SATURATION_THRESHOLD,
        "record_semantics": "train[t]: transition x_t -> x_{t+1}; critic_value/td_error use the critic "
        "before the update of step t; vectors at step t are the weights after the update of step t",
    }
    networks = ["actor", "critic"] + (["target_critic"] if c.target_network else [])
    rec = Recorder(
        agent.path,
        rrd_path=agent.path.with_suffix(".rrd") if options.rrd else None,
        config=config,
        seed=agent.seed,
        weights_every=options.weights_every,
        overwrite=options.force,
        extra_metadata={"variant": c.name, "producer": "agents.train"},
        live_url=options.live_url,
        views=adhdp_views(c.max_torque, networks, task.max_steps if options.evaluate else None),
    )
    rec.add_step_stream("train", TRAIN_FIELDS)
    rec.add_step_stream("episodes", EPISODE_FIELDS)
    if options.evaluate:
        rec.add_step_stream("evaluation", EVALUATION_FIELDS)
    for name in networks:
        if name == "actor":
            kind_layout = layout(name, c.actor_hidden, c.max_torque, c.actor_scale, c.state_scale)
        else:
            kind_layout, attachments = learner_kind(c).critic_layout(c, name)
            for attachment, data in attachments.items():
                if attachment not in rec.attachments:  # one program for critic and target
                    rec.add_attachment(attachment, "application/json", data)
        kind_layout["timing"] = "after the update of the recorded step"
        kind_layout["training_loss"] = training_loss(c, name)
        rec.add_vector_stream(name, kind_layout["dim"], kind_layout)
    return rec.start()


def learner_key(config: ADHDPConfig) -> tuple:
    """Agents with equal keys train in one lockstep of one learner."""
    return learner_kind(config).key(config)


def train_agents(
    agents: Sequence[AgentSpec],
    *,
    episodes: int,
    steps: int,
    weights_every: int = DEFAULT_WEIGHTS_EVERY,
    rrd: bool = True,
    force: bool = False,
    progress: bool = True,
    on_step: Callable[[int], None] | None = None,
    on_episode: Callable[[], None] | None = None,
    step_limit: int | None = None,
    live_url: str | None = None,
    evaluate: bool = True,
    per_row: bool = False,
    compiled: bool = True,
) -> list[RunSummary]:
    """Train all ``agents`` in lockstep and record each; the keywords are :class:`TrainOptions`."""
    options = TrainOptions(
        episodes=episodes,
        steps=steps,
        weights_every=weights_every,
        rrd=rrd,
        force=force,
        progress=progress,
        step_limit=step_limit,
        live_url=live_url,
        on_step=on_step,
        on_episode=on_episode,
        evaluate=evaluate,
        per_row=per_row,
        compiled=compiled,
    )
    check_outputs(agents, options.rrd, options.force)
    # Denormal Adam moments make every update ~2x slower and change nothing; flush them while
    # training, then restore the default (the flag is per thread and affects numpy and numba too).
    torch.set_flush_denormal(True)
    try:
        with sigterm_as_interrupt():
            return _train(agents, options)
    finally:
        torch.set_flush_denormal(False)


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived while training: raised in the main thread so the run ends as Ctrl-C ends it
    (every recording finished: MCAP footer, complete .rrd)."""


@contextlib.contextmanager
def sigterm_as_interrupt():
    """While training, SIGTERM (what Ray, SLURM and Kubernetes send before SIGKILL) raises
    :class:`Terminated`; a second one is ignored so the files can finish. The previous handler is
    restored after. Signal handlers live in the main thread only: elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []

    def handler(signum, frame):
        if not received:
            received.append(signum)
            raise Terminated(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


#: Seconds after which :func:`compile_notice` says the kernels are being compiled.
COMPILE_NOTICE_S = 3.0


@contextlib.contextmanager
def compile_notice():
    """Say, once, that the kernels are being compiled if the block takes over
    :data:`COMPILE_NOTICE_S` (a machine's first run: about a minute; loading them from numba's cache
    takes under one second); nothing otherwise."""
    notice = threading.Timer(
        COMPILE_NOTICE_S,
        lambda: print(
            "compiling the learners' kernels for this machine (first run only, about a minute) ...",
            file=sys.stderr,
        ),
    )
    notice.start()
    try:
        yield
    finally:
        notice.cancel()


def prepare_kernels(configs: Sequence[ADHDPConfig], notice: bool = True) -> None:
    """Compile the kernels of these agents' learners now (numba caches them: only a machine's first
    run waits), and say so if it takes a while (``notice``: :func:`compile_notice`)."""
    with compile_notice() if notice else contextlib.nullcontext():
        for config in {learner_key(c): c for c in configs}.values():
            learner_kind(config).compile(config)
            _compile_block(config)


def _compile_block(config: ADHDPConfig) -> None:
    """Compile the compiled pass of ``config``'s learner (:mod:`agents.block`) with the argument types
    of training, by training one agent for two steps into a temporary folder."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="landscape-compile-") as folder:
        agent = AgentSpec(config, 0, Path(folder) / "compile.mcap")
        options = TrainOptions(episodes=1, steps=2, rrd=False, progress=False, evaluate=False)
        _train([agent], options, prepare=False)


def _train(agents: Sequence[AgentSpec], options: TrainOptions, prepare: bool = True) -> list[RunSummary]:
    task = AttitudeTask(max_steps=options.steps, max_torque=agents[0].config.max_torque)
    if len({a.config.max_torque for a in agents}) != 1:  # one task, one simulator
        raise ValueError("agents trained together must share max_torque")
    if prepare:
        prepare_kernels([a.config for a in agents])
    # One lockstep per learner key (agents.learners), in turn.
    keys = [learner_key(a.config) for a in agents]
    groups = [[i for i, k in enumerate(keys) if k == key] for key in dict.fromkeys(keys)]
    summaries = [RunSummary(a.label, a.path) for a in agents]
    recorders: list[Recorder] = []
    try:
        for agent, key in zip(agents, keys):
            together = [agents[i].label for i, k in enumerate(keys) if k == key]
            recorders.append(_recorder(agent, task, options, together))
        trained: dict[int, tuple[int, np.ndarray]] = {}
        for rows in groups:
            kind = learner_kind(agents[rows[0]].config)
            learner = kind.make([agents[i].config for i in rows], [agents[i].seed for i in rows])
            population = Population(
                [agents[i] for i in rows],
                [summaries[i] for i in rows],
                [recorders[i] for i in rows],
                learner,
                SpacecraftBatch(len(rows), task, per_row=options.per_row),
            )
            trained.update({rows[i]: done for i, done in _loop(population, options).items()})
        actor_shapes = {agents[i].config.actor_hidden for i in trained} if options.evaluate else ()
        for hidden in sorted(actor_shapes):  # one batch per actor shape
            rows = [i for i in trained if agents[i].config.actor_hidden == hidden]
            evaluate_greedy(
                [agents[i].config for i in rows], np.stack([trained[i][1] for i in rows]), task,
                [recorders[i] for i in rows], [trained[i][0] + 1 for i in rows],
                [summaries[i].episodes for i in rows], [summaries[i] for i in rows], options.per_row,
            )  # fmt: skip
    finally:
        for rec in recorders:
            rec.close()
    return summaries


class EpisodeStats:
    """Running statistics of each agent's current episode, as (K,) arrays."""

    def __init__(self, k: int) -> None:
        self.steps = np.zeros(k, np.int64)
        self.total_cost = np.zeros(k)
        self.saturated = np.zeros(k, np.int64)  # torque components at the limit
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

    def summary(self, row: int) -> dict:
        """Row ``row``'s episode so far as the fields of an ``episodes`` record (TD included)."""
        n = max(int(self.steps[row]), 1)
        mean = float(self.td_sum[row]) / n
        return dict(
            steps=int(self.steps[row]),
            total_cost=float(self.total_cost[row]),
            saturation_fraction=int(self.saturated[row]) / (ACTION_DIM * n),
            mean_abs_td=float(self.td_abs[row]) / n,
            mean_td=mean,
            std_td=float(np.sqrt(max(float(self.td_sq[row]) / n - mean * mean, 0.0))),
        )

    def reset(self, row: int) -> None:
        for arr in vars(self).values():
            arr[row] = 0

    def select(self, rows: list[int]) -> EpisodeStats:
        out = EpisodeStats(len(rows))
        for name, arr in vars(self).items():
            setattr(out, name, arr[rows].copy())
        return out


class Population:
    """The agents still training, row r the same agent in every part: its spacecraft, its learner
    (weights, Adam, noise), its running episode statistics and episode count, its recorder (and
    the group that buffers the step records of all of them), and its summary. Each part keeps a
    subset of rows itself, so agents that finish are dropped with :meth:`select`."""

    def __init__(
        self,
        agents: Sequence[AgentSpec],
        summaries: Sequence[RunSummary],
        recorders: Sequence[Recorder],
        learner: Learner,
        env: SpacecraftBatch,
        stats: EpisodeStats | None = None,
        episode: np.ndarray | None = None,
        group: RecorderGroup | None = None,
        starts: list | None = None,
    ) -> None:
        self.agents, self.summaries, self.recorders = list(agents), list(summaries), list(recorders)
        self.learner, self.env = learner, env
        self.k = len(self.agents)
        self.stats = stats if stats is not None else EpisodeStats(self.k)
        self.episode = episode if episode is not None else np.zeros(self.k, np.int64)
        self.group = group if group is not None else RecorderGroup(self.recorders, "train")
        self.starts = starts if starts is not None else [None] * self.k  # per row: (q, ω) per episode

    def draw_starts(self, episodes: int) -> None:
        """Each agent's start states of all its episodes (None: the paper's start, every episode)."""
        self.starts = [training_starts(a.config, a.seed, episodes) for a in self.agents]

    def reset(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Start the next episode of the spacecraft ``mask`` (default all), each from its start state."""
        if all(s is None for s in self.starts):
            return self.env.reset(mask=mask)
        q, omega = default_start()
        attitude, rates = np.tile(q, (self.k, 1)), np.tile(omega, (self.k, 1))
        for row, starts in enumerate(self.starts):
            if starts is not None:
                episode = min(int(self.episode[row]), len(starts[0]) - 1)
                attitude[row], rates[row] = starts[0][episode], starts[1][episode]
        return self.env.reset(attitude, rates, mask=mask)

    def select(self, rows: list[int]) -> Population:
        """The agents ``rows`` only, each part as it is (the group flushes what it holds first)."""
        self.group.remove([r for r in range(self.k) if r not in rows])
        return Population(
            [self.agents[r] for r in rows],
            [self.summaries[r] for r in rows],
            [self.recorders[r] for r in rows],
            self.learner.select(rows),
            self.env.select(rows),
            self.stats.select(rows),
            self.episode[rows],
            self.group,
            [self.starts[r] for r in rows],
        )

    def record_step(self, step: int, sim_time, x, noise, cost, terminated, info: dict, out: dict) -> None:
        self.group.record(
            step,
            self.episode,
            sim_time,
            state=x,
            action=info["applied_torque"],
            noise=noise,
            cost=cost,
            scaled_cost=out["scaled_cost"],
            td_error=out["td_error"],
            td_target=out["td_target"],
            critic_value=out["critic_value"],
            attitude_error=info["attitude_error"],
            terminal=terminated,
            actor_updated=out["actor_updated"],
        )

    def record_vectors(self, step: int, sim_time, rows, finite) -> None:
        """The weights of agents ``rows`` (those still finite) after this step's update."""
        self.group.flush()  # keep each recording in step order
        for row in rows:
            if finite[row]:
                rec, episode = self.recorders[row], int(self.episode[row])
                for name, vec in self.learner.vectors(row).items():
                    rec.record_vector(name, step, episode, sim_time[row], vec)

    def end_episode(self, row: int, step: int, terminated: bool, error: float, diverged: str | None) -> None:
        """Record row ``row``'s episode (and its divergence, if any) and start its next one."""
        rec, summary, episode = self.recorders[row], self.summaries[row], int(self.episode[row])
        stats = self.stats.summary(row)
        sim_time = stats["steps"] * self.env.task.dt
        if diverged is not None:
            rec.event("diverged", diverged, step, episode, sim_time)
            summary.diverged = diverged
            print(f"{self.agents[row].label}: diverged: {diverged}", file=sys.stderr)
        row_values = dict(stats, terminated=bool(terminated), final_attitude_error=float(error))
        rec.record_step("episodes", step, episode, sim_time, **row_values)
        summary.episodes = episode + 1
        summary.final_attitude_error_deg = float(np.rad2deg(row_values["final_attitude_error"]))
        summary.saturation_fraction = row_values["saturation_fraction"]
        summary.mean_abs_td = row_values["mean_abs_td"]
        summary.terminated = row_values["terminated"]
        self.stats.reset(row)
        self.episode[row] += 1


#: The stream of an agent's seed its random training starts are drawn from (apart from its networks').
START_STREAM = 7


def training_starts(config: ADHDPConfig, seed: int, episodes: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The start states (q (E, 4), ω (E, 3)) of an agent's ``episodes`` episodes, or None for the
    paper's start (``config.start_states``)."""
    if config.start_states == "paper":
        return None
    rng = np.random.default_rng([seed, START_STREAM])
    q, omega, _ = random_starts(rng, episodes, np.deg2rad(config.start_max_angle_deg), config.start_max_rate)
    return q, omega


@dataclass
class StepOutcome:
    """What the loop decides on after a step: per agent (K,), its TD error and attitude error, whether
    its episode terminated or was truncated, and whether its action was finite."""

    td_error: np.ndarray
    attitude_error: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    sane: np.ndarray


def _loop(pop: Population, options: TrainOptions) -> dict[int, tuple[int, np.ndarray]]:
    """The lockstep training loop: act, step the spacecraft, learn, record (steps 1-4: one compiled
    pass over a block of steps, :func:`_compiled_steps`, or one step in Python, :func:`_python_step`),
    then, after the block's last step, the decisions: checkpoints, episode ends, dropping the agents
    that are done. Returns, for each agent (index in the agents given) that ran all its episodes
    without diverging: its last step and its final actor weights."""
    from tqdm import tqdm

    task = pop.env.task
    bar = tqdm(
        total=pop.k * options.episodes,
        unit="episode",
        disable=not options.progress,
        file=sys.stderr,
        desc="training",
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    step = 0
    finished: list[int] = []  # rows of ``pop`` whose run has ended
    trained: dict[int, tuple[int, np.ndarray]] = {}
    index = {id(a): i for i, a in enumerate(pop.agents)}
    sim = block.task_constants(task, SATURATION_THRESHOLD)
    pop.draw_starts(options.episodes)
    x = pop.reset()
    try:
        while options.step_limit is None or step < options.step_limit:
            # 1-4. Act, step every spacecraft, learn from the transition, record it: up to the next step
            # that needs a decision here (a checkpoint, a finite check, an episode end, a divergence).
            if options.compiled:
                n, x_next, outcome = _compiled_steps(pop, x, step, _block_length(pop, step, options), sim)
            else:
                n, (x_next, outcome) = 1, _python_step(pop, x, step)
            step += n - 1  # the last step of the block
            # a finite TD error: finite value and target
            finite = np.isfinite(outcome.td_error) & outcome.sane
            if step % FINITE_CHECK_EVERY == 0 or not finite.all():
                finite &= pop.learner.finite()
            # 5. Checkpoints: every agent at the stride (all share it), else the agents whose episode ended.
            sim_time = (pop.stats.steps - 1) * task.dt  # of x_t within its episode
            done = outcome.terminated | outcome.truncated
            ended = done | ~finite
            any_ended = ended.any()
            if pop.recorders[0].wants_vector(step):
                pop.record_vectors(step, sim_time, range(pop.k), finite)
            elif any_ended:
                pop.record_vectors(step, sim_time, np.flatnonzero(done), finite)
            # 6. Episode ends; an agent is done after its last episode, or when it diverged.
            for row in np.flatnonzero(ended) if any_ended else ():
                diverged = None
                if not finite[row]:
                    diverged = (
                        f"non-finite TD error or weights at step {step} (episode {pop.episode[row]}); "
                        "run ended, recording kept"
                    )
                pop.end_episode(row, step, outcome.terminated[row], outcome.attitude_error[row], diverged)
                bar.update(1)
                if options.on_episode is not None:
                    options.on_episode()
                if pop.episode[row] >= options.episodes or diverged:
                    finished.append(int(row))
                    summary = pop.summaries[row]
                    summary.steps, summary.seconds = step + 1, time.perf_counter() - t0
                    if not diverged:
                        trained[index[id(pop.agents[row])]] = (step, pop.learner.actor_vector(row))
            step += 1
            if options.on_step is not None:
                options.on_step(step)
            # 7. Drop the agents that are done; reset the spacecraft whose episode ended.
            if finished:
                keep = [r for r in range(pop.k) if r not in finished]
                if not keep:
                    break
                x_next, done = x_next[keep], done[keep]
                pop, finished = pop.select(keep), []
            x = pop.reset(mask=done) if any_ended and done.any() else x_next
            if step % PROGRESS_EVERY < n:
                bar.set_postfix_str(f"{step * pop.k / (time.perf_counter() - t0):,.0f} agent-steps/s")
    finally:
        pop.group.flush()
        bar.close()
        for row, summary in enumerate(pop.summaries):
            if row not in finished:  # still running at the end (step limit, interrupt)
                summary.steps, summary.seconds = step, time.perf_counter() - t0
    return trained


def _python_step(pop: Population, x: np.ndarray, step: int) -> tuple[np.ndarray, StepOutcome]:
    """Steps 1-4 of one lockstep step in Python: the learner's act and update, the simulator's step,
    one recorded row (the path :func:`_compiled_steps` performs in one compiled pass)."""
    # 1. Act: π(x) + exploration noise. A diverged actor's torque never reaches the simulator.
    actions, noise = pop.learner.act(x, step)
    sane = np.isfinite(actions).all()
    if not sane:
        sane = np.logical_and.reduce(np.isfinite(actions), axis=1)
        actions = np.where(sane[:, None], actions, 0.0)
    # 2. Step every spacecraft, then 3. learn from the transition (the applied torque).
    x_next, cost, terminated, truncated, info = pop.env.step(actions)
    out = pop.learner.update(x, info["applied_torque"], cost, x_next, terminated, step)
    # 4. Record the transition (sim time of x_t within its episode).
    sim_time = pop.stats.steps * pop.env.task.dt
    pop.record_step(step, sim_time, x, noise, cost, terminated, info, out)
    limit = pop.env.task.max_torque * SATURATION_THRESHOLD
    saturated = np.add.reduce(np.abs(info["applied_torque"]) >= limit, axis=1)
    pop.stats.add(cost, saturated, out["td_error"])
    sane = np.broadcast_to(np.asarray(sane), (pop.k,))
    return x_next, StepOutcome(out["td_error"], info["attitude_error"], terminated, truncated, sane)


#: The most steps one compiled pass runs (its rows are the recorder group's buffer anyway).
MAX_BLOCK = 512


def _block_length(pop: Population, step: int, options: TrainOptions) -> int:
    """How many steps the next compiled pass may run from ``step``: up to and including the next
    checkpoint and finite check, within the step limit."""
    n = MAX_BLOCK
    for every in (pop.recorders[0].weights_every, FINITE_CHECK_EVERY):
        n = min(n, every - step % every if step % every else 1)
    if options.step_limit is not None:
        n = min(n, options.step_limit - step)
    return max(n, 1)


_NO_NOISE = np.zeros((1, 1, ACTION_DIM))


def _compiled_steps(
    pop: Population, x: np.ndarray, step: int, n_max: int, sim: np.ndarray
) -> tuple[int, np.ndarray, StepOutcome]:
    """Steps 1-4 of up to ``n_max`` lockstep steps from ``step`` in one compiled pass
    (:mod:`agents.block`), each step's row written into the recorder group's buffers; returns how
    many steps ran, the states after the last one and its outcome."""
    learner, env, k = pop.learner, pop.env, pop.k
    explore, explore_pos = learner.noise.window("explore")
    n_max = min(n_max, explore.shape[1] - explore_pos)
    tps, tps_pos = _NO_NOISE, 0
    if learner.uses_tps:
        tps, tps_pos = learner.noise.window("tps")
        n_max = min(n_max, tps.shape[1] - tps_pos)
    row, columns, sim_times = pop.group.reserve()
    n_max = min(n_max, pop.group.rows - row)
    states = np.array(x, dtype=np.float64, order="C")  # stepped in place to the last step's x'
    outcome = StepOutcome(np.empty(k), np.empty(k), np.empty(k, bool), np.empty(k, bool), np.empty(k, bool))
    n = learner.block(
        learner.hidden,
        learner.state.arrays(),
        learner.hyper,
        learner.acting(states),
        sim,
        (states, env.steps, env.task.max_steps),
        (explore, explore_pos, tps, tps_pos, learner.tps_sigma, learner.uses_tps),
        (pop.stats.steps, pop.stats.total_cost, pop.stats.saturated, pop.stats.td_sum, pop.stats.td_sq,
         pop.stats.td_abs),
        (*(columns[f.name] for f in TRAIN_FIELDS), sim_times, row),
        (outcome.terminated, outcome.truncated, outcome.sane),
        step,
        n_max,
    )  # fmt: skip
    last = row + n - 1
    outcome.td_error = columns["td_error"][last].copy()
    outcome.attitude_error = columns["attitude_error"][last].copy()
    pop.group.commit(n, step, pop.episode)
    learner.noise.advance("explore", n)
    if learner.uses_tps:
        learner.noise.advance("tps", n)
    learner.acted(states)
    env.q, env.omega = states[:, :4].copy(), states[:, 4:].copy()
    env.done = outcome.terminated | outcome.truncated
    return n, states, outcome


def evaluate_greedy(
    configs: Sequence[ADHDPConfig],
    actors: np.ndarray,
    task: AttitudeTask,
    recorders: Sequence[Recorder],
    first_steps: Sequence[int],
    episodes: Sequence[int],
    summaries: Sequence[RunSummary],
    per_row: bool = False,
) -> None:
    """One greedy episode per agent, all in one batch: u = clip(π(x), ±u_max) with the final actor
    weights ``actors`` (K, P), no exploration noise and no learning, from the paper's start state,
    until termination or ``task.max_steps``. Each agent's episode goes to its recorder as stream
    ``evaluation`` (steps ``first_steps[k]`` onwards, episode ``episodes[k]``) and into its summary."""
    k, hidden = len(configs), configs[0].actor_hidden
    n = task.max_steps
    states, actions = np.empty((n, k, STATE_DIM)), np.empty((n, k, ACTION_DIM))
    costs, errors, rates = np.empty((n, k)), np.empty((n, k)), np.empty((n, k))
    terminal, length = np.zeros((n, k), bool), np.full(k, n)
    active = np.arange(k)  # rows still in their episode; the batch shrinks as they terminate
    weights = np.ascontiguousarray(actors, dtype=np.float32)
    scale = np.array([c.actor_scale for c in configs])
    state_scale = np.array([c.state_scales for c in configs], np.float32)
    env = SpacecraftBatch(k, task, per_row=per_row)
    x = env.reset()
    mean = np.empty((k, ACTION_DIM), np.float32)
    for t in range(n):
        inputs = np.ascontiguousarray(x, dtype=np.float32) * state_scale  # × 1: the same bits
        kernels.actor_means(hidden, weights, scale, inputs, mean)
        x_next, cost, terminated, _, info = env.step(mean.astype(np.float64))
        states[t, active], actions[t, active], costs[t, active] = x, info["applied_torque"], cost
        errors[t, active], terminal[t, active] = info["attitude_error"], terminated
        rates[t, active] = np.linalg.norm(x_next[:, STATE_DIM - 3 :], axis=1)
        if terminated.any():
            length[active[terminated]] = t + 1
            keep = np.flatnonzero(~terminated)
            if len(keep) == 0:
                break
            active, env, x_next = active[keep], env.select(keep), x_next[keep]
            weights, scale, mean = np.ascontiguousarray(weights[keep]), scale[keep], mean[keep]
            state_scale = state_scale[keep]
        x = x_next
    limit = task.max_torque * SATURATION_THRESHOLD
    for row, (rec, summary) in enumerate(zip(recorders, summaries)):
        m = int(length[row])
        steps = first_steps[row] + np.arange(m)
        rec.record_steps(
            "evaluation", steps, np.full(m, episodes[row]), np.arange(m) * task.dt, np.full(m, rec.now_ns()),
            dict(state=states[:m, row], action=actions[:m, row], cost=costs[:m, row],
                 attitude_error=errors[:m, row], angular_rate=rates[:m, row], terminal=terminal[:m, row]),
        )  # fmt: skip
        summary.evaluation = dict(
            steps=m,
            terminated=bool(terminal[m - 1, row]),
            final_attitude_error_deg=float(np.rad2deg(errors[m - 1, row])),
            final_angular_rate=float(rates[m - 1, row]),
            saturation_fraction=float((np.abs(actions[:m, row]) >= limit).mean()),
        )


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
            f"{s.label:<24} {s.episodes:>8} {s.final_attitude_error_deg:>15.2f} "
            f"{s.saturation_fraction:>10.1%} {s.mean_abs_td:>10.4f} {state:>10} {rate:>9,.0f}"
        )
    evaluated = [s for s in summaries if s.evaluation is not None]
    if evaluated:
        lines.append("")
        head = (
            f"{'greedy evaluation':<24} {'steps':>8} {'final err [deg]':>15} {'|w| [rad/s]':>11} "
            f"{'saturation':>10}"
        )
        lines += [head, "-" * len(head)]
        for s in evaluated:
            e = s.evaluation
            lines.append(
                f"{s.label:<24} {e['steps']:>8} {e['final_attitude_error_deg']:>15.2f} "
                f"{e['final_angular_rate']:>11.4f} {e['saturation_fraction']:>10.1%}"
                + ("  terminated" if e["terminated"] else "")
            )
    lines.append("steps/s is per agent; agents train in lockstep. Recordings:")
    lines += [f"  {s.path}" for s in summaries]
    return "\n".join(lines)
