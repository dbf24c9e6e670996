"""TD3 (section 3.2; Fujimoto et al. 2018) for a population: n learners trained as one program.

Each of the n members is exactly one TD3 learner: its own actor, twin critics, target networks,
Adam moments, minibatch and target-policy noise. The only thing to learn beyond section 3.2 is the
member dimension: every weight is stacked as [members, fan_in, fan_out], so one batched matmul
(`baddbmm`) per layer runs all members, one Adam steps them all, and the loss is the sum of the
members' losses. Member i's parameters enter member i's loss alone, so each member gets exactly
its own gradient, and Adam is elementwise: n members update as n separate learners would.
n = 1 is plain TD3.

Critic: eq. 3 with TD3's three tricks (twin critics and the smaller target Q, target networks
that lag the critics by polyak averaging, clipped noise on the target action). Actor: eq. 4, or
the per-member loss the caller passes (BEL passes eq. 8, `btt.btt_loss`). Defaults are the
authors' BEL settings: lr 1e-3, polyak 0.005, target-policy noise 0.2 clipped at 0.5 in action
units, and the actor and targets updated at every critic step (policy_delay=1), as their code has
it. Fujimoto's TD3 updates them every second step and scales the two noises by max_action;
td3_baseline.py (the TD3 baseline) passes his settings.

This file needs only torch and numpy: copy it alone, and `TD3(obs_dim, act_dim, low, high)` is one
plain TD3 learner.

On the CPU, call torch.set_flush_denormal(True) before torch starts its threads, as bel.py does
(plumbing.set_threads): Adam's moments decay into subnormal floats, which slow the update by up to 12%.

`matmul="bf16"` runs the hidden layers' matmuls of `train` (forward and backward: online and target
networks) in bf16 with fp32 sums, by autocast: faster on CPUs with bf16 matrix units (amx_bf16,
avx512_bf16), the same rounding but far slower elsewhere (a tenth of fp32's speed on an AVX2 CPU).
Weights, Adam's moments, the learner's output layers, targets and losses stay fp32; a caller's plain
nn.Linear modules (eq. 8's center) run wholly in bf16. On CUDA it means TF32 in every layer.
"""
import contextlib
import copy
import math

import numpy as np
import torch
from torch import nn


def bounds(action_low, action_high, device="cpu"):
    """The action bounds as float32 tensors: low, high, and the half range (scale) and midpoint
    (offset) that map tanh's [-1, 1] onto them."""
    low = torch.as_tensor(action_low, dtype=torch.float32, device=device)
    high = torch.as_tensor(action_high, dtype=torch.float32, device=device)
    return low, high, (high - low) / 2, (high + low) / 2


class Actor(nn.Module):
    """One deterministic policy: a ReLU MLP of nn.Linear layers, tanh output scaled to
    [action_low, action_high]. BRP, BTT and recombination work on these; see TD3.get_actor."""

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden=(256, 256)):
        super().__init__()
        sizes = [obs_dim, *hidden, act_dim]
        layers = []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
        self.net = nn.Sequential(nn.Sequential(*layers[:-1]), nn.Tanh())
        _, _, scale, offset = bounds(action_low, action_high)
        self.register_buffer("scale", scale)
        self.register_buffer("offset", offset)

    def forward(self, obs):
        return self.offset + self.scale * self.net(obs)


