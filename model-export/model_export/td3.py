"""TD3 (Fujimoto, van Hoof and Meger, 2018) on typed vehicle graphs, ω-conditioned.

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

One update, read top to bottom:

1. target action  ã' = clip(π'(s') + clip(ε, −2.5, 2.5), a_min, a_max),  ε ~ N(0, 1²) per vehicle;
2. target         y = r + γ·(1 − d)·min(Q1'(s', ã'), Q2'(s', ã')),  d = terminated (truncation bootstraps);
   an s' without vehicles has V(s') = 0: nothing is left to control, and the critic's mean over no nodes is 0;
3. critic loss    MSE(Q1(s, a), y) + MSE(Q2(s, a), y), its gradient clipped to norm 10;
4. every `policy_delay` critic updates: actor loss −mean Q1(s, π(s)), then Polyak averaging of both targets.

ω is not an argument anywhere: it travels inside each graph (`CompactGraph.omega`), so s, s' and the reward of
a transition are conditioned on the one ω stored with it (see `replay.py`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from model_export import contract
from model_export.graphs import CompactGraph, PackedBatch, pack
from model_export.networks import TRUNK_PARAMETERS, Actor, TrunkInputs, TwinCritic, trunk_backward, trunk_forward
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


Reduce = Callable[[torch.Tensor], None]
"""Sums a flat f32 tensor over all learners in place, every learner getting the same bits (`learners.py`)."""


def _views(buffer: torch.Tensor, like: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Consecutive views of `buffer` shaped as the tensors of `like`, from its start."""
    views, offset = [], 0
    for tensor in like:
        views.append(buffer[offset: offset + tensor.numel()].view_as(tensor))
        offset += tensor.numel()
    return views


class FlatParameters:
    """A module's parameters as views into one flat buffer (in `module.parameters()` order).

    The optimizer step, the norm clipping and the Polyak average are then a few ops over one vector, where a
    loop over a module's 17 tensors (torch.optim's Python step, foreach norms, a `lerp_` per tensor) cost
    ~1.2 ms of a 16.7 ms reference-scenario update (batch 128, one learner). Loading a state_dict copies into
    the views, so the buffer stays the parameters' storage.
    """

    def __init__(self, module: nn.Module) -> None:
        parameters = list(module.parameters())
        self.buffer = torch.empty(sum(p.numel() for p in parameters))
        with torch.no_grad():
            for parameter, view in zip(parameters, _views(self.buffer, parameters), strict=True):
                view.copy_(parameter)
                parameter.data = view


class FlatGradients:
    """A module's gradients as views into one flat buffer, with one more element for the loss.

    Zeroing is one fill and summing over learners one reduction of the buffer; backward accumulates into the
    views in place (they stay `.grad` for the optimizer and the norm clipping).
    """

    def __init__(self, module: nn.Module) -> None:
        parameters = list(module.parameters())
        size = sum(p.numel() for p in parameters)
        self.buffer = torch.zeros(size + 1)
        for parameter, view in zip(parameters, _views(self.buffer, parameters), strict=True):
            parameter.grad = view
        self.gradient = self.buffer[:size]
        self.loss = self.buffer[size:]

    def zero(self) -> None:
        self.buffer.zero_()

    def clip_norm_(self, max_norm: float) -> None:
        """Scale the gradient to Euclidean norm ≤ `max_norm`, as `torch.nn.utils.clip_grad_norm_` does
        (coefficient max_norm / (norm + 10⁻⁶), at most 1), over the one buffer."""
        coefficient = (max_norm / (torch.linalg.vector_norm(self.gradient) + 1e-6)).clamp_(max=1.0)
        self.gradient.mul_(coefficient)


