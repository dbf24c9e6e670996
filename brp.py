"""Behavior-Regularized Perturbation (BRP), section 4.2 of Chen & He, CoRL 2022.

sensitivity  eq. 5                     how strongly each parameter moves the actions, from exact per-sample gradients
divergence   eq. 7                     behaviour distance between two policies on a batch of states
step_scale   eq. 6                     the per-parameter factor of the random step: 1 / Sens, or bounded
perturb      Algorithm 1, lines 4-13   one offspring at a target divergence, via eq. 6
brp          Algorithm 1               lambda offspring of a center policy
step_stats, rare_units                 diagnostics: how a step is spread, units that seldom fire

Eq. 6 taken literally (delta / Sens) is unbounded: a parameter that barely moves the actions on
the search states takes a huge step. On three actors trained without BRP (HalfCheetah and Walker2d
64-64, HalfCheetah 256-256), literal perturbations to targets 0.05-0.1 put 100% of
||theta~ - theta||^2 on the 1% least sensitive parameters, with entries up to 3,250; those
parameters act on rare states the critic's gradient seldom sees, recombination carries them into
the center, and over 1M env steps its weights reach 1e3-3e5. The default step is therefore the
authors' code's, delta / (0.1 N Sens + 1) on N states, 25.6 Sens + 1 on their 256 (their Sens is
0.1 N x eq. 5; the + 1 caps the step where Sens is tiny): on the same actors its largest entry is
0.28-1.0 on average, 1.7-3.1% of its square lies on those parameters, and the divergence on
held-out states is 0.8-2.3x the target (bench.py --brp).

Works on any `nn.Module` that is an MLP of `nn.Linear` layers and elementwise activations
(each sample's output depends on that sample alone).
"""
import copy
import math

import torch
from torch import nn
from torch.nn.utils import parameters_to_vector, vector_to_parameters


def sensitivity(actor: nn.Module, states: torch.Tensor) -> torch.Tensor:
    """Eq. 5: sens = sqrt(sum_k (sum_i |d pi(s_i)_k / d theta|)^2), one value per parameter.

    Flat, in the order of `parameters_to_vector(actor.parameters())`. Exact per-sample gradients
    without a [batch x parameters] tensor: for a linear layer z = x W^T + b the per-sample gradient
    of W is the outer product g_i x_i^T of the gradient at z and the layer input, so
    sum_i |g_i x_i^T| = |G|^T |X|, one matrix product; for b it is sum_i |g_i|.
    """
    layers = [m for m in actor.modules() if isinstance(m, nn.Linear)]
    covered = {id(p) for m in layers for p in m.parameters()}
    if any(id(p) not in covered for p in actor.parameters()):
        raise ValueError("sensitivity() needs an MLP whose parameters all belong to nn.Linear layers")
    seen = {}  # layer -> (its input, its output z), whatever the order of registration

    def record(module, args, out):
        if module in seen:
            raise ValueError("sensitivity() needs each nn.Linear layer to be applied exactly once")
        seen[module] = (args[0].detach(), out)

    hooks = [m.register_forward_hook(record) for m in layers]
    try:
        with torch.enable_grad():
            actions = actor(states)
    finally:
        for h in hooks:
            h.remove()
    if len(seen) != len(layers):
        raise ValueError("sensitivity() needs each nn.Linear layer to be applied exactly once")
    outputs = [seen[m][1] for m in layers]
    abs_inputs = [seen[m][0].abs() for m in layers]
    sq_sum = {id(p): torch.zeros_like(p) for p in actor.parameters()}
    for k in range(actions.shape[-1]):
        # Samples are independent, so the gradient of the batch sum at z_i is sample i's own.
        grads = torch.autograd.grad(actions[:, k].sum(), outputs, retain_graph=True)
        for layer, g, x in zip(layers, grads, abs_inputs):
            g = g.abs()
            sq_sum[id(layer.weight)] += (g.T @ x) ** 2
            if layer.bias is not None:
                sq_sum[id(layer.bias)] += g.sum(0) ** 2
    return torch.cat([sq_sum[id(p)].sqrt().flatten() for p in actor.parameters()])


def divergence(actions_a: torch.Tensor, actions_b: torch.Tensor) -> torch.Tensor:
    """Eq. 7: the root of the mean, over states and action dimensions, of the squared difference.

    Actions are [states, action dims], or [members, states, action dims] for one divergence per
    member. Written as a norm because its gradient at zero distance is 0, where sqrt's is NaN.
    """
    diff = actions_a - actions_b
    return torch.linalg.vector_norm(diff, dim=(-2, -1)) / math.sqrt(diff.shape[-2] * diff.shape[-1])


