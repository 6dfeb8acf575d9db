"""TD3 (Fujimoto, van Hoof and Meger, 2018) on typed vehicle graphs, ω-conditioned: the algorithm, to be read top
to bottom (CleanRL's `td3_continuous_action.py` is the model).

The hyperparameters are the reference's (reference-implementation.md §12): Adam 3·10⁻⁴ for both networks,
batch 256, γ = 0.99, τ = 0.005, policy delay 2, exploration noise N(0, 0.5²) m/s², 25 000 uniform-random start
steps and one update per environment step after them, with two measured departures. The reference's target
policy noise, N(0, 0.2²) clipped to ±0.5 m/s², is absolute where Fujimoto et al. scale it by the action bound
(N(0, 1²) clipped to ±2.5 m/s² for ±5 m/s²): so small a smoothing barely regularises the critic over actions,
and with it the critic loss of two of four reference-scenario runs grew from ~0.4 by ×400 and ×8 000 within
30–50k steps (from 55k and 80k steps on; a third had doubled by 110k), while Q of the actor's actions rose far
above any return its crawling policy could earn (training/README.md). The
critic's gradient norm is also clipped at 10, so that a burst of large TD errors (a −10 collision, a
bootstrap from a far-off state) moves it a bounded step.

One update (`TD3.update`; the code carries these numbers):

1. target action  ã' = clip(π'(s') + clip(ε, −2.5, 2.5), a_min, a_max),  ε ~ N(0, 1²) per vehicle;
2. target         y = r + γ·(1 − d)·min(Q1'(s', ã'), Q2'(s', ã')),  d = terminated (truncation bootstraps);
   an s' without vehicles has V(s') = 0: nothing is left to control, and the critic's mean over no nodes is 0;
3. critic         loss MSE(Q1(s, a), y) + MSE(Q2(s, a), y), its gradient clipped to norm 10, one Adam step;
4. every `policy_delay` critic updates, actor: loss −mean Q1(s, π(s)) through the critic just updated (which
   this step leaves as it is), one Adam step;
5. and then the targets: Polyak averaging θ' ← θ' + τ·(θ − θ') of both.

ω is not an argument anywhere: it travels inside each graph (`CompactGraph.omega`), so s, s' and the reward of
a transition are conditioned on the one ω stored with it (see `replay.py`). A minibatch is packed (`graphs.pack`:
its graphs' vehicles end to end), so a policy gives one action per vehicle [V] and a critic one Q per graph [G].

`TD3` here is the reference implementation: the modules' packed forward passes, `loss.backward()`,
`torch.optim.Adam`, `clip_grad_norm_`. The trainer runs `td3_fast.FastTD3`, the same algorithm behind the same
interface written for speed (flat parameter buffers, gradients chained by hand around the C++ trunk passes, a
minibatch shared by data-parallel learners); tests/test_td3.py holds its losses, gradients and parameter
updates to this one's.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model_export import contract
from model_export.graphs import CompactGraph, PackedBatch, pack
from model_export.networks import Actor, TwinCritic
from model_export.replay import Batch


@dataclass(frozen=True)
class TD3Config:
    """The reference's TD3 hyperparameters (accelerations in m/s²), but Fujimoto's target smoothing and a
    clipped critic gradient (see the module docs)."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    policy_noise: float = 1.0
    noise_clip: float = 2.5
    critic_grad_norm: float = 10.0
    policy_delay: int = 2
    exploration_noise: float = 0.5
    start_steps: int = 25_000


@dataclass(frozen=True)
class UpdateInfo:
    """Losses of one update; `actor_loss` is None on the critic-only updates of the policy delay. `q_mean` and
    `target_mean` are the mean over the minibatch (this learner's share of it) and both critic heads of Q(s, a)
    before the step and of the TD target: what the critic estimates, for watching training (TensorBoard)."""

    critic_loss: float
    actor_loss: float | None
    q_mean: float = math.nan
    target_mean: float = math.nan


class Optimizer(Protocol):
    """What the agent needs of an optimizer: `torch.optim.Adam` here, `td3_fast.FlatAdam` in the fast path."""

    def step(self) -> Any: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: dict[str, Any], /) -> None: ...


def graph_sizes(batch: PackedBatch) -> torch.Tensor:
    """Vehicles per graph [G] (an empty graph has 0)."""
    return torch.bincount(batch.graph_index, minlength=batch.num_graphs)


