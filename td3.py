"""TD3 (section 3.2; Fujimoto et al. 2018), the learner inside every BEL offspring.

Critic: eq. 3 with TD3's three tricks (twin critics and the smaller target Q, target networks
updated by polyak averaging, clipped noise on the target action). Actor: eq. 4, or eq. 8 (BTT,
section 4.3) when a center and a target divergence are given. Defaults are the authors' BEL
settings: lr 1e-3, the actor updated at every critic step, polyak 0.005.

On the CPU, call torch.set_flush_denormal(True) before torch starts its threads, as bel.py does
(bel.set_threads): Adam's moments decay into subnormal floats, which slow the update by up to 12%.
"""
import copy
import math

import numpy as np
import torch
from torch import nn

from btt import btt_actor_loss, divergence


def mlp(sizes):
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class Actor(nn.Module):
    """Deterministic policy: a ReLU MLP, tanh output scaled to [action_low, action_high]."""

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden=(256, 256)):
        super().__init__()
        self.net = nn.Sequential(mlp([obs_dim, *hidden, act_dim]), nn.Tanh())
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("scale", (high - low) / 2)
        self.register_buffer("offset", (high + low) / 2)

    def forward(self, obs):
        return self.offset + self.scale * self.net(obs)


class Critic(nn.Module):
    """Twin Q-networks Q1, Q2 (ReLU MLPs on [s, a]) held as one stack of weights.

    Both heads run as one batched matmul per layer; forward returns [2, batch, 1].
    `heads=slice(0, 1)` evaluates Q1 alone, as the actor loss needs. Initialised like nn.Linear.
    """

    def __init__(self, obs_dim, act_dim, hidden=(256, 256), n_heads=2):
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(n_heads, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n_heads, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs, action, heads=slice(None)):
        x = torch.cat([obs, action], -1)
        x = x.expand(self.weights[0][heads].shape[0], *x.shape)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b[heads], x, w[heads])
            if i < len(self.weights) - 1:
                x = torch.relu(x)
        return x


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

    def sample(self, batch_size, generator=None):
        """(obs, action, reward, next_obs, terminated), uniformly with replacement."""
        device = generator.device if generator is not None else self.data.device
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=device).to(self.data.device)
        return torch.split(self.data[idx], self.columns, dim=-1)


class TD3:
    """One learner: actor, twin critic and their targets. `train` runs n gradient steps."""

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden=(256, 256), *, lr=1e-3,
                 gamma=0.99, tau=0.005, policy_noise=0.2, noise_clip=0.5, policy_delay=1,
                 batch_size=256, alpha=1.0, sigma=0.1, device="cpu"):
        self.lr, self.gamma, self.tau, self.batch_size = lr, gamma, tau, batch_size
        self.policy_noise, self.noise_clip, self.policy_delay = policy_noise, noise_clip, policy_delay
        self.alpha, self.sigma, self.device = alpha, sigma, device
        self.critic = Critic(obs_dim, act_dim, hidden).to(device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.set_actor(Actor(obs_dim, act_dim, action_low, action_high, hidden))
        self.n_updates = 0

    def set_actor(self, actor):
        """A new actor (a BRP offspring): its own fresh Adam, and its target reset to a copy of it."""
        self.actor = actor.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.lr, fused=True)

    def train(self, buffer, n_steps, center=None, btt_target=None, generator=None):
        """n_steps TD3 updates on minibatches from `buffer`; the actor loss is eq. 8 given a center.

        Returns the mean critic and actor losses, and with a center the mean divergence to it.
        """
        btt = center is not None and btt_target is not None
        scale, low, high = self.actor.scale, self.actor.offset - self.actor.scale, self.actor.offset + self.actor.scale
        critic_params = list(self.critic.parameters())
        target_params = list(self.actor_target.parameters()) + list(self.critic_target.parameters())
        online_params = list(self.actor.parameters()) + critic_params
        sums = torch.zeros(3, device=self.device)
        n_actor = 0
        for _ in range(n_steps):
            obs, action, reward, next_obs, terminated = buffer.sample(self.batch_size, generator)

            # Critic, eq. 3: y = r + gamma (1 - terminated) min_j Q'_j(s', clip(pi'(s') + noise)).
            with torch.no_grad():
                noise = torch.randn(action.shape, generator=generator, device=self.device)
                noise = (noise * self.policy_noise).clamp(-self.noise_clip, self.noise_clip) * scale
                next_action = torch.clamp(self.actor_target(next_obs) + noise, low, high)
                target_q = self.critic_target(next_obs, next_action).amin(0)
                y = reward + self.gamma * (1 - terminated) * target_q
            critic_loss = (self.critic(obs, action) - y).pow(2).mean((1, 2)).sum()
            self.critic_opt.zero_grad(set_to_none=True)
            critic_loss.backward()
            self.critic_opt.step()
            sums[0] += critic_loss.detach()
            self.n_updates += 1
            if self.n_updates % self.policy_delay:
                continue

            # Actor, eq. 4 or eq. 8. Critic weights need no gradient here, only the action does.
            for p in critic_params:
                p.requires_grad_(False)
            pi = self.actor(obs)
            q1 = self.critic(obs, pi, heads=slice(0, 1))
            if btt:
                with torch.no_grad():
                    center_actions = center(obs)
                actor_loss = btt_actor_loss(q1, pi, center_actions, btt_target, self.sigma, self.alpha)
                sums[2] += divergence(pi.detach(), center_actions)
            else:
                actor_loss = -q1.mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            for p in critic_params:
                p.requires_grad_(True)
            sums[1] += actor_loss.detach()
            n_actor += 1

            torch._foreach_lerp_(target_params, online_params, self.tau)  # polyak: p' += tau (p - p')
        means = (sums / torch.tensor([max(n_steps, 1), max(n_actor, 1), max(n_actor, 1)], device=self.device)).tolist()
        stats = {"critic_loss": means[0], "actor_loss": means[1]}
        if btt:
            stats["divergence"] = means[2]
        return stats