STEPS = ("authors", "floor", "literal")
# The authors' Sens is 0.1 N x eq. 5 on N states (25.6 on their 256): an output gradient of 0.1 and a
# mean loss rescaled by N.
AUTHORS_SCALE_PER_STATE = 0.1


def step_scale(sens: torch.Tensor, step: str = "authors", n_states: int = 256) -> torch.Tensor:
    """Eq. 6's 1 / Sens, per parameter, in one of three forms (the offspring is theta + r z * scale).

    authors  1 / (0.1 n_states Sens + 1), the authors' code (25.6 Sens + 1 on their 256 states): the
             step of an insensitive parameter is capped
    floor    1 / max(Sens, 0.01), and 1 where Sens = 0: SM-G-SUM's floor in PDERL's safe mutation
    literal  1 / Sens, eq. 6 as printed, and 0 where Sens = 0: eq. 6 gives such a parameter no finite
             step (a unit dead on these states has Sens = 0, yet a large step can switch it on)
    """
    if step == "authors":
        return 1 / (AUTHORS_SCALE_PER_STATE * n_states * sens + 1)
    if step == "floor":
        return torch.where(sens > 0, 1 / sens.clamp(min=0.01), torch.ones_like(sens))
    if step == "literal":
        return torch.where(sens > 0, 1 / sens, torch.zeros_like(sens))
    raise ValueError(f"step must be one of {', '.join(STEPS)}, got {step!r}")


def perturb(actor: nn.Module, states: torch.Tensor, target: float, sens: torch.Tensor = None, *,
            eps: float = 5e-3, generator: torch.Generator = None, max_evals: int = 200,
            directions: int = 5, step: str = "authors", metric=divergence) -> nn.Module:
    """Algorithm 1, lines 4-13: one offspring theta + r * z * step_scale(Sens) (eq. 6) with
    |metric - target| <= eps on `states`; `metric` is eq. 7 unless another is given.

    delta = r * z, z ~ N(0, I); only the scale r is searched. The authors' fixed-ratio search
    (r *= 1/beta or beta) can jump over the band, so we bracket the target between two scales and
    bisect: d(r) is continuous with d(0) = 0, so the bracket always holds a solution. With the
    literal step a parameter of tiny sensitivity takes a huge step, and d(r) can then be too steep
    for float32 to resolve the band: after `max_evals` forward passes a new z is drawn (line 4
    again), up to `directions` of them; then RuntimeError. That huge step can also overflow
    float32 at the first scales tried: a divergence that is not finite (NaN or inf) counts as
    above the target.
    """
    if target < 0 or eps <= 0:
        raise ValueError(f"perturb needs target >= 0 and eps > 0, got target={target}, eps={eps}")
    if max_evals < 1 or directions < 1:
        raise ValueError(f"perturb needs max_evals >= 1 and directions >= 1, got max_evals={max_evals}, "
                         f"directions={directions}")
    if step not in STEPS:
        raise ValueError(f"step must be one of {', '.join(STEPS)}, got {step!r}")
    child = copy.deepcopy(actor)
    if target <= eps:
        return child  # d(0) = 0 is already within the band
    if sens is None:
        sens = sensitivity(actor, states)
    theta = parameters_to_vector(actor.parameters()).detach()
    with torch.no_grad():
        center_actions = actor(states)
    if not (torch.isfinite(theta).all() and torch.isfinite(center_actions).all()):
        raise RuntimeError("BRP needs a finite center: its parameters or its actions on BRP's states are not "
                           "finite, so the training that made it diverged")

    def d(direction, r):
        with torch.no_grad():
            vector_to_parameters(theta + r * direction, child.parameters())
            return metric(child(states), center_actions).item()

    def search(direction):
        """The divergence at the last scale tried: within the band, or the budget ran out (then it
        may be NaN or inf)."""
        # Bracket: lo with d < target, hi with d > target. d is about linear in small r, so the
        # first guess is rescaled once before doubling or halving.
        r, evals = 1.0, 1
        dr = d(direction, r)
        if 0 < dr < math.inf:
            r = r * target / dr
            dr, evals = d(direction, r), evals + 1
        lo = hi = None
        while not abs(dr - target) <= eps:
            if dr < target:  # False for NaN and inf: an overflowing scale is too large
                lo = r
            else:
                hi = r
            if lo is not None and hi is not None:
                r = 0.5 * (lo + hi)
            elif lo is not None:
                r = 2.0 * r
            else:
                r = 0.5 * r
            # Only a scale doubled past 1e10 gives up early (d saturates below the target); once
            # hi is known, the band lies below it at any scale.
            if evals >= max_evals or (hi is None and r > 1e10):
                break
            dr, evals = d(direction, r), evals + 1
        return dr

    scale = step_scale(sens, step, len(states))
    for _ in range(directions):
        z = torch.randn(theta.shape, generator=generator, dtype=theta.dtype).to(theta.device)
        direction = z * scale
        if not torch.isfinite(direction).all():
            why = ("1 / Sens overflows float32 on parameters of tiny sensitivity; the bounded \"authors\" step "
                   "does not" if step == "literal" else "the center's sensitivities are not finite")
            raise RuntimeError(f"BRP's {step} step is not finite for some parameters: {why}")
        dr = search(direction)
        if abs(dr - target) <= eps:
            return child
    raise RuntimeError(f"BRP could not reach divergence {target:.4g} +- {eps:.1g} along {directions} random "
                       f"directions of {max_evals} forward passes each (the last ended at {dr:.4g}); "
                       "lower the max delta")