class MLPs(nn.Module):
    """k ReLU MLPs of one shape, as stacked weights [k, fan_in, fan_out] and biases [k, 1, fan_out].

    forward(x [k, batch, fan_in]) runs all k with one batched matmul per layer; `rows` (a slice)
    runs only those. Each copy is initialised like nn.Linear, U(+-1/sqrt(fan_in)).
    """

    def __init__(self, k, sizes):
        super().__init__()
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(k, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(k, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x, rows=None):
        layers = list(zip(self.weights, self.biases))
        if rows is not None:  # only then: the backward of a slice writes a full-size zero gradient
            layers = [(w[rows], b[rows]) for w, b in layers]
        for w, b in layers[:-1]:
            x = torch.relu_(torch.baddbmm(b, x, w))  # in place: baddbmm's backward does not need its output
        w, b = layers[-1]
        # The output layer in fp32 even under --matmul bf16: a TD error of 1 is below bf16's spacing of Q
        # (2 at Q = 500), and this layer's cost is nothing beside the hidden ones.
        with torch.autocast(x.device.type, enabled=False):
            return torch.baddbmm(b, x.float(), w)


def transition_rows(obs, action, reward, next_obs, terminated):
    """Transitions as ReplayBuffer rows [s, a, r, s', terminated], one per step."""
    columns = [np.asarray(obs, np.float32), np.asarray(action, np.float32),
               np.asarray(reward, np.float32).reshape(-1, 1), np.asarray(next_obs, np.float32),
               np.asarray(terminated, np.float32).reshape(-1, 1)]
    return torch.from_numpy(np.concatenate([c.reshape(len(c), -1) for c in columns], axis=1))


class ReplayBuffer:
    """A ring buffer of transitions (s, a, r, s', terminated) in one tensor, one row each.

    One row gather per minibatch instead of five. `terminated` is 1 only for a true terminal
    state; a time-limit truncation is stored as 0, so the target bootstraps through it.
    """

    def __init__(self, obs_dim, act_dim, capacity, device="cpu"):
        self.capacity, self.size, self.ptr = int(capacity), 0, 0
        self.columns = [obs_dim, act_dim, 1, obs_dim, 1]
        self.data = torch.zeros(self.capacity, sum(self.columns), device=device)

    def add(self, obs, action, reward, next_obs, terminated):
        self.extend(transition_rows([obs], [action], [reward], [next_obs], [terminated]))

    def extend(self, rows):
        """Append rows made by `transition_rows`, oldest first, overwriting the oldest when full."""
        for start in range(0, len(rows), self.capacity):
            chunk = rows[start:start + self.capacity]
            idx = (self.ptr + torch.arange(len(chunk))) % self.capacity
            self.data[idx.to(self.data.device)] = chunk.to(self.data.device)
            self.ptr = (self.ptr + len(chunk)) % self.capacity
            self.size = min(self.size + len(chunk), self.capacity)

    def sample(self, shape, generator=None):
        """(obs, action, reward, next_obs, terminated), uniformly with replacement; `shape` is the
        batch size or, for n members' minibatches, (n, batch size)."""
        device = generator.device if generator is not None else self.data.device
        shape = shape if isinstance(shape, tuple) else (shape,)
        idx = torch.randint(0, self.size, shape, generator=generator, device=device).to(self.data.device)
        rows = self.data.index_select(0, idx.flatten()).view(*shape, -1)  # faster than data[idx]
        return torch.split(rows, self.columns, dim=-1)


MATMULS = ("fp32", "bf16")


@contextlib.contextmanager
def matmul_precision(matmul, device="cpu"):
    """The matmuls inside this block on bf16 copies with fp32 sums (CPU) or in TF32 (CUDA), if `matmul`
    is "bf16". On the CPU the learner's output layers stay fp32 (MLPs.forward), and so do the weights
    and Adam; the hidden layers' outputs and gradients come out of the matmuls in bf16. Nothing
    outside the block changes."""
    if matmul == "fp32":
        yield
    elif torch.device(device).type == "cuda":
        before = torch.backends.cuda.matmul.fp32_precision
        torch.backends.cuda.matmul.fp32_precision = "tf32"
        try:
            yield
        finally:
            torch.backends.cuda.matmul.fp32_precision = before
    else:
        # Autocast, not oneDNN's fp32-precision flag: the flag rounds only on AMX CPUs (on an AVX-512-bf16
        # EPYC it is exact fp32), autocast on all. No cast cache: the optimizer changes the weights in place.
        with torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False):
            yield


def linears(actor):
    return [m for m in actor.modules() if isinstance(m, nn.Linear)]


