"""Selection (section 4.1): rank weights and linear recombination as in the authors' code (our copy of the
paper ends at its conclusion), and eq. 9 distillation (section 5.2)."""
import copy

import torch
from torch import nn
from torch.nn.utils import parameters_to_vector, vector_to_parameters


def rank_weights(n: int) -> torch.Tensor:
    """w_i proportional to ln((n + 1) / i) for ranks i = 1..n, best first, summing to 1."""
    w = torch.log((n + 1) / torch.arange(1, n + 1, dtype=torch.float64))
    return w / w.sum()


def rank_order(returns) -> list:
    """Indices from best to worst return; equal returns keep their input order."""
    return sorted(range(len(returns)), key=lambda i: -returns[i])


def recombine(actors: list, returns) -> nn.Module:
    """The new center: sum_i w_i theta_i over flat parameters, theta_i ranked by return."""
    order = rank_order(returns)
    w = rank_weights(len(actors))
    thetas = torch.stack([parameters_to_vector(actors[i].parameters()).detach().double() for i in order])
    center = copy.deepcopy(actors[order[0]])
    vector_to_parameters((w @ thetas).float(), center.parameters())
    return center


def distill(center: nn.Module, actors: list, returns, states: torch.Tensor, *, n_steps: int = 1000,
            lr: float = 1e-3, batch_size: int = 256, generator: torch.Generator = None) -> nn.Module:
    """Eq. 9: the center as student of the ranked offspring, L = sum_k sum_i w_i |pi(s_k) - pi_i(s_k)|^2.

    The teachers' actions on `states` are the demonstrations. We take `n_steps` Adam steps at
    `lr` on minibatches of `batch_size` states, the sum over k a mean over the minibatch (the same
    steps under Adam, up to its epsilon), starting from the current center (the paper gives
    neither; 1000 steps at 1e-3 bring the student within a small fraction of the loss floor on
    the paper's network sizes, at about a second per generation).
    """
    order = rank_order(returns)
    w = rank_weights(len(actors)).float()
    with torch.no_grad():
        teacher = torch.stack([actors[i](states) for i in order])  # [n, states, act_dim]
    student = copy.deepcopy(center)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    for _ in range(n_steps):
        idx = torch.randint(0, states.shape[0], (batch_size,), generator=generator)
        sq = (student(states[idx]) - teacher[:, idx]).pow(2).sum(-1)  # [n, batch]
        loss = (w[:, None] * sq).sum(0).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return student
