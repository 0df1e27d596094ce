"""ADHDP with a linear-quadratic critic fitted by recursive least-squares TD: K agents in lockstep.

Why this critic (docs/fidelity.md): near the target the attitude problem is a linear plant with a
quadratic cost, whose action-value function is exactly a quadratic form in (state, action); for a
regulator it is the function class that holds the truth, and least squares fits it from the data
of every step so far instead of one gradient step per transition. An MLP critic trained online has
to resolve an O(dt) action effect with its own fitting error (the paper's variants); this one gets
∂J/∂u from a handful of well-determined weights. The actor (the paper's MLP, or the linear actor of
``actor_form = "linear"``) is trained as ADHDP's (same gradient through the critic, penalties, L2,
clip and Adam: :func:`agents.kernels._actor_descent`).

The critic: J(x, u) = w · φ(x, u), φ the 45 products z_i z_j (i ≤ j, row-major upper triangle) of
z = [sign(q0) q_{1:3}, ω, u / u_max] and a constant 1. sign(q0) makes J the same for q and −q (one
attitude). Per step and agent (Bradtke & Barto 1996, recursive LSTD, with exponential forgetting
λ_f so that it follows the changing actor; P₀ = δ I, w₀ = 0):
  1. d = φ(x, u) − γ (1 − terminal) φ(x', π(x'));  y = c' + γ (1 − terminal) w · φ(x', π(x'))
  2. g = P φ / (λ_f + dᵀ P φ);  w ← w + g (y − w · φ);  P ← (P − g dᵀ P) / λ_f
  3. actor (when its schedule says so): the gradient of J(x, π(x)) (+ penalties, L2) through the
     updated w; clip; Adam.
w after t steps solves the forgetting-weighted TD fixed point (Σ λ_f^{t−i} φ_i d_iᵀ + λ_f^t P₀⁻¹) w =
Σ λ_f^{t−i} φ_i c'_i, which is how :class:`agents.reference.ReferenceQuadraticLSTD` computes it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents import block, kernels
from agents.config import ADHDPConfig
from agents.networks import QuadraticCritic, initial_parameters
from agents.noise import StackedNoise, agent_generator
from agents.stacked import StackedADHDP, compile_kernels
from dynamics import ACTION_DIM, STATE_DIM


@dataclass
class QuadraticState:
    """Per agent: the actor (K, P) float32 and its Adam state, as ADHDP's; the critic's weights w
    (K, F) and its RLS matrix P (K, F, F), float64. Fields in the kernel's order."""

    actor: np.ndarray
    critic: np.ndarray
    covariance: np.ndarray
    actor_m: np.ndarray
    actor_v: np.ndarray
    actor_steps: np.ndarray

    @property
    def target(self) -> np.ndarray:
        """No target critic: the TD target bootstraps from w itself (``finite`` checks it once more)."""
        return self.critic

    @classmethod
    def initial(cls, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> QuadraticState:
        """Fresh agents: the actor as ADHDP's from each seed (PyTorch's init, its last layer times
        ``actor_output_init``), w = 0, P = δ I, Adam at 0."""
        f = kernels.QUADRATIC_FEATURES
        actor = np.stack(
            [
                initial_parameters("actor", c.actor_hidden, agent_generator(s), c.actor_output_init).numpy()
                for c, s in zip(configs, seeds)
            ]
        )
        covariance = np.stack([c.critic_prior * np.eye(f) for c in configs])
        k = len(seeds)
        return cls(
            actor, np.zeros((k, f)), covariance, np.zeros_like(actor), np.zeros_like(actor),
            np.zeros(k, np.int64),
        )  # fmt: skip

    def arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    def select(self, rows: Sequence[int]) -> QuadraticState:
        return QuadraticState(*(np.ascontiguousarray(a[list(rows)]) for a in self.arrays()))


class StackedQuadraticLSTD(StackedADHDP):
    """K agents with the quadratic critic trained in lockstep: acting, noise and the actor's step are
    :class:`agents.stacked.StackedADHDP`'s; the critic is fitted by one compiled RLS-TD pass."""

    kernel = staticmethod(kernels.quadratic_update)
    block = staticmethod(block.quadratic_block)

    def __init__(
        self,
        configs: Sequence[ADHDPConfig],
        seeds: Sequence[int],
        *,
        state: QuadraticState | None = None,
        noise: StackedNoise | None = None,
    ) -> None:
        if not configs or not all(c.quadratic for c in configs):
            raise ValueError("every config must have critic_form 'quadratic'")
        if len({QUADRATIC.key(c) for c in configs}) != 1:
            raise ValueError("agents trained in lockstep must share the actor's shape and max_torque")
        if len(configs) == len(seeds) and state is None:
            state = QuadraticState.initial(configs, seeds)
        super().__init__(configs, seeds, state=state, noise=noise)
        self.hidden = configs[0].actor_hidden  # what the kernels compute: the actor's (0: linear)
        self.hyper[:, kernels.FORGETTING] = [c.critic_forgetting for c in configs]
        scale = np.array([c.state_scales for c in configs])
        self.hyper[:, kernels.STATE_SCALE : kernels.STATE_SCALE + STATE_DIM] = scale
        if (scale != 1.0).any():
            self._input_scale = scale.astype(np.float32)

    def vectors(self, agent: int) -> dict[str, np.ndarray]:
        """The actor's and the critic's flat vectors, float32 as every recorded vector (w rounded)."""
        s = self.state
        return {"actor": s.actor[agent].copy(), "critic": s.critic[agent].astype(np.float32)}

    def action_gradient(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """∂J/∂u (K, 3) of each agent's critic at (x_k, u_k), in scaled cost per N·m."""
        states = np.asarray(states, np.float64).reshape(self.k, STATE_DIM)
        actions = np.asarray(actions, np.float64).reshape(self.k, ACTION_DIM)
        out = np.empty((self.k, ACTION_DIM))
        for k in range(self.k):
            h = quadratic_matrix(self.state.critic[k])
            z = quadratic_inputs(states[k], actions[k], self.max_torque)
            out[k] = 2.0 * (h @ z)[6:] / self.max_torque
        return out


def quadratic_inputs(state: np.ndarray, action: np.ndarray, max_torque: float) -> np.ndarray:
    """z = [sign(q0) q_{1:3}, ω, u / u_max] of one (x, u)."""
    sign = 1.0 if state[0] >= 0 else -1.0
    return np.concatenate([sign * state[1:4], state[4:7], np.asarray(action) / max_torque])


def quadratic_matrix(weights: np.ndarray) -> np.ndarray:
    """The symmetric H with J = zᵀ H z + w_bias for a critic vector w (the upper triangle, then bias)."""
    n = kernels.QUADRATIC_IN
    upper = np.zeros((n, n))
    upper[np.triu_indices(n)] = np.asarray(weights, np.float64)[:-1]
    return 0.5 * (upper + upper.T)


#: How the recorded critic computes J (its layout's ``form``).
CRITIC_FORM = "quadratic: J(x, u) = sum_{i<=j} w_ij z_i z_j + b, z = [sign(q0) q1..q3, w, u/max_torque]"
#: The attachment that holds the critic's network program.
CRITIC_PROGRAM = "program/critic.json"


def program_cache() -> Path:
    """Where exported critic programs are kept between runs: ``$XDG_CACHE_HOME/rl-landscape``, else
    ``~/.cache/rl-landscape``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "rl-landscape"


@functools.cache
def critic_program(max_torque: float) -> bytes:
    """The quadratic critic J(x, u) as a network program (JSON; :mod:`telemetry.programs`): the
    function the analyzers evaluate at each critic vector. Exporting it (torch.export, which loads
    torch._dynamo) is slow, in every process that records the critic, so the program is kept in
    :func:`program_cache` under a name made of everything it depends on (torch's version, the
    module's and the exporter's code, the torque limit); a missing, unreadable or damaged file is
    exported again, and an unwritable folder only costs the export."""
    import torch

    from telemetry import programs

    made_of = (
        torch.__version__,
        inspect.getsource(QuadraticCritic),
        inspect.getsource(programs),
        repr(float(max_torque)),
    )
    path = (
        program_cache()
        / f"quadratic-critic-{hashlib.sha256(chr(0).join(made_of).encode()).hexdigest()[:20]}.json"
    )
    try:
        data = path.read_bytes()
        if json.loads(data).get("format") == "rl_landscape.program":
            return data
    except (OSError, ValueError, AttributeError):
        pass
    module = QuadraticCritic(max_torque)
    program = programs.export_program(
        module, (torch.zeros(1, STATE_DIM), torch.zeros(1, ACTION_DIM)), name="critic"
    )
    data = json.dumps(program, separators=(",", ":")).encode()
    written = None
    try:  # written beside, then renamed over: a reader never sees half a file
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=path.name, delete=False) as handle:
            written = handle.name
            handle.write(data)
        os.replace(written, path)
    except OSError:
        if written is not None:
            Path(written).unlink(missing_ok=True)
    return data


class QuadraticLearner:
    """The quadratic critic's learner (``critic_form`` "quadratic", :class:`StackedQuadraticLSTD`);
    its critic is recorded as a network program."""

    description = "a quadratic critic fitted by recursive least-squares TD"

    def key(self, config: ADHDPConfig) -> tuple:
        return ("quadratic", config.actor_hidden, config.max_torque)

    def make(self, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> StackedQuadraticLSTD:
        return StackedQuadraticLSTD(configs, seeds)

    def compile(self, config: ADHDPConfig) -> None:
        compile_kernels(config, StackedQuadraticLSTD)

    def critic_training_loss(self, config: ADHDPConfig) -> dict:
        # the TD fixed point of ½e² over all transitions so far, by least squares
        return {
            "kind": "half_squared",
            "fitted_by": "recursive least-squares TD",
            "forgetting": config.critic_forgetting,
        }

    def critic_layout(self, config: ADHDPConfig, name: str) -> tuple[dict, dict[str, bytes]]:
        data = critic_program(config.max_torque)
        program = json.loads(data)
        layout = {
            "network": name,
            "kind": "program",
            "program": CRITIC_PROGRAM,
            "form": CRITIC_FORM,
            "tensors": program["tensors"],
            "dim": int(program["dim"]),
            "dtype": "float32",
            "order": "torch parameters_to_vector",
            "inputs": ["state", "action"],
            "input_shapes": [[1, STATE_DIM], [1, ACTION_DIM]],
        }
        return layout, {CRITIC_PROGRAM: data}


QUADRATIC = QuadraticLearner()