class TD3:
    """n TD3 learners (members) of one shape. `train` runs n_steps gradient steps of every member.

    actor:  MLPs with n rows; row i is member i's policy.
    critic: MLPs with 2n rows, heads first: row i is member i's Q1, row n + i its Q2.
    """

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden=(256, 256), *, n=1, lr=1e-3,
                 gamma=0.99, tau=0.005, policy_noise=0.2, noise_clip=0.5, policy_delay=1,
                 batch_size=256, matmul="fp32", device="cpu"):
        if matmul not in MATMULS:
            raise ValueError(f"matmul must be one of {MATMULS}, got {matmul!r}")
        self.matmul = matmul
        self.n, self.obs_dim, self.act_dim, self.hidden = n, obs_dim, act_dim, tuple(hidden)
        self.lr, self.gamma, self.tau, self.batch_size, self.device = lr, gamma, tau, batch_size, device
        # Target-policy noise std and clip in action units: numbers, or one per action dimension.
        self.policy_noise = torch.as_tensor(policy_noise, dtype=torch.float32, device=device)
        self.noise_clip = torch.as_tensor(noise_clip, dtype=torch.float32, device=device)
        self.policy_delay = policy_delay
        self.action_low, self.action_high = np.asarray(action_low), np.asarray(action_high)
        self.low, self.high, self.scale, self.offset = bounds(action_low, action_high, device)
        self.actor = MLPs(n, [obs_dim, *hidden, act_dim]).to(device)
        self.critic = MLPs(2 * n, [obs_dim + act_dim, *hidden, 1]).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.online = list(self.actor.parameters()) + list(self.critic.parameters())
        self.targets = list(self.actor_target.parameters()) + list(self.critic_target.parameters())
        self.n_updates = 0

    def pi(self, actor, obs):
        """The members' actions [n, batch, act_dim] on their states obs [n, batch, obs_dim]."""
        return self.offset + self.scale * torch.tanh(actor(obs))

    def q(self, critic, obs, action):
        """Both heads of every member's twin critic: [2, n, batch, 1]."""
        x = torch.cat([obs, action], -1)
        return critic(x.repeat(2, 1, 1)).unflatten(0, (2, self.n))

    def act(self, obs):
        """Every member's action for one observation, without noise: [n, act_dim]."""
        with torch.no_grad():
            obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
            return self.pi(self.actor, obs.expand(self.n, 1, -1))[:, 0]

    def get_actor(self, i):
        """Member i's policy as a plain Actor on the CPU, an exact copy of its weights."""
        actor = Actor(self.obs_dim, self.act_dim, self.action_low, self.action_high, self.hidden)
        with torch.no_grad():
            for linear, w, b in zip(linears(actor), self.actor.weights, self.actor.biases):
                linear.weight.copy_(w[i].T)
                linear.bias.copy_(b[i, 0])
        return actor

    def set_actors(self, actors):
        """New policies for all n members (BRP offspring), copied exactly. As in the authors' code,
        each gets a fresh Adam and its target actor is reset to a copy of it; critics stay."""
        with torch.no_grad():
            for i, actor in enumerate(actors):
                for linear, w, b in zip(linears(actor), self.actor.weights, self.actor.biases):
                    w[i].copy_(linear.weight.T)
                    b[i, 0].copy_(linear.bias)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.lr, fused=True)

    def target(self, reward, next_obs, terminated, noise):
        """Eq. 3's target y = r + gamma (1 - terminated) min_j Q'_j(s', clip(pi'(s') + noise)), [n, batch, 1],
        with noise ~ N(0, 1) [n, batch, act_dim] scaled and clipped here (TD3's target-policy smoothing)."""
        with torch.no_grad():
            noise = torch.clamp(noise * self.policy_noise, -self.noise_clip, self.noise_clip)
            next_action = torch.clamp(self.pi(self.actor_target, next_obs) + noise, self.low, self.high)
            return reward + self.gamma * (1 - terminated) * self.q(self.critic_target, next_obs, next_action).amin(0)

    def update(self, batch, noise, actor_loss=None):
        """One TD3 step of every member: batch = (s, a, r, s', terminated), each [n, batch, ...],
        noise ~ N(0, 1) [n, batch, act_dim] for the target action. Returns the members' critic and
        actor losses, [n] each (the actor's None on a delayed step)."""
        obs, action, reward, next_obs, terminated = batch
        y = self.target(reward, next_obs, terminated, noise)
        critic_loss = (self.q(self.critic, obs, action) - y).pow(2).mean((2, 3)).sum(0)  # MSE of Q1 + Q2
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self.critic_opt.step()
        self.n_updates += 1
        if self.n_updates % self.policy_delay:
            return critic_loss.detach(), None

        # Actor, eq. 4 (or the caller's): Q1 of each member's own critic. Only the action needs a gradient.
        self.critic.requires_grad_(False)
        pi = self.pi(self.actor, obs)
        q1 = self.critic(torch.cat([obs, pi], -1), rows=slice(0, self.n))
        loss = -q1.mean((1, 2)) if actor_loss is None else actor_loss(q1, pi, obs)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        torch._foreach_lerp_(self.targets, self.online, self.tau)  # polyak: p' += tau (p - p')
        return critic_loss.detach(), loss.detach()

    def train(self, buffer, n_steps, actor_loss=None, generator=None, progress=None):
        """n_steps TD3 steps of every member, each on its own minibatch from `buffer`.

        actor_loss(q1, pi, obs) -> [n], the members' actor losses (default eq. 4: -mean Q1), on
        q1 [n, batch, 1], pi and obs [n, batch, ...]. progress(k), if given, is called after step
        k. Nothing here waits for the device. Returns each member's mean losses, lists of n floats.
        """
        sums = torch.zeros(2, self.n, device=self.device)
        n_actor = 0
        with matmul_precision(self.matmul, self.device):
            for step in range(1, n_steps + 1):
                batch = buffer.sample((self.n, self.batch_size), generator)
                noise = torch.randn(batch[1].shape, generator=generator, device=self.device)
                critic_loss, loss = self.update(batch, noise, actor_loss)
                sums[0] += critic_loss
                if loss is not None:
                    sums[1] += loss
                    n_actor += 1
                if progress is not None:
                    progress(step)
        means = (sums / torch.tensor([[max(n_steps, 1)], [max(n_actor, 1)]], device=self.device)).tolist()
        return {"critic_loss": means[0], "actor_loss": means[1]}

    def state_dict(self):
        """Everything needed to continue exactly (the caller keeps its random generator)."""
        return {**{k: copy.deepcopy(getattr(self, k).state_dict()) for k in self.NETS}, "n_updates": self.n_updates}

    def load_state_dict(self, state):
        for k in self.NETS:
            getattr(self, k).load_state_dict(state[k])
        self.n_updates = state["n_updates"]

    NETS = ("actor", "actor_target", "critic", "critic_target", "actor_opt", "critic_opt")
