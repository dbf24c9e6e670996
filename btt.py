"""Behavior-Targeted Training (BTT), section 4.3: eq. 8.

An offspring is trained with the TD3 actor loss plus a Gaussian "potential well" that holds its
divergence to the center (eq. 7) near a sampled target. btt_penalty and btt_actor_loss take one
policy's tensors, [states, ...], or a population's, [members, states, ...] with one target per
member, and then return one loss per member; btt_loss wraps them as a td3.TD3 actor loss.
"""
import math

import torch

from brp import divergence


def btt_penalty(actions: torch.Tensor, center_actions: torch.Tensor, target, sigma: float) -> torch.Tensor:
    """-ln N(d; target, sigma) with its normaliser, d = divergence(actions, center_actions) (eq. 8).

    The center is fixed during BTT, so its actions carry no gradient.
    """
    d = divergence(actions, center_actions.detach())
    return 0.5 * ((d - target) / sigma) ** 2 + math.log(sigma * math.sqrt(2 * math.pi))


def btt_actor_loss(q_values: torch.Tensor, actions: torch.Tensor, center_actions: torch.Tensor,
                   target, sigma: float, alpha: float) -> torch.Tensor:
    """Eq. 8: L_TD3 (eq. 4, -mean Q) + alpha * btt_penalty."""
    return -q_values.mean((-2, -1)) + alpha * btt_penalty(actions, center_actions, target, sigma)


def btt_loss(center, targets, sigma: float, alpha: float):
    """Eq. 8 as the actor loss of a td3.TD3 population: member i held at divergence targets[i]
    from `center` (a module on the learner's device), on member i's own minibatch."""
    targets = torch.as_tensor(targets, dtype=torch.float32, device=next(center.parameters()).device)

    def actor_loss(q1, pi, obs):
        with torch.no_grad():
            center_actions = center(obs)
        return btt_actor_loss(q1, pi, center_actions, targets, sigma, alpha)

    return actor_loss