class FlatAdam:
    """Adam (torch.optim.Adam without weight decay, its fused CPU kernel) on a flat parameter buffer.

    The kernel is the one `torch.optim.Adam(fused=True)` runs (tests/test_td3.py checks the same bits), called
    once on the one buffer: torch.optim's Python `step` around it cost 2.5× the kernel (280 against 110 µs for
    the critic's 198k parameters).
    """

    def __init__(self, parameters: FlatParameters, gradients: FlatGradients, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        if parameters.buffer.shape != gradients.gradient.shape:
            raise ValueError(f"parameters {list(parameters.buffer.shape)} and gradients "
                             f"{list(gradients.gradient.shape)} differ")
        self.parameters = parameters.buffer
        self.gradient = gradients.gradient
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.steps = torch.zeros(())  # a tensor, as the kernel takes it
        self.exp_avg = torch.zeros_like(self.parameters)
        self.exp_avg_sq = torch.zeros_like(self.parameters)

    def step(self) -> None:
        self.steps.add_(1.0)
        torch._fused_adam_([self.parameters], [self.gradient], [self.exp_avg], [self.exp_avg_sq], [],
                           [self.steps], lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
                           weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

    def state_dict(self) -> dict[str, Any]:
        return {"steps": int(self.steps.item()), "exp_avg": self.exp_avg.clone(),
                "exp_avg_sq": self.exp_avg_sq.clone(), "lr": self.lr, "betas": self.betas, "eps": self.eps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("exp_avg", "exp_avg_sq"):
            if tuple(state[name].shape) != tuple(self.exp_avg.shape):
                raise ValueError(f"optimizer state {name}: expected shape {list(self.exp_avg.shape)}, "
                                 f"got {list(state[name].shape)}")
        if (state["lr"], tuple(state["betas"]), state["eps"]) != (self.lr, self.betas, self.eps):
            raise ValueError(f"optimizer state made with lr {state['lr']}, betas {state['betas']}, eps "
                             f"{state['eps']}; this one has {self.lr}, {self.betas}, {self.eps}")
        self.steps.fill_(float(state["steps"]))
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])


def graph_sizes(batch: PackedBatch) -> torch.Tensor:
    """Vehicles per graph [G] (an empty graph has 0)."""
    return torch.bincount(batch.graph_index, minlength=batch.num_graphs)


def _trunk_parameters(module: Actor | TwinCritic) -> dict[str, torch.Tensor]:
    """The module's parameters under GraphTrunk's names (the critic's stacked [2, ...])."""
    return module.parameters_by_name() if isinstance(module, TwinCritic) else dict(module.named_parameters())


def _in_trunk_order(module: Actor | TwinCritic) -> list[torch.Tensor]:
    """The module's parameters in TRUNK_PARAMETERS order, the C++ passes' argument order."""
    by_name = _trunk_parameters(module)
    return [by_name[name] for name in TRUNK_PARAMETERS]


def _flat_order(module: Actor | TwinCritic) -> list[int]:
    """For each parameter in `module.parameters()` order (the flat buffers' layout), its TRUNK_PARAMETERS index."""
    index = {id(tensor): TRUNK_PARAMETERS.index(name) for name, tensor in _trunk_parameters(module).items()}
    order = [index[id(parameter)] for parameter in module.parameters()]
    if sorted(order) != list(range(len(TRUNK_PARAMETERS))):
        raise ValueError(f"{type(module).__name__}'s parameters are not GraphTrunk's {len(TRUNK_PARAMETERS)}")
    return order


def _graph_mean(batch: PackedBatch, per_node: torch.Tensor) -> torch.Tensor:
    """Per head and graph, the mean of the node values: per_node [H, V] -> [G, H] (0 for a graph without nodes)."""
    return batch.graph_mean.matrix.apply(per_node.t().contiguous())


def _graph_mean_backward(batch: PackedBatch, grad: torch.Tensor) -> torch.Tensor:
    """The gradient of `_graph_mean` for its output's gradient [G, H]: -> [H, V]."""
    return batch.graph_mean.transpose.apply(grad.contiguous()).t()


def soft_update(target: FlatParameters, source: FlatParameters, tau: float) -> None:
    """θ' ← τ·θ + (1 − τ)·θ'."""
    target.buffer.lerp_(source.buffer, tau)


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
        self.actor_parameters = FlatParameters(self.actor)
        self.actor_target_parameters = FlatParameters(self.actor_target)
        self.critic_parameters = FlatParameters(self.critic)
        self.critic_target_parameters = FlatParameters(self.critic_target)
        self.critic_gradients = FlatGradients(self.critic)
        self.actor_gradients = FlatGradients(self.actor)
        # The networks' parameters as the C++ passes take them ([heads, ...] in TRUNK_PARAMETERS order): detached
        # views of the flat buffers, so they follow every optimizer step, Polyak average and state load.
        self._actor_heads = [p.detach().unsqueeze(0) for p in _in_trunk_order(self.actor)]
        self._actor_target_heads = [p.detach().unsqueeze(0) for p in _in_trunk_order(self.actor_target)]
        self._critic_heads = [p.detach() for p in _in_trunk_order(self.critic)]
        self._critic_first_head = [p[:1] for p in self._critic_heads]
        self._critic_target_heads = [p.detach() for p in _in_trunk_order(self.critic_target)]
        # Where each flat buffer position's gradient is in the trunk's order (the critic's ParameterDict sorts).
        self._actor_flat_order = _flat_order(self.actor)
        self._critic_flat_order = _flat_order(self.critic)
        self.actor_optimizer = FlatAdam(self.actor_parameters, self.actor_gradients, config.actor_lr)
        self.critic_optimizer = FlatAdam(self.critic_parameters, self.critic_gradients, config.critic_lr)
        # Target policy smoothing noise has its own generator so that it is part of the checkpoint.
        self.noise_generator = torch.Generator().manual_seed(seed)
        self.critic_updates = 0

    def act(self, state: CompactGraph, rng: np.random.Generator | None = None) -> np.ndarray:
        """π(s) per vehicle (slot order); with `rng`, plus N(0, σ²) exploration noise, clipped to the bounds."""
        if state.num_nodes == 0:
            return np.zeros(0, np.float32)
        packed = pack([state])
        with torch.no_grad():  # the C++ pass directly: the autograd wrapper cost 2× the pass on one graph
            pre_tanh, _ = trunk_forward(self._actor_heads, TrunkInputs.of(packed), packed.nodes)
            action = self.actor.squash(pre_tanh[0]).numpy().astype(np.float64)
        if rng is not None:
            action = action + rng.normal(0.0, self.config.exploration_noise, size=action.shape)
        return np.clip(action, self.a_min, self.a_max).astype(np.float32)

    def target_noise(self, num_nodes: int) -> torch.Tensor:
        """The target policy smoothing noise ε ~ N(0, σ²) for `num_nodes` next-state vehicles, unclipped."""
        return torch.randn(num_nodes, generator=self.noise_generator) * self.config.policy_noise

    def td_target(self, batch: Batch, noise: torch.Tensor | None = None) -> torch.Tensor:
        """y [G] = r + γ·(1 − d)·min(Q1', Q2')(s', clip(π'(s') + clipped noise)); draws the smoothing noise
        unless given (a learner of several gets its share of one draw for the whole minibatch)."""
        return self._td_target(batch, TrunkInputs.of(batch.next_states), noise)

    def _td_target(self, batch: Batch, next_inputs: TrunkInputs, noise: torch.Tensor | None) -> torch.Tensor:
        cfg = self.config
        next_states = batch.next_states
        with torch.no_grad():
            next_pre, _ = trunk_forward(self._actor_target_heads, next_inputs, next_states.nodes)
            next_policy = self.actor.squash(next_pre[0])
            if noise is None:
                noise = self.target_noise(next_policy.shape[0])
            if tuple(noise.shape) != tuple(next_policy.shape):
                raise ValueError(f"noise: expected shape {list(next_policy.shape)}, got {list(noise.shape)}")
            next_actions = (next_policy + noise.clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(self.a_min, self.a_max)
            next_nodes, _ = trunk_forward(self._critic_target_heads, next_inputs,
                                          self.critic.node_input(next_states, next_actions))
            next_q = _graph_mean(next_states, next_nodes)  # [G, 2]
            # V(s') = 0 where s' has no vehicle (terminal-like): nothing is left to control until traffic
            # arrives again, and bootstrapping across that gap would need a multi-step return. The critic gives
            # 0 for an empty graph anyway; the mask makes the rule independent of that detail.
            bootstrap = (1.0 - batch.terminals) * (graph_sizes(next_states) > 0).float()
            return batch.rewards + cfg.gamma * bootstrap * next_q.amin(dim=1)

    def update(self, batch: Batch, *, minibatch_size: int | None = None, noise: torch.Tensor | None = None,
               reduce: Reduce | None = None) -> UpdateInfo:
        """One critic step, and every `policy_delay`-th call also one actor step and the target updates.

        A lone learner passes the whole minibatch. Several learners (`learners.py`) each pass their share of it
        with the minibatch's size, their share of its smoothing noise and a `reduce` that sums over learners:
        losses are sums over the share divided by the minibatch size, so the summed gradients, the clipping and
        the optimizer steps are those of the whole minibatch, and every learner keeps the same parameters.

        The gradients are chained here by hand around the C++ trunk passes (`networks.trunk_forward` /
        `trunk_backward`) rather than by autograd: the graph outside the trunk is a handful of element-wise ops,
        and autograd's engine, function objects and gradient accumulation cost more than they do (~1 ms of a
        ~4 ms fixed cost per update). tests/test_td3.py checks these gradients against autograd's.
        """
        cfg = self.config
        states = batch.states
        size = states.num_graphs if minibatch_size is None else minibatch_size
        inputs = TrunkInputs.of(states)
        target_q = self._td_target(batch, TrunkInputs.of(batch.next_states), noise)

        # Critic: L = Σ_heads Σ_graphs (Q_h − y)² / size; Q_h is the mean of the head's node values.
        with torch.no_grad():
            critic_input = self.critic.node_input(states, batch.actions)
            per_node, saved = trunk_forward(self._critic_heads, inputs, critic_input)
            q = _graph_mean(states, per_node)  # [G, 2]
            error = q - target_q.unsqueeze(1)
            grad_nodes = _graph_mean_backward(states, error * (2.0 / size))  # [2, V]
            _, grads = trunk_backward(grad_nodes, self._critic_heads, inputs, critic_input, saved, False, True)
            self._store(self.critic_gradients, grads, self._critic_flat_order, error.square().sum() / size, reduce)
        self.critic_gradients.clip_norm_(cfg.critic_grad_norm)
        self.critic_optimizer.step()
        critic_loss_value = self.critic_gradients.loss.item()
        q_mean, target_mean = float(q.mean()), float(target_q.mean())
        self.critic_updates += 1

        actor_loss_value: float | None = None
        if self.critic_updates % cfg.policy_delay == 0:
            # Actor: L = −Σ_graphs Q1(s, π(s)) / size, through the (just updated) critic's first head to the
            # actions and on through tanh into the actor; the critic's own weight gradients are not needed.
            with torch.no_grad():
                pre_tanh, actor_saved = trunk_forward(self._actor_heads, inputs, states.nodes)
                actions = self.actor.squash(pre_tanh[0])
                q1_input = self.critic.node_input(states, actions)
                q1_nodes, q1_saved = trunk_forward(self._critic_first_head, inputs, q1_input)
                actor_loss = -_graph_mean(states, q1_nodes).sum() / size
                grad_q1 = _graph_mean_backward(states, torch.full((states.num_graphs, 1), -1.0 / size))
                grad_input, _ = trunk_backward(grad_q1, self._critic_first_head, inputs, q1_input, q1_saved,
                                               True, False)
                assert grad_input is not None
                grad_pre = grad_input[:, -1] * (self.actor.action_half_range / self.critic.a_scale)
                grad_pre = grad_pre * (1.0 - torch.tanh(pre_tanh[0]).square())  # d tanh(x) / dx
                _, grads = trunk_backward(grad_pre.unsqueeze(0), self._actor_heads, inputs, states.nodes,
                                          actor_saved, False, True)
                self._store(self.actor_gradients, grads, self._actor_flat_order, actor_loss, reduce)
            self.actor_optimizer.step()
            soft_update(self.critic_target_parameters, self.critic_parameters, cfg.tau)
            soft_update(self.actor_target_parameters, self.actor_parameters, cfg.tau)
            actor_loss_value = self.actor_gradients.loss.item()
        return UpdateInfo(critic_loss_value, actor_loss_value, q_mean, target_mean)

    @staticmethod
    def _store(gradients: FlatGradients, grads: list[torch.Tensor], order: list[int], loss: torch.Tensor,
               reduce: Reduce | None) -> None:
        """This learner's share of the gradients (trunk order, laid out by `order`) and the loss into the flat
        buffer, summed over learners."""
        torch.cat([grads[i].reshape(-1) for i in order], out=gradients.gradient)
        gradients.loss.copy_(loss)
        if reduce is not None:
            reduce(gradients.buffer)

    def state_dict(self) -> dict[str, Any]:
        """Everything an update depends on (networks, targets, optimizers, noise generator, counter).

        A deep copy: torch's state_dicts hold the live tensors, and an optimizer loading them would keep
        sharing (and updating) them with this agent.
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