def stratified_targets(n: int, max_delta: float, generator: torch.Generator = None,
                       floor: float = 0.01) -> list:
    """n targets ~ U[0, max_delta], one per equal bin, shuffled, as in the authors' code.

    The authors clip targets below at 0.01; we clip only when max_delta exceeds that floor, so a
    smaller max_delta still gives a spread, and max_delta = 0 gives zeros.
    """
    bins = (torch.arange(n, dtype=torch.float64) + torch.rand(n, generator=generator, dtype=torch.float64)) / n
    targets = bins * max_delta
    if max_delta > floor:
        targets = targets.clamp(min=floor)
    return targets[torch.randperm(n, generator=generator)].tolist()


def brp(center: nn.Module, states: torch.Tensor, n: int, max_delta: float, *, eps: float = 5e-3,
        generator: torch.Generator = None, step: str = "authors", sens: torch.Tensor = None) -> tuple:
    """Algorithm 1: n offspring of `center` and their target divergences in [0, max_delta].
    `sens`: eq. 5 of `center` on `states`, where the caller has it already."""
    if max_delta < 0:
        raise ValueError(f"max_delta must be >= 0, got {max_delta}")
    targets = stratified_targets(n, max_delta, generator)
    if sens is None and max_delta > 0:
        sens = sensitivity(center, states)  # line 2, once for all offspring
    offspring = [perturb(center, states, t, sens, eps=eps, generator=generator, step=step) for t in targets]
    return offspring, targets


def step_stats(center: nn.Module, child: nn.Module, sens: torch.Tensor, share: float = 0.01) -> dict:
    """How an offspring's step theta~ - theta is spread: its largest |entry| (max_step), and the
    share of ||theta~ - theta||^2 on the `share` of parameters with nonzero Sens that have the least
    (low_sens_share; about `share` for a step that ignores Sens, 1 where eq. 6's literal step piles up)."""
    step = parameters_to_vector(child.parameters()).detach() - parameters_to_vector(center.parameters()).detach()
    sq, nonzero = step ** 2, sens > 0
    k = max(1, int(share * nonzero.sum().item()))
    least = sq[nonzero][sens[nonzero].argsort()[:k]]
    total = sq.sum().item()
    return {"max_step": step.abs().max().item(), "low_sens_share": least.sum().item() / total if total > 0 else float("nan")}


def rare_units(actor: nn.Module, states: torch.Tensor, share: float = 0.01) -> float:
    """The share of hidden units (pre-activations of every nn.Linear but the last) that are
    positive, i.e. fire through a ReLU, on fewer than `share` of `states`."""
    layers = [m for m in actor.modules() if isinstance(m, nn.Linear)][:-1]
    fired = []
    hooks = [m.register_forward_hook(lambda m, args, out: fired.append((out > 0).float().mean(0))) for m in layers]
    try:
        with torch.no_grad():
            actor(states)
    finally:
        for h in hooks:
            h.remove()
    rates = torch.cat(fired)
    return (rates < share).float().mean().item()
