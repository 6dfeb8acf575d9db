"""The trainer's TD3: `td3.TD3`'s algorithm and interface, written for speed.

`td3.py` is the algorithm as autograd runs it; this is the same update with three optimisations, each
measured on the reference-scenario update (batch 128, one learner, ~16.7 ms):

- **flat buffers** (`FlatParameters`, `FlatGradients`): each network's parameters, and its gradients with the
  loss, are views into one buffer, so that the optimizer step, the norm clipping, the Polyak average and the sum
  over learners are a few ops over one vector instead of a loop over a module's 17 tensors (~1.2 ms);
- **`FlatAdam`**: the fused kernel of `torch.optim.Adam(fused=True)`, called once on that buffer, bit for bit its
  result (torch.optim's Python `step` around the kernel cost 2.5× the kernel);
- **gradients chained by hand** around the C++ trunk passes (`networks.trunk_forward` / `trunk_backward` on
  `TrunkInputs` built once per batch): the graph outside the trunk is a handful of element-wise ops (the
  critic's graph mean and squared error, the actor's path through Q1's input gradient and tanh), and autograd's
  engine, function objects and gradient accumulation cost more than they do (~1 ms of a ~4 ms fixed cost).

The update also takes a share of a minibatch and a `reduce` that sums the flat gradients over learner processes
(`learners.py`), so that several learners take one minibatch's step together.

tests/test_td3.py holds the losses, the gradients (critic and actor, with terminal and empty next states) and
the parameters after each update to `td3.TD3.update`'s, and FlatAdam and the clipping to torch's own. The
checkpoint format is `TD3.state_dict`'s, the optimizers' entries `FlatAdam.state_dict`s.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from model_export import contract
from model_export.graphs import PackedBatch
from model_export.networks import TRUNK_PARAMETERS, Actor, TrunkInputs, TwinCritic, trunk_backward, trunk_forward
from model_export.replay import Batch
from model_export.td3 import TD3, TD3Config, UpdateInfo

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

    Loading a state_dict copies into the views, so the buffer stays the parameters' storage.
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

    def load_state_dict(self, state: dict[str, Any], /) -> None:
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


class FastTD3(TD3):
    """`td3.TD3` with flat buffers, FlatAdam and hand-chained gradients (module docs); what the trainer runs."""

    def __init__(self, config: TD3Config = TD3Config(), a_min: float = contract.A_MIN,
                 a_max: float = contract.A_MAX, seed: int = 0) -> None:
        super().__init__(config, a_min, a_max, seed)  # the same networks, targets and noise generator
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
        # In place of TD3's torch.optim.Adam, on the flat buffers.
        self.actor_optimizer: FlatAdam = FlatAdam(self.actor_parameters, self.actor_gradients, config.actor_lr)
        self.critic_optimizer: FlatAdam = FlatAdam(self.critic_parameters, self.critic_gradients, config.critic_lr)

    def policy(self, states: PackedBatch) -> torch.Tensor:
        # The C++ pass directly: the autograd wrapper cost 2× the pass on one graph.
        pre_tanh, _ = trunk_forward(self._actor_heads, TrunkInputs.of(states), states.nodes)
        return self.actor.squash(pre_tanh[0])

    def td_target(self, batch: Batch, noise: torch.Tensor | None = None) -> torch.Tensor:
        next_states = batch.next_states
        next_inputs = TrunkInputs.of(next_states)
        with torch.no_grad():
            next_pre, _ = trunk_forward(self._actor_target_heads, next_inputs, next_states.nodes)
            next_actions = self.target_actions(self.actor.squash(next_pre[0]), noise)  # 1.
            next_nodes, _ = trunk_forward(self._critic_target_heads, next_inputs,
                                          self.critic.node_input(next_states, next_actions))
            next_q = _graph_mean(next_states, next_nodes)  # [G, 2]
            return self.bootstrapped(batch, next_q.amin(dim=1))  # 2.

    def update(self, batch: Batch, *, minibatch_size: int | None = None, noise: torch.Tensor | None = None,
               reduce: Reduce | None = None) -> UpdateInfo:
        """`TD3.update`, and for data-parallel learners on a share of a minibatch.

        A lone learner passes the whole minibatch. Several learners (`learners.py`) each pass their share of it
        with the minibatch's size, their share of its smoothing noise and a `reduce` that sums over learners:
        losses are sums over the share divided by the minibatch size, so the summed gradients, the clipping and
        the optimizer steps are those of the whole minibatch, and every learner keeps the same parameters.
        """
        cfg = self.config
        states = batch.states
        size = states.num_graphs if minibatch_size is None else minibatch_size
        inputs = TrunkInputs.of(states)
        target_q = self.td_target(batch, noise)  # 1, 2.

        # 3. Critic: L = Σ_heads Σ_graphs (Q_h − y)² / size; Q_h is the mean of the head's node values.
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
            # 4. Actor: L = −Σ_graphs Q1(s, π(s)) / size, through the (just updated) critic's first head to the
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
            # 5. Targets.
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