class TD3:
    """Actor, twin critic, their targets and optimizers, and the update rule."""

    def __init__(self, config: TD3Config = TD3Config(), a_min: float = contract.A_MIN,
                 a_max: float = contract.A_MAX, seed: int = 0) -> None:
        self.config = config
        self.a_min = float(a_min)
        self.a_max = float(a_max)
        # The networks' init draws from torch's global generator; fork it so building an agent neither
        # depends on nor disturbs anybody else's use of it.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = Actor(a_min=a_min, a_max=a_max)
            self.critic = TwinCritic(a_min=a_min, a_max=a_max)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer: Optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer: Optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        # Target policy smoothing noise has its own generator so that it is part of the checkpoint.
        self.noise_generator = torch.Generator().manual_seed(seed)
        self.critic_updates = 0

    # ----- acting ----------------------------------------------------------------------------------------------

    def act(self, state: CompactGraph, rng: np.random.Generator | None = None) -> np.ndarray:
        """π(s) per vehicle (slot order); with `rng`, plus N(0, σ²) exploration noise, clipped to the bounds."""
        if state.num_nodes == 0:
            return np.zeros(0, np.float32)
        with torch.no_grad():
            action = self.policy(pack([state])).numpy().astype(np.float64)
        if rng is not None:
            action = action + rng.normal(0.0, self.config.exploration_noise, size=action.shape)
        return np.clip(action, self.a_min, self.a_max).astype(np.float32)

    def policy(self, states: PackedBatch) -> torch.Tensor:
        """π(s) per vehicle [V] of a packed batch, without exploration noise."""
        return self.actor.forward_packed(states)

    # ----- the TD target (steps 1 and 2) -----------------------------------------------------------------------

    def target_noise(self, num_nodes: int) -> torch.Tensor:
        """The target policy smoothing noise ε ~ N(0, σ²) for `num_nodes` next-state vehicles, unclipped."""
        return torch.randn(num_nodes, generator=self.noise_generator) * self.config.policy_noise

    def target_actions(self, next_policy: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """Step 1: ã' from π'(s') [V'], with the clipped smoothing noise ε (drawn here unless given)."""
        cfg = self.config
        if noise is None:
            noise = self.target_noise(next_policy.shape[0])
        if tuple(noise.shape) != tuple(next_policy.shape):
            raise ValueError(f"noise: expected shape {list(next_policy.shape)}, got {list(noise.shape)}")
        return (next_policy + noise.clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(self.a_min, self.a_max)

    def bootstrapped(self, batch: Batch, next_q: torch.Tensor) -> torch.Tensor:
        """Step 2: y [G] from min(Q1', Q2')(s', ã') [G].

        V(s') = 0 where s' has no vehicle (terminal-like): nothing is left to control until traffic arrives
        again, and bootstrapping across that gap would need a multi-step return. The critic gives 0 for an empty
        graph anyway; the mask makes the rule independent of that detail.
        """
        bootstrap = (1.0 - batch.terminals) * (graph_sizes(batch.next_states) > 0).float()
        return batch.rewards + self.config.gamma * bootstrap * next_q

    def td_target(self, batch: Batch, noise: torch.Tensor | None = None) -> torch.Tensor:
        """y [G] = r + γ·(1 − d)·min(Q1', Q2')(s', clip(π'(s') + clipped noise)); draws the smoothing noise
        unless given (a learner of several gets its share of one draw for the whole minibatch)."""
        with torch.no_grad():
            next_actions = self.target_actions(self.actor_target.forward_packed(batch.next_states), noise)  # 1.
            next_q1, next_q2 = self.critic_target(batch.next_states, next_actions)
            return self.bootstrapped(batch, torch.min(next_q1, next_q2))  # 2.

    # ----- the update --------------------------------------------------------------------------------------------

    def update(self, batch: Batch, *, noise: torch.Tensor | None = None) -> UpdateInfo:
        """One critic step, and every `policy_delay`-th call also one actor step and the target updates (the
        module docs' steps); `noise` is the smoothing noise ε of s' (drawn unless given)."""
        cfg = self.config

        # 1, 2. The TD target, without gradient.
        target_q = self.td_target(batch, noise)

        # 3. Critic: both heads regress on the one target.
        q1, q2 = self.critic(batch.states, batch.actions)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.critic.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.critic_grad_norm)
        self.critic_optimizer.step()
        self.critic_updates += 1

        actor_loss_value: float | None = None
        if self.critic_updates % cfg.policy_delay == 0:
            # 4. Actor: ascend Q1(s, π(s)); the critic is held fixed, so only the actor gets gradients.
            self.critic.requires_grad_(False)
            actor_loss = -self.critic.q1(batch.states, self.actor.forward_packed(batch.states)).mean()
            self.actor.zero_grad()
            actor_loss.backward()
            self.critic.requires_grad_(True)
            self.actor_optimizer.step()
            actor_loss_value = actor_loss.item()

            # 5. Targets: Polyak averaging θ' ← θ' + τ·(θ − θ').
            with torch.no_grad():
                for online, target in ((self.critic, self.critic_target), (self.actor, self.actor_target)):
                    for theta, theta_target in zip(online.parameters(), target.parameters(), strict=True):
                        theta_target.lerp_(theta, cfg.tau)

        q_mean = torch.cat([q1, q2]).mean().item()
        return UpdateInfo(critic_loss.item(), actor_loss_value, q_mean, target_q.mean().item())

    # ----- checkpoints -------------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything an update depends on (networks, targets, optimizers, noise generator, counter).

        A deep copy: torch's state_dicts hold the live tensors, and an optimizer loading them would keep
        sharing (and updating) them with this agent. The optimizers' entries are their own state_dicts:
        torch.optim.Adam's here, `td3_fast.FlatAdam`'s (one buffer per network) in the trainer's checkpoints.
        """
        return copy.deepcopy({
            "config": asdict(self.config),
            "a_min": self.a_min,
            "a_max": self.a_max,
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "noise_generator": self.noise_generator.get_state(),
            "critic_updates": self.critic_updates,
        })

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if TD3Config(**state["config"]) != self.config or (state["a_min"], state["a_max"]) != (self.a_min, self.a_max):
            raise ValueError(f"checkpoint was made with {state['config']}, bounds [{state['a_min']}, "
                             f"{state['a_max']}]; this agent has {asdict(self.config)}, [{self.a_min}, {self.a_max}]")
        self.actor.load_state_dict(state["actor"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.noise_generator.set_state(state["noise_generator"])
        self.critic_updates = int(state["critic_updates"])