def main(argv=None):
    """python td3.py --env HalfCheetah-v4: the TD3 baseline with Fujimoto's published defaults.

    Writes the same run folder as bel.py (config.json, eval.csv, center.pt: the evaluated actor).
    """
    import argparse
    import os
    import sys
    import time

    import bel  # the run plumbing (env checks, evaluation, files); bel imports this module's classes

    p = argparse.ArgumentParser(description="TD3 baseline (Fujimoto et al. 2018, published defaults)",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)

    def usage_error(message):
        raise bel.UsageError(f"{message} (see python td3.py --help)")

    p.error = usage_error
    p.add_argument("--env", default="HalfCheetah-v4")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--total-steps", type=int, default=1_000_000)
    p.add_argument("--start-steps", type=int, default=25_000, help="uniformly random steps before training")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--expl-noise", type=float, default=0.1, help="exploration noise std, in half action ranges")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", type=bel.positive_ints, default=(256, 256))
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--policy-delay", type=int, default=2)
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default="runs")
    try:
        args = p.parse_args(argv)
        for name in ("total_steps", "eval_every", "eval_episodes", "batch_size", "policy_delay"):
            if getattr(args, name) < 1:
                raise bel.UsageError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
        if args.start_steps < 1 or args.expl_noise < 0 or args.lr <= 0:
            raise bel.UsageError("--start-steps must be >= 1, --expl-noise >= 0 and --lr > 0")
        env, eval_env = (bel.make_env(args.env, args.max_episode_steps) for _ in range(2))
    except bel.UsageError as e:
        print(f"td3.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    bel.set_threads(args.threads or torch.get_num_threads())
    env_seed, eval_seed, init_seed, train_seed = bel.stream_seeds(args.seed, 0)
    torch.manual_seed(init_seed)
    gen = torch.Generator().manual_seed(train_seed)  # random start actions, exploration, minibatches
    space = env.action_space
    obs_dim, act_dim = env.observation_space.shape[0], space.shape[0]
    agent = TD3(obs_dim, act_dim, space.low, space.high, args.hidden, lr=args.lr, policy_delay=args.policy_delay,
                batch_size=args.batch_size)
    buffer = ReplayBuffer(obs_dim, act_dim, min(args.total_steps, 1_000_000))
    run_dir = bel.make_run_dir(args.out, args.env, "td3", args.seed)
    bel.write_config(run_dir, args, "td3", env, threads_used=torch.get_num_threads())
    log = bel.CsvLog(os.path.join(run_dir, "eval.csv"), bel.EVAL_HEADER)
    print(f"td3 on {args.env}, {args.total_steps} env steps -> {run_dir}", flush=True)

    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    obs, _ = env.reset(seed=env_seed)
    eval_env.reset(seed=eval_seed)
    start, train_seconds = time.time(), 0.0
    for t in range(args.total_steps):
        if t < args.start_steps:
            action = low + (high - low) * torch.rand(act_dim, generator=gen)
        else:
            with torch.no_grad():
                action = agent.actor(torch.as_tensor(obs, dtype=torch.float32))
            noise = torch.randn(act_dim, generator=gen) * args.expl_noise * agent.actor.scale
            action = torch.clamp(action + noise, low, high)
        next_obs, reward, terminated, truncated, _ = env.step(action.numpy())
        buffer.add(obs, action, reward, next_obs, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
        if t >= args.start_steps:
            t0 = time.perf_counter()
            agent.train(buffer, 1, generator=gen)
            train_seconds += time.perf_counter() - t0
        if (t + 1) % args.eval_every == 0 or t + 1 == args.total_steps:
            mean, std = bel.evaluate(eval_env, agent.actor, args.eval_episodes)
            log.write(steps=t + 1, generation=0, updates=agent.n_updates, wall_time=f"{time.time() - start:.2f}",
                      update_time=f"{train_seconds:.2f}", return_mean=f"{mean:.6f}", return_std=f"{std:.6f}")
            bel.save_atomic(agent.actor.state_dict(), os.path.join(run_dir, "center.pt"))
            rate = (t + 1) / (time.time() - start)
            print(f"steps {t + 1}/{args.total_steps} ({100 * (t + 1) / args.total_steps:5.1f}%) | eval {mean:.1f} | "
                  f"{rate:.1f} steps/s | ETA {bel.format_time((args.total_steps - t - 1) / rate)}", flush=True)
    log.close()
    print(f"done in {bel.format_time(time.time() - start)}: {run_dir}", flush=True)
    return run_dir


if __name__ == "__main__":
    main()
