"""Tests of BEL (Chen & He, CoRL 2022), each property of the paper against an independent computation.

Components, in the paper's order (brute force, hand formulas, closed forms):
td3.py        TD3 critic target, the population = n plain learners, replay buffer  section 3.2
brp.py        eq. 5 (sensitivity), eq. 6/7 and Algorithm 1 (perturb, brp)      section 4.2
btt.py        eq. 8 (behaviour potential well)                                 section 4.3
recombine.py  rank weights, linear recombination, eq. 9 distillation           sections 4.1, 5.2
delayed_env   DelayedHalfCheetah: reward released every 20 steps               section 5.2
and that each of them copies out alone.

End to end (bel.py, td3_baseline.py, plot.py, bench.py): run files, reproducibility, progress, Ctrl-C,
checkpoints and exact resume, bad input.
"""
import argparse
import collections
import contextlib
import copy
import csv
import errno
import functools
import glob
import importlib.util
import io
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import types
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn
from torch.nn.utils import parameters_to_vector

import bel
import brp
import btt
import delayed_env
import recombine
import td3
import td3_baseline
import plumbing
from td3 import Actor

plumbing.set_threads(torch.get_num_threads())  # as bel.py and td3.py do first: in-process runs below flush subnormals too


# ----------------------------------------------------------------------------------------------
# Helpers (independent reference computations)
# ----------------------------------------------------------------------------------------------

def random_mlp(seed, depth, activation, final_tanh, in_dim=5, out_dim=3, dtype=torch.float64,
               no_bias_layer=False):
    """A small nn.Sequential MLP with random hidden widths, seeded."""
    gen = torch.Generator().manual_seed(seed)
    widths = [in_dim] + [int(torch.randint(2, 9, (1,), generator=gen)) for _ in range(depth)] + [out_dim]
    torch.manual_seed(seed)
    layers = []
    for j, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(fan_in, fan_out, bias=not (no_bias_layer and j == 0)))
        if j < len(widths) - 2:
            layers.append(activation())
    if final_tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers).to(dtype)


def td3_actor(seed, obs_dim=17, act_dim=6, hidden=(64, 64), low=-1.0, high=1.0):
    torch.manual_seed(seed)
    return td3.Actor(obs_dim, act_dim, np.full(act_dim, low), np.full(act_dim, high), hidden)


def brute_force_sensitivity(actor, states):
    """Eq. 5 by brute force: one autograd.grad per sample i and output k."""
    params = list(actor.parameters())
    n_out = actor(states[:1]).shape[-1]
    total = torch.zeros(sum(p.numel() for p in params), dtype=torch.float64)
    for k in range(n_out):
        acc = torch.zeros_like(total)
        for i in range(states.shape[0]):
            out = actor(states[i:i + 1])[0, k]
            grads = torch.autograd.grad(out, params, allow_unused=True)
            acc += torch.cat([(torch.zeros_like(p) if g is None else g).flatten()
                              for g, p in zip(grads, params)]).abs().double()
        total += acc ** 2
    return total.sqrt()


def eq7_loop(a, b):
    """Eq. 7 with an explicit Python loop over states and action dimensions."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    total, count = 0.0, 0
    for i in range(a.shape[0]):
        for k in range(a.shape[1]):
            total += (a[i, k] - b[i, k]) ** 2
            count += 1
    return math.sqrt(total / count)


def eq7_numpy(actor_a, actor_b, states):
    """Eq. 7 on two policies' actions, computed in float64 numpy."""
    with torch.no_grad():
        a = actor_a(states).double().numpy()
        b = actor_b(states).double().numpy()
    return float(np.sqrt(np.mean((a - b) ** 2)))


def flat(module):
    return parameters_to_vector(module.parameters()).detach().clone()


def assert_unchanged(module, snapshot):
    for (name, v), (name0, v0) in zip(module.state_dict().items(), snapshot.items()):
        assert name == name0 and torch.equal(v, v0), f"{name} changed"


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def hand_rank_weights(n):
    raw = [math.log((n + 1) / i) for i in range(1, n + 1)]
    return [r / sum(raw) for r in raw]


# ----------------------------------------------------------------------------------------------
# TD3 (section 3.2)
# ----------------------------------------------------------------------------------------------

OBS, ACT = 3, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([1.0, 3.0])


def row_mlp(mlps, row, x):
    """Row `row` of a td3.MLPs evaluated layer by layer with F.linear, independent of the batched forward."""
    n = len(mlps.weights)
    for j, (w, b) in enumerate(zip(mlps.weights, mlps.biases)):
        x = nn.functional.linear(x, w[row].T, b[row, 0])
        if j < n - 1:
            x = torch.relu(x)
    return x


def q_head(agent, critic, h, obs, action, member=0):
    """Head h (0: Q1, 1: Q2) of a member's twin critic: row h * n + member."""
    return row_mlp(critic, h * agent.n + member, torch.cat([obs, action], -1))


def policy(agent, actor, obs, member=0):
    low, high = torch.as_tensor(LOW).float(), torch.as_tensor(HIGH).float()
    return (high + low) / 2 + (high - low) / 2 * torch.tanh(row_mlp(actor, member, obs))


def fill_buffer(transitions, capacity=16):
    buf = td3.ReplayBuffer(OBS, ACT, capacity)
    for t in transitions:
        buf.add(*t)
    return buf


def make_transitions(terminated, seed):
    rng = np.random.default_rng(seed)
    return [(rng.normal(size=OBS), rng.uniform(LOW, HIGH), float(rng.normal()), rng.normal(size=OBS), term)
            for term in terminated]


def hand_critic_loss(agent, transitions, gen, std, clip, *, batch_size=12, variant=None, clip_noise=True,
                     clip_action=True, mask_terminal=True):
    """Critic loss of eq. 3 with TD3's tricks, by hand, reproducing the draws of one train step;
    target-policy noise std and clip in action units (numbers or one per action dimension)."""
    g = torch.Generator().set_state(gen.get_state())
    B = batch_size
    idx = torch.randint(0, len(transitions), (1, B), generator=g)[0]
    noise = torch.randn((1, B, ACT), generator=g)[0]
    rows = [transitions[i] for i in idx.tolist()]
    s = torch.tensor(np.array([r[0] for r in rows]), dtype=torch.float32)
    a = torch.tensor(np.array([r[1] for r in rows]), dtype=torch.float32)
    rew = torch.tensor([[r[2]] for r in rows], dtype=torch.float32)
    s2 = torch.tensor(np.array([r[3] for r in rows]), dtype=torch.float32)
    done = torch.tensor([[float(r[4])] for r in rows], dtype=torch.float32)
    low, high = torch.tensor(LOW, dtype=torch.float32), torch.tensor(HIGH, dtype=torch.float32)
    std, clip = torch.tensor(std, dtype=torch.float32), torch.tensor(clip, dtype=torch.float32)
    with torch.no_grad():
        eps = noise * std
        if clip_noise:
            eps = torch.max(torch.min(eps, clip), -clip)
        a2 = policy(agent, agent.actor_target, s2) + eps
        if clip_action:
            a2 = torch.max(torch.min(a2, high), low)
        q1 = q_head(agent, agent.critic_target, 0, s2, a2)
        q2 = q_head(agent, agent.critic_target, 1, s2, a2)
        q_next = {None: torch.min(q1, q2), "q1": q1, "q2": q2, "max": torch.max(q1, q2)}[variant]
        y = rew + GAMMA * ((1 - done) if mask_terminal else 1.0) * q_next
        return float(sum(((q_head(agent, agent.critic, h, s, a) - y) ** 2).mean() for h in range(2)))


GAMMA, TAU = 0.9, 0.1  # the hand computations use these, never the learner's own attributes


def make_agent(seed, policy_noise, noise_clip=0.5, batch_size=12):
    torch.manual_seed(seed)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, hidden=(8, 8), lr=1e-3, gamma=GAMMA, tau=TAU,
                    policy_noise=policy_noise, noise_clip=noise_clip, batch_size=batch_size)
    with torch.no_grad():  # push the target policy near its bounds so that a' must be clipped
        agent.actor_target.biases[-1][0, 0].copy_(torch.tensor([2.0, -2.0]))
    return agent


# Target-policy noise (std, clip) in action units on bounds [-1, 1] x [0, 3] (half ranges 1, 1.5):
# BEL's, absolute as in the authors' code, and Fujimoto's, 0.2 and 0.5 times max_action per dimension.
NOISES = [(0.0, 0.5), (0.2, 0.5), (10.0, 0.5), ([0.2, 0.3], [0.5, 0.75])]


@pytest.mark.parametrize("terminated", [[0, 0, 0, 0, 0], [1, 1, 1, 1, 1], [0, 1, 0, 1, 1]],
                         ids=["bootstrap", "terminal", "mixed"])
@pytest.mark.parametrize("policy_noise, noise_clip", NOISES, ids=["none", "bel", "large", "fujimoto"])
def test_td3_critic_target(terminated, policy_noise, noise_clip):
    """Eq. 3 + TD3: y = r + gamma (1 - term) min_j Q'_j(s', clip(pi'(s') + clip(std * noise, +-c), low, high)),
    std and c in action units, on action bounds that are not +-1."""
    agent = make_agent(0, policy_noise, noise_clip)
    transitions = make_transitions(terminated, 1)
    buf = fill_buffer(transitions)
    gen = torch.Generator().manual_seed(2)
    expected = hand_critic_loss(agent, transitions, gen, policy_noise, noise_clip)
    got = agent.train(buf, 1, generator=gen)["critic_loss"][0]
    assert got == pytest.approx(expected, rel=1e-5)


def test_td3_critic_target_is_sensitive_to_each_trick():
    """Eq. 3 + TD3 tricks: the hand target differs from variants without min, clips or terminal mask."""
    agent = make_agent(0, 10.0, noise_clip=0.1, batch_size=32)
    noise = (10.0, 0.1)
    transitions = make_transitions([0, 1, 0, 1, 0, 0, 0, 0], 3)
    with torch.no_grad():  # shift Q2' so that it is the smaller head on some next states, not all
        s2 = torch.tensor(np.array([t[3] for t in transitions]), dtype=torch.float32)
        a2 = policy(agent, agent.actor_target, s2)
        gap = q_head(agent, agent.critic_target, 0, s2, a2) - q_head(agent, agent.critic_target, 1, s2, a2)
        agent.critic_target.biases[-1][1] += gap.median()
    buf = fill_buffer(transitions)
    gen = torch.Generator().manual_seed(4)
    expected = hand_critic_loss(agent, transitions, gen, *noise, batch_size=32)
    variants = {
        "max_heads": hand_critic_loss(agent, transitions, gen, *noise, batch_size=32, variant="max"),
        "q1_only": hand_critic_loss(agent, transitions, gen, *noise, batch_size=32, variant="q1"),
        "q2_only": hand_critic_loss(agent, transitions, gen, *noise, batch_size=32, variant="q2"),
        "no_noise_clip": hand_critic_loss(agent, transitions, gen, *noise, batch_size=32, clip_noise=False),
        "no_action_clip": hand_critic_loss(agent, transitions, gen, *noise, batch_size=32, clip_action=False),
        "no_terminal_mask": hand_critic_loss(agent, transitions, gen, *noise, batch_size=32, mask_terminal=False),
    }
    got = agent.train(buf, 1, generator=gen)["critic_loss"][0]
    assert got == pytest.approx(expected, rel=1e-5)
    for name, value in variants.items():
        assert abs(value - expected) > 1e-3 * abs(expected), f"setup does not exercise {name}"
        assert got != pytest.approx(value, rel=1e-5), name


def test_td3_target_noise_is_in_action_units():
    """BEL's target-policy noise is absolute, as in the authors' code: on bounds whose half range is
    not 1, the target matches std 0.2 and clip 0.5 in action units, not times the half range."""
    agent = make_agent(0, 0.2, batch_size=64)
    transitions = make_transitions([0, 0, 1, 0, 0, 0], 5)
    gen = torch.Generator().manual_seed(6)
    absolute = hand_critic_loss(agent, transitions, gen, 0.2, 0.5, batch_size=64)
    scaled = hand_critic_loss(agent, transitions, gen, [0.2, 0.3], [0.5, 0.75], batch_size=64)  # times the half ranges 1, 1.5
    assert abs(absolute - scaled) > 1e-4 * abs(absolute)
    got = agent.train(fill_buffer(transitions), 1, generator=gen)["critic_loss"][0]
    assert got == pytest.approx(absolute, rel=1e-6) and got != pytest.approx(scaled, rel=1e-6)


def test_td3_target_networks_polyak():
    """Section 3.2 (delayed targets): after a step, theta' = (1 - tau) theta'_old + tau theta_new."""
    agent = make_agent(5, 0.2)
    buf = fill_buffer(make_transitions([0, 0, 1, 0], 6))
    old_critic_t, old_actor_t = flat(agent.critic_target), flat(agent.actor_target)
    agent.train(buf, 1, generator=torch.Generator().manual_seed(7))
    tau = TAU
    torch.testing.assert_close(flat(agent.critic_target),
                               (1 - tau) * old_critic_t + tau * flat(agent.critic), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(flat(agent.actor_target),
                               (1 - tau) * old_actor_t + tau * flat(agent.actor), rtol=1e-6, atol=1e-7)


def sequential_from_row(mlps, row):
    """Row `row` of a td3.MLPs as a plain nn.Sequential of nn.Linear layers (its own copy)."""
    layers = []
    for j, (w, b) in enumerate(zip(mlps.weights, mlps.biases)):
        linear = nn.Linear(w.shape[1], w.shape[2])
        with torch.no_grad():
            linear.weight.copy_(w[row].T)
            linear.bias.copy_(b[row, 0])
        layers += [linear, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class PlainTD3:
    """One TD3 learner of section 3.2 written plainly, for the population tests: nn.Linear layers,
    two separate critics, torch's default (not fused) Adam, polyak and eq. 8 by hand. It starts
    from the weights of member i of a td3.TD3 population; its settings are the test's, given
    here: target-policy noise `policy_noise` clipped at `noise_clip` (action units)."""

    def __init__(self, agent, i, *, lr, gamma, tau, policy_delay, policy_noise=0.2, noise_clip=0.5):
        n = agent.n
        self.policy_noise, self.noise_clip = policy_noise, noise_clip
        self.gamma, self.tau, self.policy_delay = gamma, tau, policy_delay
        self.actor, self.actor_t = (sequential_from_row(m, i) for m in (agent.actor, agent.actor_target))
        self.q = [sequential_from_row(agent.critic, h * n + i) for h in range(2)]
        self.q_t = [sequential_from_row(agent.critic_target, h * n + i) for h in range(2)]
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_opt = torch.optim.Adam([p for q in self.q for p in q.parameters()], lr=lr)
        self.low, self.high = torch.as_tensor(LOW).float(), torch.as_tensor(HIGH).float()
        self.steps = 0

    def pi(self, actor, s):
        return (self.high + self.low) / 2 + (self.high - self.low) / 2 * torch.tanh(actor(s))

    def step(self, batch, noise, center=None, target=None, sigma=0.1, alpha=1.0):
        s, a, r, s2, done = batch
        with torch.no_grad():
            eps = (noise * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
            a2 = torch.max(torch.min(self.pi(self.actor_t, s2) + eps, self.high), self.low)
            sa2 = torch.cat([s2, a2], -1)
            y = r + self.gamma * (1 - done) * torch.min(self.q_t[0](sa2), self.q_t[1](sa2))
        sa = torch.cat([s, a], -1)
        critic_loss = ((self.q[0](sa) - y) ** 2).mean() + ((self.q[1](sa) - y) ** 2).mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.steps += 1
        if self.steps % self.policy_delay:
            return
        pi = self.pi(self.actor, s)
        loss = -self.q[0](torch.cat([s, pi], -1)).mean()
        if center is not None:
            with torch.no_grad():
                c = center(s)
            d = torch.sqrt(((pi - c) ** 2).mean())
            loss = loss + alpha * (0.5 * ((d - target) / sigma) ** 2 + math.log(sigma * math.sqrt(2 * math.pi)))
        self.actor_opt.zero_grad()
        loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for net, net_t in [(self.actor, self.actor_t), *zip(self.q, self.q_t)]:
                for p, p_t in zip(net.parameters(), net_t.parameters()):
                    p_t.copy_((1 - self.tau) * p_t + self.tau * p)


def member_batch(n, batch, seed):
    """n minibatches of made-up transitions [n, batch, ...] and target noise, actions within bounds."""
    g = torch.Generator().manual_seed(seed)
    low, high = torch.tensor(LOW).float(), torch.tensor(HIGH).float()
    obs, next_obs = torch.randn(n, batch, OBS, generator=g), torch.randn(n, batch, OBS, generator=g)
    action = low + (high - low) * torch.rand(n, batch, ACT, generator=g)
    reward = torch.randn(n, batch, 1, generator=g)
    terminated = (torch.rand(n, batch, 1, generator=g) < 0.3).float()
    return (obs, action, reward, next_obs, terminated), torch.randn(n, batch, ACT, generator=g)


def assert_member_equals_plain(agent, i, plain, rtol, atol):
    n = agent.n
    pairs = [(agent.actor, i, plain.actor), (agent.actor_target, i, plain.actor_t)]
    pairs += [(agent.critic, h * n + i, plain.q[h]) for h in range(2)]
    pairs += [(agent.critic_target, h * n + i, plain.q_t[h]) for h in range(2)]
    for mlps, row, seq in pairs:
        linears = [m for m in seq if isinstance(m, nn.Linear)]
        for w, b, linear in zip(mlps.weights, mlps.biases, linears):
            torch.testing.assert_close(w[row].T, linear.weight, rtol=rtol, atol=atol)
            torch.testing.assert_close(b[row, 0], linear.bias, rtol=rtol, atol=atol)


@pytest.mark.parametrize("with_btt", [False, True], ids=["eq4", "eq8"])
@pytest.mark.parametrize("policy_delay", [1, 2])
def test_population_update_equals_separate_learners(with_btt, policy_delay):
    """n members updated as one equal n plain TD3 learners given the same minibatches and noise,
    after several steps, with eq. 4 or with each member's own eq. 8 target against one center."""
    n, steps = 3, 6
    torch.manual_seed(0)
    settings = {"lr": 1e-2, "gamma": 0.9, "tau": 0.1, "policy_delay": policy_delay}
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=n, **settings)
    plain = [PlainTD3(agent, i, **settings) for i in range(n)]
    center = td3_actor(7, OBS, ACT, (8, 8), low=LOW, high=HIGH)
    targets = [0.05, 0.3, 0.8]
    loss = btt.btt_loss(center, targets, 0.1, 1.0) if with_btt else None
    start = [p.clone() for p in agent.actor.parameters()]
    for k in range(steps):
        batch, noise = member_batch(n, 16, seed=k)
        agent.update(batch, noise, loss)
        for i, p in enumerate(plain):
            p.step([x[i] for x in batch], noise[i], *((center, targets[i]) if with_btt else ()))
    for i, p in enumerate(plain):
        assert_member_equals_plain(agent, i, p, rtol=1e-4, atol=1e-5)
        assert not torch.allclose(agent.actor.weights[0][i], start[0][i], rtol=0, atol=1e-3)  # it learned


def test_member_gradients_do_not_mix():
    """Changing member j's loss leaves every other member's update bit for bit as it was."""
    n, j = 3, 1
    agents = []
    for _ in range(2):
        torch.manual_seed(3)
        agents.append(td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=n))
    batch, noise = member_batch(n, 16, seed=5)

    def changed(q1, pi, obs):  # member j alone gets an extra term
        return -q1.mean((1, 2)) + (torch.arange(n) == j) * 5 * pi.pow(2).mean((1, 2))

    agents[0].update(batch, noise)
    agents[1].update(batch, noise, changed)
    a, b = agents
    for i in range(n):
        same = all(torch.equal(w[i], v[i]) for w, v in zip(a.actor.parameters(), b.actor.parameters()))
        assert same == (i != j), i
    assert all(torch.equal(w, v) for w, v in zip(a.critic.parameters(), b.critic.parameters()))


def test_train_reads_nothing_back_per_step(monkeypatch):
    """On a GPU, reading a tensor on the host waits for the device. Counted here on the CPU: the
    reads that would wait (item, tolist, numpy, cpu, bool, float, int) in 30 steps of eq. 8
    training are the one read of the mean losses at the end."""
    torch.manual_seed(0)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=3, batch_size=8, policy_delay=2)
    buf = fill_buffer(make_transitions([0, 1, 0, 0, 1, 0], 2))
    loss = btt.btt_loss(td3_actor(1, OBS, ACT, (8, 8), low=LOW, high=HIGH), [0.1, 0.2, 0.3], 0.1, 1.0)
    reads = []
    for name in ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__"):
        original = getattr(torch.Tensor, name)

        def counted(self, *a, _original=original, _name=name, **k):
            reads.append(_name)
            return _original(self, *a, **k)

        monkeypatch.setattr(torch.Tensor, name, counted)
    agent.train(buf, 30, loss, torch.Generator().manual_seed(0), progress=lambda k: None)
    monkeypatch.undo()
    assert reads == ["tolist"]


def test_train_gives_every_member_its_own_minibatch_and_noise():
    """TD3.train: each step, every member gets its own minibatch of buffer rows and its own target
    noise (n independent learners sharing a buffer), and new ones the next step."""
    n = 3
    torch.manual_seed(0)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=n, batch_size=8)
    transitions = make_transitions([0] * 40, 11)
    buf = fill_buffer(transitions, capacity=40)
    stored = buf.data[:, :OBS]
    seen, real_update = [], agent.update
    agent.update = lambda batch, noise, loss=None: seen.append((batch, noise)) or real_update(batch, noise, loss)
    agent.train(buf, 2, generator=torch.Generator().manual_seed(1))
    assert len(seen) == 2
    for batch, noise in seen:
        obs = batch[0]
        assert obs.shape == (n, 8, OBS) and noise.shape == (n, 8, ACT)
        assert (obs.reshape(-1, 1, OBS) == stored).all(-1).any(-1).all()  # rows of the buffer
        for i in range(n):
            for j in range(i):
                assert not torch.equal(obs[i], obs[j]) and not torch.equal(noise[i], noise[j]), (i, j)
    assert not torch.equal(seen[0][0][0], seen[1][0][0]) and not torch.equal(seen[0][1], seen[1][1])


def test_set_actors_keeps_the_critics_and_their_adam():
    """New offspring actors (the authors' generation change) leave every member's twin critics,
    their targets and the critics' Adam moments and step counts exactly as they were."""
    torch.manual_seed(0)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=3)
    for k in range(3):
        agent.update(*member_batch(3, 16, seed=k))
    critics = [flat(agent.critic), flat(agent.critic_target)]
    opt = copy.deepcopy(agent.critic_opt.state_dict())
    assert opt["state"]
    agent.set_actors([td3_actor(20 + i, OBS, ACT, (8, 8), low=LOW, high=HIGH) for i in range(3)])
    assert torch.equal(flat(agent.critic), critics[0]) and torch.equal(flat(agent.critic_target), critics[1])
    after = agent.critic_opt.state_dict()
    assert after["state"].keys() == opt["state"].keys()
    for key, state in opt["state"].items():
        assert state.keys() == after["state"][key].keys()
        assert all(torch.equal(v, after["state"][key][name]) for name, v in state.items())


def test_member_actor_round_trip_is_exact():
    """Member i out as a plain Actor and an Actor in as member i are bit-exact; putting actors in
    gives them a fresh Adam and resets their targets to copies (the authors' new offspring)."""
    torch.manual_seed(0)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=3)
    batch, noise = member_batch(3, 16, seed=1)
    agent.update(batch, noise)
    assert agent.actor_opt.state
    actors = [td3_actor(10 + i, OBS, ACT, (8, 8), low=LOW, high=HIGH) for i in range(3)]
    agent.set_actors(actors)
    assert not agent.actor_opt.state
    for i, actor in enumerate(actors):
        out = agent.get_actor(i)
        assert all(torch.equal(p, q) for p, q in zip(out.parameters(), actor.parameters()))
        s = torch.randn(5, OBS)
        torch.testing.assert_close(agent.pi(agent.actor, s.expand(3, 5, OBS))[i], actor(s), rtol=1e-5, atol=1e-6)
    assert all(torch.equal(p, q) for p, q in zip(agent.actor_target.parameters(), agent.actor.parameters()))
    stacked = [p.clone() for p in agent.actor.parameters()]
    agent.set_actors([agent.get_actor(i) for i in range(3)])
    assert all(torch.equal(p, q) for p, q in zip(agent.actor.parameters(), stacked))


def test_twin_critics_and_actors_of_every_member_by_hand():
    """The stacked layout: member i's Q1 is critic row i, its Q2 row n + i, its policy actor row i,
    each equal to the same network computed by hand; the Q1-only forward equals head 0, and `act`
    is every member's policy on one observation."""
    torch.manual_seed(0)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=3)
    g = torch.Generator().manual_seed(1)
    s, a = torch.randn(3, 9, OBS, generator=g), torch.randn(3, 9, ACT, generator=g)
    full = agent.q(agent.critic, s, a)
    assert full.shape == (2, 3, 9, 1)
    q1 = agent.critic(torch.cat([s, a], -1), rows=slice(0, 3))
    torch.testing.assert_close(q1, full[0], rtol=1e-6, atol=1e-6)
    pi = agent.pi(agent.actor, s)
    for i in range(3):
        torch.testing.assert_close(pi[i], policy(agent, agent.actor, s[i], i), rtol=1e-5, atol=1e-6)
        for h in range(2):
            torch.testing.assert_close(full[h, i], q_head(agent, agent.critic, h, s[i], a[i], i), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(full[0], full[1]) and not torch.allclose(pi[0], pi[1])
    o = torch.randn(OBS, generator=g).numpy()
    acts = agent.act(o)
    assert acts.shape == (3, ACT)
    for i in range(3):
        torch.testing.assert_close(acts[i], policy(agent, agent.actor, torch.from_numpy(o)[None], i)[0],
                                   rtol=1e-5, atol=1e-6)


def test_replay_buffer_round_trip():
    """Replay buffer D: a sampled minibatch holds exactly the stored (s, a, r, s', terminated) at uniform indices."""
    transitions = make_transitions([0, 1, 0, 0, 1, 0], 8)
    buf = fill_buffer(transitions, capacity=10)
    assert buf.size == 6
    gen = torch.Generator().manual_seed(9)
    idx = torch.randint(0, 6, (20,), generator=torch.Generator().set_state(gen.get_state())).tolist()
    obs, action, reward, next_obs, terminated = buf.sample(20, gen)
    for row, i in enumerate(idx):
        s, a, r, s2, term = transitions[i]
        np.testing.assert_allclose(obs[row].numpy(), s, rtol=1e-6)
        np.testing.assert_allclose(action[row].numpy(), a, rtol=1e-6)
        assert reward[row, 0].item() == pytest.approx(r, rel=1e-6)
        np.testing.assert_allclose(next_obs[row].numpy(), s2, rtol=1e-6)
        assert terminated[row, 0].item() == float(term)


@pytest.mark.parametrize("mode", ["add", "extend"])
def test_replay_buffer_ring_overwrite(mode):
    """Replay buffer D: when full, the oldest transitions are overwritten and only the newest remain."""
    cap, n = 4, 11
    buf = td3.ReplayBuffer(1, 1, cap)
    if mode == "add":
        for t in range(n):
            buf.add([t], [t + 0.5], float(t), [t + 1], 0)
    else:
        buf.extend(td3.transition_rows([[t] for t in range(n)], [[t + 0.5] for t in range(n)],
                                       [float(t) for t in range(n)], [[t + 1] for t in range(n)], [0] * n))
    assert buf.size == cap
    obs, action, reward, next_obs, _ = buf.sample(400, torch.Generator().manual_seed(0))
    assert set(obs[:, 0].tolist()) == set(float(t) for t in range(n - cap, n))
    torch.testing.assert_close(action, obs + 0.5)
    torch.testing.assert_close(reward, obs)
    torch.testing.assert_close(next_obs, obs + 1)


def counter_rows(start, n):
    """n ReplayBuffer rows for steps start.. start+n-1: s = t, a = t + 0.5, r = t, s' = t + 1, terminal t odd."""
    ts = list(range(start, start + n))
    return td3.transition_rows([[t] for t in ts], [[t + 0.5] for t in ts], [float(t) for t in ts],
                               [[t + 1] for t in ts], [t % 2 for t in ts])


def test_replay_buffer_is_a_ring_like_a_bounded_deque():
    """After every add and every extend (chunks smaller than the space left, straddling the end,
    exactly the capacity, larger than it), the buffer holds exactly the last `capacity` rows of a
    collections.deque(maxlen=capacity) fed the same rows, oldest at ptr; size = min(rows, capacity)
    and ptr = rows mod capacity."""
    cap = 7
    buf, ref, t = td3.ReplayBuffer(1, 1, cap), collections.deque(maxlen=cap), 0
    for op in [("add", 3), ("extend", 2), ("extend", 4), ("extend", 1), ("add", 2), ("extend", 15),
               ("extend", 7), ("extend", 6), ("add", 9), ("extend", 22)]:
        kind, n = op
        rows = counter_rows(t, n)
        if kind == "add":
            for r in rows:
                buf.add(r[0:1].numpy(), r[1:2].numpy(), r[2].item(), r[3:4].numpy(), r[4].item())
        else:
            buf.extend(rows)
        ref.extend(rows.tolist())
        t += n
        assert (buf.size, buf.ptr) == (min(t, cap), t % cap), op
        oldest_first = [(buf.ptr - buf.size + i) % cap for i in range(buf.size)]
        assert buf.data[oldest_first].tolist() == list(ref), op


@pytest.mark.parametrize("cap, n", [(10, 6), (5, 13)], ids=["partly filled", "wrapped"])
def test_replay_buffer_samples_filled_rows_uniformly(cap, n):
    """sample draws only filled rows, uniformly: a chi-square test of 20,000 draws against equal
    counts (chi-square's critical value at p = 0.001: 20.5 for 6 rows, 5 degrees of freedom; 18.5
    for 5 rows), on a partly filled buffer and on one that has wrapped."""
    buf = td3.ReplayBuffer(1, 1, cap)
    buf.extend(counter_rows(0, n))
    obs = buf.sample(20000, torch.Generator().manual_seed(3))[0][:, 0].long().tolist()
    filled = list(range(max(0, n - cap), n))
    assert set(obs) == set(filled)
    counts = np.array([obs.count(v) for v in filled])
    expected = len(obs) / len(filled)
    critical = {6: 20.515, 5: 18.467}[len(filled)]
    assert ((counts - expected) ** 2 / expected).sum() < critical


# ----------------------------------------------------------------------------------------------
# Eq. 5: sensitivity
# ----------------------------------------------------------------------------------------------

MLP_CASES = [(seed, depth, act, final_tanh)
             for seed, (depth, act, final_tanh) in enumerate(
                 [(1, nn.ReLU, False), (2, nn.ReLU, False), (3, nn.ReLU, True),
                  (1, nn.Tanh, True), (2, nn.Tanh, False), (3, nn.Tanh, True)])]


@pytest.mark.parametrize("seed,depth,act,final_tanh", MLP_CASES)
def test_sensitivity_matches_brute_force_on_random_mlps(seed, depth, act, final_tanh):
    """Eq. 5: sens = sqrt(sum_k (sum_i |d pi(s_i)_k / d theta|)^2), flat in parameters_to_vector order."""
    actor = random_mlp(seed, depth, act, final_tanh, no_bias_layer=(seed % 2 == 1))
    states = torch.randn(7, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(100 + seed))
    got = brp.sensitivity(actor, states)
    expected = brute_force_sensitivity(actor, states)
    assert got.shape == expected.shape == (sum(p.numel() for p in actor.parameters()),)
    torch.testing.assert_close(got.double(), expected, rtol=1e-10, atol=1e-12)


class _OutOfOrder(nn.Module):
    """Layers registered in another order than the forward pass applies them."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(5)
        self.second, self.first = nn.Linear(4, 3), nn.Linear(5, 4)

    def forward(self, x):
        return self.second(torch.tanh(self.first(x)))


def _td3_actor():
    torch.manual_seed(3)
    return td3.Actor(4, 3, np.array([-2.0, 0.0, -0.5]), np.array([1.0, 3.0, 0.5]), (6, 5))


@pytest.mark.parametrize("make, in_dim", [(_td3_actor, 4), (_OutOfOrder, 5)], ids=["td3_actor", "out_of_order"])
def test_sensitivity_matches_brute_force_on_other_modules(make, in_dim):
    """Eq. 5 on td3.Actor (tanh output scaled and offset by buffers) and on a module whose
    nn.Linear layers are registered out of forward order."""
    actor = make().double()
    states = torch.randn(6, in_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(brp.sensitivity(actor, states).double(),
                               brute_force_sensitivity(actor, states), rtol=1e-10, atol=1e-12)


class _ExtraParam(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 2)
        self.gain = nn.Parameter(torch.ones(2))

    def forward(self, x):
        return self.lin(x) * self.gain


@pytest.mark.parametrize("make", [
    lambda: nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.Linear(4, 2)),
    _ExtraParam,
], ids=["layernorm", "raw_parameter"])
def test_sensitivity_rejects_non_linear_parameters(make):
    """Eq. 5 via linear-layer hooks is only exact for MLPs of nn.Linear: others must raise ValueError."""
    with pytest.raises(ValueError):
        brp.sensitivity(make(), torch.randn(4, 3))


# ----------------------------------------------------------------------------------------------
# Eq. 7: divergence
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(1, 1), (5, 3), (16, 6)])
def test_divergence_matches_hand_loop(shape):
    """Eq. 7: d = sqrt(1/N sum_k E_s[(a - b)^2]), checked with an explicit loop."""
    g = torch.Generator().manual_seed(sum(shape))
    a = torch.randn(shape, dtype=torch.float64, generator=g)
    b = torch.randn(shape, dtype=torch.float64, generator=g)
    assert brp.divergence(a, b).item() == pytest.approx(eq7_loop(a, b), rel=1e-12)


def test_divergence_gradient():
    """Eq. 7 is differentiable: gradcheck against finite differences, and finite at a == b."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(6, 3, dtype=torch.float64, generator=g, requires_grad=True)
    b = torch.randn(6, 3, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(brp.divergence, (a, b))
    same = a.detach().clone().requires_grad_(True)
    brp.divergence(same, a.detach()).backward()
    assert torch.isfinite(same.grad).all()


# ----------------------------------------------------------------------------------------------
# Algorithm 1 / eq. 6: perturb and brp
# ----------------------------------------------------------------------------------------------

PERTURB_ACTORS = {
    "relu1": lambda: random_mlp(11, 1, nn.ReLU, False, dtype=torch.float32),
    "relu2": lambda: random_mlp(12, 2, nn.ReLU, False, dtype=torch.float32),
    "relu3_tanh": lambda: random_mlp(13, 3, nn.ReLU, True, dtype=torch.float32),
    "tanh2": lambda: random_mlp(14, 2, nn.Tanh, False, dtype=torch.float32),
    "tanh3_tanh": lambda: random_mlp(15, 3, nn.Tanh, True, dtype=torch.float32),
    "td3_actor_a": lambda: td3_actor(16),
    "td3_actor_b": lambda: td3_actor(17),
}


@pytest.mark.parametrize("eps_index,eps", enumerate([5e-3, 1e-4, 1e-5]))
@pytest.mark.parametrize("actor_index,name", enumerate(PERTURB_ACTORS))
def test_perturb_reaches_target_divergence(actor_index, name, eps_index, eps):
    """Algorithm 1 lines 4-13: the offspring's eq. 7 divergence is within eps of the target."""
    actor = PERTURB_ACTORS[name]()
    in_dim = actor[0].in_features if isinstance(actor, nn.Sequential) else 17
    g = torch.Generator().manual_seed(10 * actor_index + eps_index)
    states = torch.randn(128, in_dim, generator=g)
    before = snapshot(actor)
    targets = (1.0 - torch.rand(3, generator=g, dtype=torch.float64)).tolist()  # in (0, 1]
    for target in targets:
        child = brp.perturb(actor, states, target, eps=eps, generator=g)
        assert child is not actor
        assert torch.isfinite(flat(child)).all()
        d = eq7_numpy(actor, child, states)
        # tiny slack for float32 rounding of the network outputs' mean of squares
        assert abs(d - target) <= eps + 1e-6 * target, (target, d)
        assert_unchanged(actor, before)


# Eq. 6's factor in each form, per entry, on 64 states: 1 / Sens as printed (0 where Sens = 0), the
# authors' 1 / (0.1 N Sens + 1), and SM-G-SUM's 1 / max(Sens, 0.01) (1 at Sens = 0).
STEP_SCALES = [
    ("literal", lambda sens: torch.where(sens > 0, 1 / sens, torch.zeros_like(sens))),
    ("authors", lambda sens: 1 / (0.1 * 64 * sens + 1)),
    ("floor", lambda sens: torch.where(sens > 0, 1 / sens.clamp(min=0.01), torch.ones_like(sens)))]


def dead_unit_case(sizes):
    """A float64 ReLU MLP of these sizes whose hidden unit 2 is dead on every state, 64 states, and
    eq. 5 by brute force."""
    torch.manual_seed(5)
    layers = [m for a, b in zip(sizes, sizes[1:]) for m in (nn.Linear(a, b), nn.ReLU())][:-1]
    actor = nn.Sequential(*layers).double()
    with torch.no_grad():
        actor[0].bias[2] = -1e3
    states = torch.randn(64, sizes[0], dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    return actor, states, brute_force_sensitivity(actor, states)


@pytest.mark.parametrize("step, scale_of", STEP_SCALES)
def test_perturb_direction_is_r_z_times_the_step_scale(step, scale_of):
    """Eq. 6: child = theta + r z * scale(Sens), z ~ N(0, I), one r for every parameter, with scale
    1 / Sens as printed (parameters with sens = 0, here a dead ReLU unit's, stay put), the authors'
    1 / (0.1 N Sens + 1) on N states, or SM-G-SUM's 1 / max(Sens, 0.01) (1 at Sens = 0); scales written per entry here."""
    actor, states, sens = dead_unit_case([4, 6, 6, 2])
    # Indices of the dead unit's incoming weights, its bias, and its outgoing weights.
    n_w1, n_b1 = actor[0].weight.numel(), actor[0].bias.numel()
    w1_idx = torch.arange(2 * 4, 3 * 4)
    b1_idx = torch.tensor([n_w1 + 2])
    w2_idx = n_w1 + n_b1 + torch.arange(6) * 6 + 2
    dead = torch.cat([w1_idx, b1_idx, w2_idx])
    assert (sens[dead] == 0).all()

    g = torch.Generator().manual_seed(7)
    z = torch.randn(sens.shape, generator=torch.Generator().set_state(g.get_state()), dtype=torch.float64)
    theta = flat(actor)
    child = brp.perturb(actor, states, 0.3, eps=1e-4, generator=g, step=step)
    delta = flat(child) - theta
    assert torch.isfinite(delta).all()
    scale = scale_of(sens)
    moved = scale > 0
    if step == "literal":
        assert (delta[dead] == 0).all()
    assert moved.sum() > len(dead)
    r = delta[moved] / (z[moved] * scale[moved])  # the same for every moved parameter
    assert r.mean() > 0
    torch.testing.assert_close(r, torch.full_like(r, r.mean().item()), rtol=1e-8, atol=0)
    assert abs(eq7_numpy(actor, child, states) - 0.3) <= 1e-4


def test_step_scale_either_side_of_its_floor():
    """Eq. 6's factor by hand on sensitivities either side of SM-G-SUM's floor of 0.01 and at 0."""
    sens = [0.0, 1e-4, 0.005, 0.01, 0.02, 3.0]
    hand = {"literal": [0.0] + [1 / x for x in sens[1:]],
            "floor": [1.0] + [1 / max(x, 0.01) for x in sens[1:]],
            "authors": [1 / (0.1 * 100 * x + 1) for x in sens]}  # 0.1 x the 100 states
    for step, expected in hand.items():
        scale = brp.step_scale(torch.tensor(sens, dtype=torch.float64), step, n_states=100)
        assert scale.tolist() == pytest.approx(expected, rel=1e-12), step
    with pytest.raises(ValueError, match="authors, floor, literal"):
        brp.step_scale(torch.tensor(sens), "sm-g-sum")


@pytest.mark.parametrize("overflow", ["nan", "inf"])
def test_perturb_literal_step_backs_off_an_overflow(overflow):
    """Eq. 6 taken literally on tiny sensitivities: at the first scale tried (r = 1) the step overflows
    float32, and eq. 7 on the offspring is NaN (inf - inf inside a deeper net) or inf (one linear
    layer, whose squared action changes overflow); the search counts that as too far, shrinks r
    and returns an offspring along the first z within eps. A step that is itself not finite (a NaN sensitivity) is one clear error, as is a
    center that is not finite."""
    if overflow == "nan":
        actor = random_mlp(24, 2, nn.ReLU, False, dtype=torch.float32)
    else:
        torch.manual_seed(24)
        actor = nn.Sequential(nn.Linear(5, 3))
    states = torch.randn(64, 5, generator=torch.Generator().manual_seed(25))
    sens = torch.full(flat(actor).shape, 1e-30)
    g = torch.Generator().manual_seed(26)
    z = torch.randn(sens.shape, generator=torch.Generator().set_state(g.get_state()))
    at_r1 = copy.deepcopy(actor)
    torch.nn.utils.vector_to_parameters(flat(actor) + z / sens, at_r1.parameters())
    with torch.no_grad():
        sq = ((at_r1(states) - actor(states)) ** 2).mean().item()  # eq. 7 squared, in float32
    assert math.isnan(sq) if overflow == "nan" else sq == math.inf
    child = brp.perturb(actor, states, 0.3, sens, generator=g, step="literal")
    assert torch.isfinite(flat(child)).all() and abs(eq7_numpy(actor, child, states) - 0.3) <= 5e-3
    r = (flat(child) - flat(actor)).double() / (z.double() / sens.double())  # one r along the first z
    torch.testing.assert_close(r, torch.full_like(r, r.mean().item()), rtol=1e-3, atol=0)
    bad = sens.clone()
    bad[0] = float("nan")
    with pytest.raises(RuntimeError, match="step is not finite"):
        brp.perturb(actor, states, 0.3, bad, generator=g, step="authors")
    with torch.no_grad():
        actor[0].bias[0] = float("nan")
    with pytest.raises(RuntimeError, match="needs a finite center"):
        brp.perturb(actor, states, 0.3, sens, generator=g, step="literal")


def test_perturb_bisects_down_from_a_first_guess_above_1e10():
    """A metric quadratic in r, c d(r)^2 with d eq. 7 of a linear actor (exactly r d(1)), whose target
    needs r* = 1e11: the first guess r = target / m(1) lands at 1e22, far above, and the search halves
    and bisects down to r* along the first z, instead of giving up there as if doubling."""
    torch.manual_seed(27)
    actor = nn.Sequential(nn.Linear(5, 3)).double()
    states = torch.randn(64, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(28))
    sens = torch.ones(flat(actor).shape, dtype=torch.float64)  # the literal step is then z itself
    g = torch.Generator().manual_seed(29)
    z = torch.randn(sens.shape, generator=torch.Generator().set_state(g.get_state()), dtype=torch.float64)
    w = z[:15].reshape(3, 5).numpy()
    b = z[15:].numpy()
    d1_sq = float(np.mean((states.numpy() @ w.T + b) ** 2))  # eq. 7 squared at r = 1, by hand
    target, r_star, eps = 0.3, 1e11, 5e-3
    c = target / (d1_sq * r_star ** 2)
    child = brp.perturb(actor, states, target, sens, eps=eps, generator=g, step="literal",
                        metric=lambda a, b: c * ((a - b) ** 2).mean())
    r = ((flat(child) - flat(actor)) / z).numpy()
    assert np.allclose(r, r.mean(), rtol=1e-9, atol=0)  # one r along the first z
    assert abs(c * d1_sq * r.mean() ** 2 - target) <= eps
    assert abs(r.mean() / r_star - 1) <= eps / target


def test_perturb_draws_a_new_direction_when_a_search_runs_out():
    """Algorithm 1 line 4 again: a direction whose search ends outside the band within max_evals
    forward passes (here the first 20 divergences are made too large) is replaced by the next z of
    the stream, and the offspring lies along that z within eps; a budget run out along every
    direction raises RuntimeError, having drawn exactly `directions` z and made exactly
    `max_evals` forward passes along each."""
    actor = random_mlp(21, 2, nn.ReLU, False)
    states = torch.randn(64, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(22))
    sens = brute_force_sensitivity(actor, states)
    g = torch.Generator().manual_seed(23)
    draws = torch.Generator().set_state(g.get_state())
    z1, z2 = (torch.randn(sens.shape, generator=draws, dtype=torch.float64) for _ in range(2))
    calls, real = [], brp.divergence

    def too_large_at_first(a, b):
        calls.append(1)
        return torch.tensor(1.0) if len(calls) <= 20 else real(a, b)

    child = brp.perturb(actor, states, 0.3, eps=1e-4, generator=g, max_evals=20, metric=too_large_at_first)
    assert abs(eq7_numpy(actor, child, states) - 0.3) <= 1e-4 and len(calls) > 20
    scaled = (flat(child) - flat(actor)) * (0.1 * 64 * sens + 1)  # r z for the default (authors') step on 64 states
    assert float(torch.corrcoef(torch.stack([scaled, z2]))[0, 1]) > 0.999999
    assert abs(float(torch.corrcoef(torch.stack([scaled, z1]))[0, 1])) < 0.5
    g = torch.Generator().manual_seed(24)
    after = torch.Generator().set_state(g.get_state())
    for _ in range(3):
        torch.randn(sens.shape, generator=after, dtype=torch.float64)
    calls.clear()
    with pytest.raises(RuntimeError, match="could not reach divergence 0.3 .* along 3 random directions"):
        brp.perturb(actor, states, 0.3, eps=1e-4, generator=g, max_evals=20, directions=3,
                    metric=lambda a, b: calls.append(1) or torch.tensor(1.0))
    assert torch.equal(g.get_state(), after.get_state()) and len(calls) == 3 * 20


def test_perturb_target_zero_is_exact_copy():
    """Algorithm 1 with Delta_i = 0: the offspring has exactly the center's parameters."""
    actor = td3_actor(20, hidden=(16, 16))
    states = torch.randn(32, 17, generator=torch.Generator().manual_seed(0))
    child = brp.perturb(actor, states, 0.0, generator=torch.Generator().manual_seed(1))
    assert child is not actor
    assert torch.equal(flat(child), flat(actor))
    with torch.no_grad():
        next(child.parameters()).add_(1.0)
    assert not torch.equal(flat(child), flat(actor))  # a copy, not shared storage


def check_stratified(targets, n, max_delta, floor=0.01):
    """Sorted targets fall one per bin [j, j+1] * max_delta / n, after the authors' clip at 0.01
    (applied only when max_delta exceeds it)."""
    f = floor if max_delta > floor else 0.0
    assert len(targets) == n
    for j, t in enumerate(sorted(targets)):
        assert 0.0 <= t <= max_delta
        lo, hi = max(j * max_delta / n, f), max((j + 1) * max_delta / n, f)
        assert lo - 1e-12 <= t <= hi + 1e-12, (j, t, lo, hi)


@pytest.mark.parametrize("n,max_delta,seed", [(5, 0.1, 0), (5, 0.1, 1), (4, 0.5, 2), (5, 0.02, 3), (3, 1.0, 4), (5, 0.01, 5)])
def test_brp_offspring_and_stratified_targets(n, max_delta, seed):
    """Algorithm 1: n offspring, targets stratified-uniform on [0, Delta_max], each reached within eps
    (at Delta_max = 0.01, the authors' floor, the targets keep their spread: no clip)."""
    center = td3_actor(30 + seed, hidden=(32, 32))
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(64, 17, generator=g)
    before = snapshot(center)
    eps = 1e-3
    offspring, targets = brp.brp(center, states, n, max_delta, eps=eps, generator=g)
    assert len(offspring) == len(targets) == n
    check_stratified(targets, n, max_delta)
    for child, t in zip(offspring, targets):
        assert abs(eq7_numpy(center, child, states) - t) <= eps + 1e-6
    assert_unchanged(center, before)


def test_brp_offspring_have_independent_directions(monkeypatch):
    """Algorithm 1 line 4: each offspring draws its own z. Divided by eq. 6's per-parameter scale
    (1 / (0.1 N Sens + 1) by default), theta_i - theta is r_i z_i: two offspring's z are
    uncorrelated, and two offspring at one same target differ."""
    center = td3_actor(45, hidden=(32, 32))
    states = torch.randn(64, 17, generator=torch.Generator().manual_seed(0))
    scale = 1 / (0.1 * len(states) * brute_force_sensitivity(center, states).float() + 1)
    offspring, _ = brp.brp(center, states, 4, 0.3, generator=torch.Generator().manual_seed(1))
    z = [(flat(c) - flat(center)) / scale for c in offspring]
    z = [v / v.std() for v in z]  # r_i is a positive scale
    for i in range(4):
        for j in range(i):
            corr = float(torch.corrcoef(torch.stack([z[i], z[j]]))[0, 1])
            assert abs(corr) < 0.2, (i, j, corr)
    monkeypatch.setattr(brp, "stratified_targets", lambda n, max_delta, generator=None: [0.05] * n)
    same, targets = brp.brp(center, states, 3, 0.3, generator=torch.Generator().manual_seed(2))
    assert targets == [0.05] * 3
    assert not any(torch.equal(flat(same[i]), flat(same[j])) for i in range(3) for j in range(i))


@pytest.mark.parametrize("step, scale_of", STEP_SCALES)
def test_brp_gives_every_offspring_the_step_form_it_is_given(step, scale_of):
    """brp(step=...) makes each offspring theta + r_i z_i * scale(Sens) in that form (scales written
    here): divided by the scale, the step is r_i z_i, z_i ~ N(0, I), so over the ~5000 moved parameters
    its kurtosis is a Gaussian's 3; another form multiplies z by a ratio of scales spanning orders of
    magnitude on this actor and gives a heavy tail. With the literal step a dead unit stays put."""
    actor, states, sens = dead_unit_case([8, 64, 64, 3])
    scale = scale_of(sens)
    moved = scale > 0
    offspring, _ = brp.brp(actor, states, 3, 0.2, generator=torch.Generator().manual_seed(7), step=step, sens=sens)
    for child in offspring:
        delta = flat(child) - flat(actor)
        assert (delta[~moved] == 0).all()
        v = delta[moved] / scale[moved]
        kurtosis = ((v - v.mean()) ** 4).mean() / v.var() ** 2
        assert 2.7 < kurtosis < 3.3, kurtosis.item()


def test_brp_without_sens_takes_eq5_on_all_its_states():
    """Algorithm 1 line 2 inside brp: without `sens`, the offspring are those made with eq. 5 by
    brute force on every one of the states (same generator), in float64."""
    center = td3_actor(45, hidden=(16, 16)).double()
    states = torch.randn(32, 17, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    a, targets_a = brp.brp(center, states, 3, 0.3, generator=torch.Generator().manual_seed(1))
    b, targets_b = brp.brp(center, states, 3, 0.3, generator=torch.Generator().manual_seed(1),
                           sens=brute_force_sensitivity(center, states))
    assert targets_a == targets_b
    for x, y in zip(a, b):
        torch.testing.assert_close(flat(x), flat(y), rtol=1e-9, atol=1e-12)


def test_perturb_rejects_bad_arguments():
    actor = td3_actor(46, hidden=(8, 8))
    states = torch.randn(8, 17)
    for target, eps, message in [(-0.1, 5e-3, "target=-0.1"), (0.1, 0.0, "eps=0.0"), (0.1, -1e-3, "eps=-0.001")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            brp.perturb(actor, states, target, eps=eps)
    for kwargs, message in [({"directions": 0}, "directions=0"), ({"max_evals": 0}, "max_evals=0")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            brp.perturb(actor, states, 0.1, **kwargs)


@pytest.mark.parametrize("seed", range(20))
def test_stratified_targets_one_per_bin(seed):
    """Algorithm 1 line 4 (authors' stratified variant): sorted targets fall one per equal bin."""
    g = torch.Generator().manual_seed(seed)
    n = int(torch.randint(1, 9, (1,), generator=g))
    max_delta = float(torch.rand(1, generator=g)) * 2
    check_stratified(brp.stratified_targets(n, max_delta, g), n, max_delta)


def test_stratified_targets_are_uniform_within_their_bins_and_shuffled():
    """Over 2000 draws of 5 targets on [0, 1] (no clip): a target's place within its bin is U[0, 1]
    (Kolmogorov-Smirnov, 1.95 / sqrt(N) is the 0.1% level) and independent of the other bins' places
    (each pair's correlation below 4 / sqrt(draws), beyond the 0.1% level over the 10 pairs), and
    the 120 orders of the ranks are equally likely (Pearson's chi-square, 119 degrees of freedom:
    172.4 at 0.1%)."""
    n, draws = 5, 2000
    g = torch.Generator().manual_seed(0)
    places, orders = np.zeros((draws, n)), collections.Counter()
    for k in range(draws):
        t = np.array(brp.stratified_targets(n, 1.0, g, floor=0.0))
        ranks = np.argsort(np.argsort(t))
        places[k, ranks] = t * n - ranks  # rank j lies in bin [j, j + 1] / n
        orders[tuple(ranks)] += 1
    u = np.sort(places.flatten())
    ks = np.max(np.maximum(np.arange(1, len(u) + 1) / len(u) - u, u - np.arange(len(u)) / len(u)))
    assert ks < 1.95 / math.sqrt(len(u)), ks
    corr = np.corrcoef(places.T)[np.triu_indices(n, 1)]
    assert np.abs(corr).max() < 4 / math.sqrt(draws), corr
    expected = draws / math.factorial(n)
    counts = [orders[p] for p in itertools.permutations(range(n))]
    assert sum((c - expected) ** 2 / expected for c in counts) < 172.4, orders


def test_brp_max_delta_zero_gives_copies_and_negative_raises():
    """Algorithm 1 with Delta_max = 0 (no BRP, fig. 3a): offspring are exact copies; Delta_max < 0 is an error."""
    center = td3_actor(40, hidden=(16, 16))
    states = torch.randn(32, 17, generator=torch.Generator().manual_seed(0))
    offspring, targets = brp.brp(center, states, 4, 0.0, generator=torch.Generator().manual_seed(1))
    assert targets == [0.0] * 4
    for child in offspring:
        assert child is not center and torch.equal(flat(child), flat(center))
    with pytest.raises(ValueError):
        brp.brp(center, states, 4, -0.1, generator=torch.Generator().manual_seed(1))


@functools.lru_cache
def trained_like_case(seed):
    """An actor like a trained one, its 256 search and 2000 held-out states, and eq. 5 from the full
    per-sample Jacobian (torch.func, [states, actions, parameters])."""
    actor, g = trained_like_actor(seed), torch.Generator().manual_seed(100 + seed)
    states, heldout = torch.randn(256, 17, generator=g), torch.randn(2000, 17, generator=g)
    params = {k: v.detach() for k, v in actor.named_parameters()}
    jac = torch.func.vmap(torch.func.jacrev(lambda p, s: torch.func.functional_call(actor, p, (s,))),
                          in_dims=(None, 0))(params, states)
    per_sample = torch.cat([jac[k].flatten(2) for k, _ in actor.named_parameters()], dim=2)
    return actor, states, heldout, (per_sample.abs().sum(0) ** 2).sum(0).sqrt()


def trained_like_actor(seed):
    """A 64-64 td3.Actor with what training gives (larger weights, 40 of them large) and 8 first-layer
    units that fire on about 0.2% of states, so that their outgoing weights have tiny sensitivity."""
    actor, g = td3_actor(seed), torch.Generator().manual_seed(seed)
    layers = [m for m in actor.modules() if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for m in layers:
            m.weight.mul_(3)
        big = torch.randint(0, layers[1].weight.numel(), (40,), generator=g)
        layers[1].weight.view(-1)[big] = 5 * torch.randn(40, generator=g)
        z = torch.randn(20000, 17, generator=g) @ layers[0].weight[:8].T + layers[0].bias[:8]
        layers[0].bias[:8] -= torch.quantile(z, 0.998, dim=0)
    return actor


@pytest.mark.parametrize("step, bounded", [(None, True), ("literal", False)], ids=["default", "literal"])
def test_brp_step_is_bounded_on_an_actor_like_a_trained_one(step, bounded):
    """The default step (the authors') is bounded: on actors with large weights and units that seldom
    fire, at targets 0.05 and 0.1, its largest entry is below twice the actor's largest |w|, eq. 7 on
    2000 held-out states is within a factor of two of the target, and the 1% least sensitive
    parameters (ranked by a brute-force eq. 5) carry under 20% of ||theta~ - theta||^2. Eq. 6 as
    printed fails: nearly all of its step lies on those parameters, and some entries are huge."""
    shares, steps = [], []
    for seed in range(3):
        actor, states, heldout, sens = trained_like_case(seed)
        nonzero = torch.nonzero(sens > 0).flatten()
        least = nonzero[sens[nonzero].argsort()[:len(nonzero) // 100]]
        max_w = flat(actor).abs().max().item()
        for target in (0.05, 0.1):
            for k in range(3):
                child = brp.perturb(actor, states, target, generator=torch.Generator().manual_seed(k),
                                    **({"step": step} if step else {}))
                delta = (flat(child) - flat(actor)).double()
                shares.append((delta[least] ** 2).sum().item() / (delta ** 2).sum().item())
                steps.append(delta.abs().max().item() / max_w)
                if bounded:
                    assert steps[-1] <= 2 and shares[-1] <= 0.2, (seed, target, k, steps[-1], shares[-1])
                    assert 0.5 <= eq7_numpy(actor, child, heldout) / target <= 2, (seed, target, k)
    if not bounded:
        assert min(shares) > 0.9 and max(steps) > 2, (shares, steps)


def test_step_stats_and_rare_units_by_hand():
    """brp.step_stats: the largest |step| and the share of ||step||^2 on the 1% of parameters with
    nonzero sensitivity that have the least, against a sort by hand; brp.rare_units: the share of
    hidden units positive on fewer than 1% of the states, against a count by hand."""
    actor = random_mlp(3, 2, nn.ReLU, False, dtype=torch.float32)
    n = flat(actor).numel()
    g = torch.Generator().manual_seed(4)
    sens = torch.rand(n, generator=g) * (torch.rand(n, generator=g) > 0.2)
    step = torch.randn(n, generator=g)
    child = copy.deepcopy(actor)
    torch.nn.utils.vector_to_parameters(flat(actor) + step, child.parameters())
    stats = brp.step_stats(actor, child, sens, share=0.25)
    step = flat(child) - flat(actor)  # as float32 holds it
    live = [i for i in range(n) if sens[i] > 0]
    least = sorted(live, key=lambda i: sens[i].item())[:int(0.25 * len(live))]
    assert stats["max_step"] == pytest.approx(max(abs(x) for x in step.tolist()))
    assert stats["low_sens_share"] == pytest.approx(sum(step[i].item() ** 2 for i in least) / sum(x * x for x in step.tolist()))
    states = torch.randn(300, 5, generator=g)

    def rare_by_hand():
        x, counts = states, []
        for m in actor:
            x = m(x)
            if isinstance(m, nn.ReLU):
                counts += [(x[:, j] > 0).sum().item() < 0.05 * len(states) for j in range(x.shape[1])]
        return sum(counts) / len(counts)

    with torch.no_grad():
        assert brp.rare_units(actor, states, share=0.05) == pytest.approx(rare_by_hand())
        actor[0].bias[:2] = -1e3  # two units that never fire
        assert brp.rare_units(actor, states, share=0.05) == pytest.approx(rare_by_hand()) and rare_by_hand() > 0


# ----------------------------------------------------------------------------------------------
# Eq. 8: BTT
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("target,sigma", [(0.0, 0.1), (0.3, 0.1), (0.05, 0.5), (1.0, 0.02)])
def test_btt_penalty_is_gaussian_nll(target, sigma):
    """Eq. 8: penalty = -ln N(d; Delta_target, sigma_BTT), d from eq. 7."""
    g = torch.Generator().manual_seed(int(target * 100 + sigma * 1000))
    a = torch.randn(10, 3, dtype=torch.float64, generator=g)
    c = torch.randn(10, 3, dtype=torch.float64, generator=g)
    d = torch.tensor(eq7_loop(a, c), dtype=torch.float64)
    expected = -torch.distributions.Normal(torch.tensor(target, dtype=torch.float64), sigma).log_prob(d)
    torch.testing.assert_close(btt.btt_penalty(a, c, target, sigma).double(), expected, rtol=1e-12, atol=1e-12)

    q = torch.randn(10, 1, dtype=torch.float64, generator=g)
    alpha = 0.7
    torch.testing.assert_close(btt.btt_actor_loss(q, a, c, target, sigma, alpha).double(),
                               -q.mean() + alpha * expected, rtol=1e-12, atol=1e-12)


def test_btt_center_actions_get_no_gradient():
    """Eq. 8: the center is fixed during BTT, so only the offspring's actions receive a gradient."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(8, 2, generator=g, requires_grad=True)
    c = torch.randn(8, 2, generator=g, requires_grad=True)
    btt.btt_actor_loss(torch.randn(8, 1, generator=g), a, c, 0.2, 0.1, 1.0).backward()
    assert c.grad is None
    assert a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


@pytest.mark.parametrize("factor", [0.4, 1.8])
def test_btt_penalty_minimiser_reaches_target(factor):
    """Eq. 8: minimising the potential well alone drives d(pi_theta, pi_i) to Delta_target."""
    torch.manual_seed(1)
    actor = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 2))
    g = torch.Generator().manual_seed(2)
    states = torch.randn(64, 4, generator=g)
    center = copy.deepcopy(actor)  # same architecture, so any divergence down to 0 is reachable
    with torch.no_grad():
        for p in center.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
        center_actions = center(states)
        start = eq7_loop(actor(states), center_actions)
    target = factor * start  # one target below, one above the starting divergence
    opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    for step in range(600):
        lr = 3e-3 if step < 400 else 3e-4
        for group in opt.param_groups:
            group["lr"] = lr
        loss = btt.btt_penalty(actor(states), center_actions, target, 0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        d = eq7_loop(actor(states), center_actions)
    assert abs(d - target) <= 0.02 * target + 1e-3, (start, target, d)


# ----------------------------------------------------------------------------------------------
# Selection: rank weights, linear recombination, eq. 9 distillation
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [1, 2, 3, 5, 10])
def test_rank_weights(n):
    """Rank weights (the authors' code): w_i = ln((n+1)/i) / sum_j ln((n+1)/j), decreasing in rank, summing to 1."""
    w = recombine.rank_weights(n)
    assert w.tolist() == pytest.approx(hand_rank_weights(n), rel=1e-12, abs=1e-15)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12)
    assert all(x > y for x, y in zip(w.tolist(), w.tolist()[1:]))


def make_population(n, seed, hidden=(8,)):
    torch.manual_seed(seed)
    return [td3.Actor(4, 2, np.array([-1.0, 0.0]), np.array([1.0, 2.0]), hidden) for _ in range(n)]


@pytest.mark.parametrize("seed", range(5))
def test_rank_order_best_first_and_ties_in_input_order(seed):
    """Index i comes before j when its return is higher, or equal and i < j: checked pair by pair on
    returns with many ties."""
    returns = torch.randint(0, 3, (8,), generator=torch.Generator().manual_seed(seed)).tolist()
    order = recombine.rank_order(returns)
    assert sorted(order) == list(range(8))
    place = {i: k for k, i in enumerate(order)}
    for i in range(8):
        for j in range(8):
            if returns[i] > returns[j] or (returns[i] == returns[j] and i < j):
                assert place[i] < place[j], (returns, order)


@pytest.mark.parametrize("n,seed", [(2, 0), (5, 1), (7, 2)])
def test_recombine_weighted_sum_by_rank(n, seed):
    """Linear recombination (section 4.1): new center = sum_i w_i theta_i, theta_i ranked by return (best first), any input order."""
    actors = make_population(n, seed)
    g = torch.Generator().manual_seed(seed)
    returns = (torch.randn(n, generator=g, dtype=torch.float64) * 100).tolist()
    snaps = [snapshot(a) for a in actors]

    ranked = sorted(range(n), key=lambda i: returns[i], reverse=True)
    w = hand_rank_weights(n)
    expected = sum(w[r] * flat(actors[i]).double() for r, i in enumerate(ranked))

    center = recombine.recombine(actors, returns)
    torch.testing.assert_close(flat(center).double(), expected, rtol=1e-6, atol=1e-7)
    assert torch.equal(center.scale, actors[0].scale) and torch.equal(center.offset, actors[0].offset)
    for a, s in zip(actors, snaps):
        assert_unchanged(a, s)

    perm = torch.randperm(n, generator=g).tolist()
    center_perm = recombine.recombine([actors[i] for i in perm], [returns[i] for i in perm])
    assert torch.equal(flat(center_perm), flat(center))
    for a, s in zip(actors, snaps):
        assert_unchanged(a, s)


def eq9_loss(student, actors, returns, states):
    """Eq. 9 by hand (mean over states): sum_i w_i ||pi(s) - pi_i(s)||^2 with rank weights."""
    n = len(actors)
    ranked = sorted(range(n), key=lambda i: returns[i], reverse=True)
    w = hand_rank_weights(n)
    with torch.no_grad():
        a = student(states).double()
        teachers = [actors[i](states).double() for i in ranked]
    loss = sum(wr * (a - t).pow(2).sum(-1).mean() for wr, t in zip(w, teachers))
    mean_teacher = sum(wr * t for wr, t in zip(w, teachers))
    return float(loss), float((a - mean_teacher).pow(2).sum(-1).mean())


def test_distill_moves_center_toward_weighted_mean_teacher():
    """Eq. 9: distillation lowers sum_i w_i ||pi(s) - pi_i(s)||^2, i.e. moves pi(s) to sum_i w_i pi_i(s)."""
    actors = make_population(4, 50, hidden=(16, 16))
    center = make_population(1, 51, hidden=(16, 16))[0]
    returns = [3.0, -1.0, 7.0, 0.5]
    g = torch.Generator().manual_seed(0)
    states = torch.randn(256, 4, generator=g)
    before_center, snaps = snapshot(center), [snapshot(a) for a in actors]
    loss0, gap0 = eq9_loss(center, actors, returns, states)
    student = recombine.distill(center, actors, returns, states, n_steps=300, lr=1e-2,
                                batch_size=64, generator=g)
    loss1, gap1 = eq9_loss(student, actors, returns, states)
    # eq. 9 = ||pi - weighted mean||^2 + a constant: the reducible gap must shrink a lot
    assert loss0 - loss1 == pytest.approx(gap0 - gap1, rel=1e-6, abs=1e-9)
    assert gap1 < 0.2 * gap0, (gap0, gap1)
    assert loss1 < loss0
    # ranks matter: the student sits at the rank-weighted mean, not the mean with the weights reversed
    reversed_gap = eq9_loss(student, actors, [-r for r in returns], states)[1]
    assert gap1 < 0.1 * reversed_gap, (gap1, reversed_gap)
    assert_unchanged(center, before_center)
    for a, s in zip(actors, snaps):
        assert_unchanged(a, s)


def test_distill_starts_from_the_center_and_draws_every_state():
    """Eq. 9's student starts from the current center (no steps: a copy of it, not of the best
    offspring), and its minibatches are drawn from all the given states, not from a part of them."""
    actors = make_population(3, 60, hidden=(16, 16))
    center = make_population(1, 61, hidden=(16, 16))[0]
    returns, states = [1.0, 5.0, 2.0], torch.randn(256, 4, generator=torch.Generator().manual_seed(1))
    student = recombine.distill(center, actors, returns, states, n_steps=0)
    assert student is not center and all(torch.equal(a, b) for a, b in zip(student.parameters(), center.parameters()))
    seen = []
    hook = center.register_forward_pre_hook(lambda module, args: seen.append(args[0]))  # the student is a copy: it has the hook
    try:
        recombine.distill(center, actors, returns, states, n_steps=100, batch_size=64,
                          generator=torch.Generator().manual_seed(2))
    finally:
        hook.remove()
    rows = {tuple(x.tolist()) for batch in seen for x in batch}
    assert len(seen) == 100 and len(rows) > 0.95 * len(states)  # 1 - e^-25 of them, by chance alone


# ----------------------------------------------------------------------------------------------
# Delayed reward environment (section 5.2)
# ----------------------------------------------------------------------------------------------

class TerminateAt(gym.Wrapper):
    """Terminates the episode at a chosen step (an early termination)."""

    def __init__(self, env, step):
        super().__init__(env)
        self.stop, self.t = step, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        return obs, r, term or self.t == self.stop, trunc, info


def run_episode(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    out = {"obs": [obs], "rew": [], "term": [], "trunc": []}
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out["obs"].append(obs)
        out["rew"].append(float(r))
        out["term"].append(term)
        out["trunc"].append(trunc)
        if term or trunc:
            break
    return out


def check_delayed_against_plain(plain, delayed, delay):
    n = len(plain["rew"])
    assert len(delayed["rew"]) == n
    for o1, o2 in zip(plain["obs"], delayed["obs"]):
        np.testing.assert_allclose(o2, o1, rtol=1e-9, atol=0)
    assert plain["term"] == delayed["term"] and plain["trunc"] == delayed["trunc"]
    assert plain["term"][-1] or plain["trunc"][-1]
    last = 0
    for t in range(1, n + 1):
        released = delayed["rew"][t - 1]
        if t % delay == 0 or t == n:
            expected = sum(plain["rew"][last:t])
            assert released == pytest.approx(expected, rel=1e-9, abs=1e-12), t
            last = t
        else:
            assert released == 0.0, t
    assert sum(delayed["rew"]) == pytest.approx(sum(plain["rew"]), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("version", ["v4", "v5"])
def test_delayed_half_cheetah_registered(version):
    """Section 5.2: importing delayed_env registers DelayedHalfCheetah, a DelayedReward around HalfCheetah."""
    assert f"DelayedHalfCheetah-{version}" in gym.registry
    env = gym.make(f"DelayedHalfCheetah-{version}")
    wrapper, found = env, None
    while hasattr(wrapper, "env"):
        if isinstance(wrapper, delayed_env.DelayedReward):
            found = wrapper
        wrapper = wrapper.env
    assert found is not None and found.delay == 20
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.close()


@pytest.mark.parametrize("limit,terminate_at", [(95, None), (60, None), (200, 47)])
def test_delayed_half_cheetah_matches_plain(limit, terminate_at):
    """Section 5.2: same observations, flags and return; reward released every 20 steps and at the end."""
    def make():
        env = gym.make("HalfCheetah-v4", max_episode_steps=limit)
        return TerminateAt(env, terminate_at) if terminate_at else env

    rng = np.random.default_rng(limit)
    plain_env, delayed = make(), delayed_env.DelayedReward(make(), 20)
    actions = rng.uniform(plain_env.action_space.low, plain_env.action_space.high, size=(limit, 6))
    plain = run_episode(plain_env, actions, seed=3)
    late = run_episode(delayed, actions, seed=3)
    assert len(plain["rew"]) == (terminate_at or limit)
    check_delayed_against_plain(plain, late, 20)
    plain_env.close()
    delayed.close()


def test_registered_delayed_half_cheetah_with_time_limit_keeps_return():
    """Section 5.2: gym.make('DelayedHalfCheetah-v4', max_episode_steps=95) must release the reward at the cut."""
    limit = 95
    rng = np.random.default_rng(0)
    plain_env = gym.make("HalfCheetah-v4", max_episode_steps=limit)
    delayed = gym.make("DelayedHalfCheetah-v4", max_episode_steps=limit)
    actions = rng.uniform(plain_env.action_space.low, plain_env.action_space.high, size=(limit, 6))
    plain = run_episode(plain_env, actions, seed=1)
    late = run_episode(delayed, actions, seed=1)
    assert len(plain["rew"]) == limit
    check_delayed_against_plain(plain, late, 20)
    plain_env.close()
    delayed.close()


class CountEnv(gym.Env):
    """Deterministic toy env: reward at step t is t; ends by termination or truncation at set steps."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, terminate_at=None, truncate_at=None):
        self.terminate_at, self.truncate_at, self.t = terminate_at, truncate_at, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1), {}

    def step(self, action):
        self.t += 1
        return (np.array([float(self.t)]), float(self.t), self.t == self.terminate_at,
                self.t == self.truncate_at, {})


def arithmetic_sum(a, b):
    """1 * a + ... + b in closed form."""
    return (a + b) * (b - a + 1) / 2


@pytest.mark.parametrize("delay,terminate_at,truncate_at", [
    (20, 47, None), (20, None, 33), (20, 60, None), (7, 23, None), (1, 5, None), (50, 12, None)])
def test_delayed_reward_on_counting_env(delay, terminate_at, truncate_at):
    """Section 5.2: released reward = closed-form sum of t since the last release, every `delay` steps and at the end."""
    env = delayed_env.DelayedReward(CountEnv(terminate_at, truncate_at), delay)
    end = terminate_at or truncate_at
    env.reset(seed=0)
    rewards, last = [], 0
    for t in range(1, end + 1):
        obs, r, term, trunc, _ = env.step(np.zeros(1, np.float32))
        assert obs[0] == t and term == (t == terminate_at) and trunc == (t == truncate_at)
        if t % delay == 0 or t == end:
            assert r == arithmetic_sum(last + 1, t), t
            last = t
        else:
            assert r == 0.0, t
        rewards.append(r)
    assert sum(rewards) == arithmetic_sum(1, end)


def test_delayed_reward_reset_discards_held_reward():
    """Section 5.2: a reset starts a new episode: reward held from the previous episode is not released."""
    env = delayed_env.DelayedReward(CountEnv(), 20)
    env.reset(seed=0)
    for _ in range(15):
        env.step(np.zeros(1, np.float32))
    env.reset()
    rewards = [env.step(np.zeros(1, np.float32))[1] for _ in range(20)]
    assert rewards[:19] == [0.0] * 19 and rewards[19] == arithmetic_sum(1, 20)
    with pytest.raises(ValueError):
        delayed_env.DelayedReward(CountEnv(), 0)


COPIES = [["brp.py"], ["btt.py", "brp.py"], ["recombine.py"], ["td3.py"], ["delayed_env.py"]]


@pytest.fixture(scope="module")
def copied_out(tmp_path_factory):
    """Each of COPIES alone in an empty folder of its own, imported from there by one fresh process
    without PYTHONPATH, our modules dropped from sys.modules between folders: per component, the file
    it was loaded from and which of our modules the import loaded (or the import's error)."""
    root = tmp_path_factory.mktemp("copies")
    cases = []
    for files in COPIES:
        folder = root / f"{files[0][:-3]}-alone"  # no importable name: the cwd is root
        folder.mkdir()
        for name in files:
            shutil.copy(os.path.join(HERE, name), folder)
        cases.append((str(folder), files[0][:-3]))
    ours = sorted(f[:-3] for f in os.listdir(HERE) if f.endswith(".py"))
    code = ("import importlib, json, sys\n"
            f"ours, out = set({ours!r}), {{}}\n"
            f"for folder, name in {cases!r}:\n"
            "    sys.path.insert(0, folder)\n"
            "    try:\n"
            "        out[name] = [importlib.import_module(name).__file__, sorted(set(sys.modules) & ours)]\n"
            "    except Exception as e:\n"
            "        out[name] = [repr(e), []]\n"
            "    for k in ours:\n"
            "        sys.modules.pop(k, None)\n"
            "    sys.path.remove(folder)\n"
            "print(json.dumps(out))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return root, json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("files", COPIES, ids=lambda files: files[0])
def test_each_component_copies_out_alone(files, copied_out):
    """brp.py, recombine.py, td3.py and delayed_env.py import alone from an empty folder, with only
    torch, numpy and gymnasium installed; btt.py needs brp.py beside it, and nothing else of ours."""
    root, imported = copied_out
    name = files[0][:-3]
    path, loaded = imported[name]
    assert path == str(root / f"{name}-alone" / files[0]), path
    assert loaded == sorted(f[:-3] for f in files)


# ==================================================================================================
# End to end
# ==================================================================================================

HERE = os.path.dirname(os.path.abspath(__file__))
# A tiny run: lambda = 2, 200-step episodes, so every iteration (2 x 200 updates) ends a generation.
TINY = ["--env", "HalfCheetah-v4", "--n-offspring", "2", "--hidden", "16,16", "--batch-size", "16",
        "--warmup-steps", "400", "--total-steps", "1400", "--eval-every", "400", "--eval-episodes", "2",
        "--max-episode-steps", "200", "--brp-states", "64", "--threads", "1"]

# TD3-Ensemble's: TINY less --brp-states, which bel.py --ensemble refuses (it has no BRP).
ENSEMBLE_TINY = TINY[:TINY.index("--brp-states")] + TINY[TINY.index("--brp-states") + 2:] + ["--ensemble"]


def tiny_run(tmp_path, *extra):
    return bel.train(bel.parse_args(TINY + ["--out", str(tmp_path), *extra]))


# What tests only read the outcome of, a script or a run, runs in threads of the session, one per
# core, in the order the tests come, at the lowest priority (nice 19): on the core that the
# in-process tests (one thread mostly) leave idle, slowing none of them. A test marked script(ARGS...)
# gets its `python ARGS...` as the fixture `finished`; "{folder}" in ARGS is an empty folder of its
# own. RUNS are the runs of the fixtures named there, each in --out {folder}.
RUNS = {"first_run": [["bel.py", *TINY]],
        "seed1_run": [["bel.py", *TINY, "--seed", "1"]],
        "ensemble_run": [["bel.py", *ENSEMBLE_TINY]],
        "checkpointed_runs": [["bel.py", *TINY, "--total-steps", "800"],
                              ["bel.py", *TINY, "--total-steps", "800", "--hidden", "8,8"]],
        "td3_run": [["td3_baseline.py", "--total-steps", "1500", "--start-steps", "500", "--eval-every", "500",
                     "--eval-episodes", "2", "--hidden", "16,16", "--batch-size", "16", "--max-episode-steps", "200",
                     "--threads", "1"]]}
BACKGROUND = {}  # a test's node id, or (fixture, k) -> Background


class Background:
    def __init__(self, args, folder):
        self.argv = [sys.executable, *(a.replace("{folder}", folder) for a in args)]
        self.folder, self.done, self.proc, self.result = folder, threading.Event(), None, None

    def run(self):
        env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS"}  # an outer pytest's options stay out
        try:
            self.proc = subprocess.Popen(self.argv, cwd=HERE, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         text=True)
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, 19)
            try:
                out, err = self.proc.communicate(timeout=600)
            except subprocess.TimeoutExpired:  # its test fails on the exit code, with what it printed
                self.proc.kill()
                out, err = self.proc.communicate()
            self.result = subprocess.CompletedProcess(self.argv, self.proc.returncode, out, err)
        finally:
            self.done.set()

    def wait(self):
        assert self.done.wait(timeout=1200), f"{self.argv} did not finish"
        assert self.result is not None, f"{self.argv} could not run"
        return self.result


@pytest.fixture(scope="session", autouse=True)
def background(request, tmp_path_factory):
    for item in request.session.items:
        mark = item.get_closest_marker("script")
        needs = [(item.nodeid, mark.args)] if mark is not None else []
        needs += [((name, k), args + ["--out", "{folder}"]) for name in RUNS if name in item.fixturenames
                  for k, args in enumerate(RUNS[name])]
        for key, args in needs:
            if key not in BACKGROUND:
                BACKGROUND[key] = Background(args, str(tmp_path_factory.mktemp("background")))
    jobs, stopped = list(BACKGROUND.values()), threading.Event()
    queue = iter(jobs)  # next() on a list iterator is atomic: each job goes to one worker

    def worker():
        for job in queue:
            if stopped.is_set():
                break
            job.run()

    for _ in range(os.cpu_count() or 1):  # while a test waits for one of them, the others use every core
        threading.Thread(target=worker, daemon=True).start()
    yield
    stopped.set()
    for job in jobs:  # those under way when the tests end (pytest -x after a failure)
        if job.proc is not None and not job.done.is_set():
            job.proc.kill()


@pytest.fixture
def finished(request):
    """The finished script of this test (a subprocess.CompletedProcess) and its folder."""
    job = BACKGROUND[request.node.nodeid]
    return job.wait(), job.folder


def background_runs(name, tmp_path_factory):
    """The run folders of RUNS[name], each finished; run now if no test chosen asks for the fixture by name."""
    dirs = []
    for k, args in enumerate(RUNS[name]):
        job = BACKGROUND.get((name, k))
        if job is None:  # only asked for through request.getfixturevalue
            job = Background(args + ["--out", "{folder}"], str(tmp_path_factory.mktemp("now")))
            job.run()
        proc = job.wait()
        assert proc.returncode == 0, proc.stderr[-2000:]
        run, = os.listdir(job.folder)
        dirs.append(os.path.join(job.folder, run))
    return dirs


def read_eval(run_dir):
    with open(os.path.join(run_dir, "eval.csv")) as f:
        return list(csv.DictReader(f))


def load_center(run_dir):
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)
    actor = Actor(cfg["obs_dim"], cfg["act_dim"], cfg["action_low"], cfg["action_high"], cfg["hidden"])
    actor.load_state_dict(torch.load(os.path.join(run_dir, "center.pt")))
    return actor, cfg


def exit_lines(main, argv, capsys):
    """main(argv) must exit: its exit code and the lines it printed to stderr."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    return exit_info.value.code, capsys.readouterr().err.strip().splitlines()


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    return background_runs("first_run", tmp_path_factory)[0]


@pytest.fixture(scope="module")
def seed1_run(tmp_path_factory):
    """first_run's settings with --seed 1."""
    return background_runs("seed1_run", tmp_path_factory)[0]


def test_run_writes_its_files(first_run):
    """A short run evaluates every --eval-every steps, through new generations, and writes a loadable center."""
    rows = read_eval(first_run)
    assert {"steps", "generation", "wall_time", "return_mean", "return_std"} <= set(rows[0])
    steps = [int(r["steps"]) for r in rows]
    assert steps[0] == 400 and steps[-1] >= 1400
    # one evaluation per crossed multiple of 400 env steps (each iteration adds 2 x 200 steps)
    assert all(b // 400 > a // 400 for a, b in zip(steps, steps[1:]))
    assert int(rows[-1]["generation"]) >= 2
    actor, cfg = load_center(first_run)
    assert cfg["n_offspring"] == 2 and cfg["versions"]["torch"] == torch.__version__


def git_in(folder, *cmd):
    return subprocess.run(["git", *cmd], cwd=folder, capture_output=True, text=True, timeout=60)


def test_stream_seeds_give_every_stream_its_own_seed():
    """The 2 lambda + 6 streams of a run (each offspring's noise and env; init, minibatches, warm-up env,
    eval env, main, held-out) never share a seed, for run seeds 0-49 and lambda 1-10, and they are
    32-bit words."""
    for seed in range(50):
        for n in range(1, 11):
            words = plumbing.stream_seeds(seed, n)
            assert len(words) == 2 * n + 6 == len(set(words)) and all(0 <= w < 2 ** 32 for w in words)


def test_evaluations_come_at_every_multiple_crossed_and_at_the_end(tmp_path):
    """The evaluation schedule: at the first iteration end (BEL) or step (TD3) at or past each
    multiple of --eval-every, and at the end of a run whose --total-steps is no multiple of it. BEL's
    iterations here end every 400 env steps from 400 (warm-up) to 2000; TD3 steps one at a time to 250."""
    run_dir = tiny_run(tmp_path / "bel", "--eval-every", "500", "--total-steps", "2000")
    ends, every = list(range(400, 2001, 400)), 500
    hand = [s for prev, s in zip([0] + ends, ends) if s // every > prev // every or s >= 2000]
    assert [int(r["steps"]) for r in read_rows(run_dir, "eval.csv")] == hand == [800, 1200, 1600, 2000]
    td3_dir = td3_baseline.main(TD3_TINY + ["--eval-every", "100", "--total-steps", "250", "--out", str(tmp_path / "td3")])
    assert [int(r["steps"]) for r in read_rows(td3_dir, "eval.csv")] == [100, 200, 250]


def test_config_names_the_commit_that_wrote_it(first_run, tmp_path):
    """config.json's "git" is the checkout's HEAD and whether its tracked files differ from it, as
    git says here; bel.py and td3_baseline.py alike. The CPU model and core count come with it."""
    head, changes = git_in(HERE, "rev-parse", "HEAD"), git_in(HERE, "status", "--porcelain", "--untracked-files=no")
    baseline = td3_baseline.main(["--total-steps", "100", "--start-steps", "50", "--eval-every", "100",
                                  "--eval-episodes", "1", "--hidden", "8,8", "--batch-size", "8",
                                  "--max-episode-steps", "50", "--threads", "1", "--out", str(tmp_path)])
    for run_dir in (first_run, baseline):
        cfg = load_center(run_dir)[1]
        if head.returncode == 0:
            assert cfg["git"] == {"commit": head.stdout.strip(), "dirty": changes.stdout.strip() != ""}
        else:
            assert "git" not in cfg
        assert cfg["machine"]["cores"] == os.cpu_count() and cfg["machine"]["cpu"]


def test_no_commit_outside_a_git_checkout_or_without_git(tmp_path, monkeypatch):
    """Outside a git checkout, or with no git on PATH, a run records no commit and runs all the same."""
    for name in ("plumbing.py", "td3.py", "delayed_env.py"):
        shutil.copy(os.path.join(HERE, name), tmp_path)
    proc = subprocess.run([sys.executable, "-c", "import plumbing; print(plumbing.provenance())"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "GIT_CEILING_DIRECTORIES": str(tmp_path.parent)})
    assert proc.returncode == 0 and proc.stdout.strip() == "None", proc.stderr[-2000:]
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    assert plumbing.provenance() is None
    run_dir = tiny_run(tmp_path, "--total-steps", "400")
    assert "git" not in load_center(run_dir)[1]


def test_a_resume_by_other_code_is_recorded(checkpointed_runs, tmp_path, monkeypatch):
    """--resume by code of another commit adds that commit, the machine, whether it has bf16 matrix
    units and the env steps it took over at to config.json's "resumed_with"; plot.py's table
    then names both commits."""
    import plot
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    started = load_center(run_dir)[1].get("git")
    at = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]["env_steps"]
    monkeypatch.setattr(plumbing, "provenance", lambda: {"commit": "f" * 40, "dirty": True})
    bel.main(["--resume", run_dir])
    cfg = load_center(run_dir)[1]
    assert cfg.get("git") == started
    assert cfg["resumed_with"] == [{"commit": "f" * 40, "dirty": True, "machine": plumbing.machine(),
                                    "cpu_bf16": plumbing.cpu_bf16(), "env_steps": at}]
    row = plot.table(plot.group_runs([plot.load_run(run_dir)])).splitlines()[2]
    first = [started["commit"][:7] + ("+dirty" if started["dirty"] else "")] if started else []
    assert row.endswith("| " + ", ".join(first + ["fffffff+dirty"]) + " |")
    assert plot.code({"resumed_with": [{"machine": plumbing.machine(), "env_steps": at}]}) == []  # resumed outside git


def test_progress_lines_while_an_iteration_trains(tmp_path, capsys, monkeypatch):
    """While an iteration trains: lines of updates done of the iteration's total, env steps, rate
    and ETA, at most every plumbing.PROGRESS_SECONDS (here 0: after every update); none by default in
    a run shorter than that."""
    tiny_run(tmp_path / "default", "--total-steps", "800")
    assert "updates of this iteration" not in capsys.readouterr().out
    monkeypatch.setattr(plumbing, "PROGRESS_SECONDS", 0.0)
    tiny_run(tmp_path / "every", "--total-steps", "800")  # warm-up 400 steps, one iteration of 2 x 200 updates
    lines = [line for line in capsys.readouterr().out.splitlines() if "updates of this iteration" in line]
    done = [int(re.search(r"gen 0: (\d+)/400 updates", line).group(1)) for line in lines]
    assert done == list(range(1, 401))
    assert all(re.search(r"steps 400/800 \| \d+ updates/s \| ETA \d+m\d\ds$", line) for line in lines)


def test_eta_is_the_steps_left_at_the_recent_pace(monkeypatch, capsys):
    """The line after an iteration: its ETA is the steps left over the pace of the last five lines
    (RecentRate's keep), not over the pace since the start. The progress line within an iteration:
    the steps left after the updates done, at this iteration's pace (one update per env step), with
    the rate summed over the members. A fake clock, every figure by hand."""
    now = [0.0]
    monkeypatch.setattr(plumbing, "time", argparse.Namespace(monotonic=lambda: now[0]))
    run = argparse.Namespace(args=argparse.Namespace(total_steps=100_000), env_steps=0, generation=3,
                             rate=plumbing.RecentRate(0), last_line=0.0)
    for k, seconds in enumerate([10, 10, 10, 2, 2, 2, 2, 4], 1):  # 1000 steps an iteration
        now[0] += seconds
        run.env_steps = 1000 * k
        plumbing.Run.line(run)
    # the last five: 3000 -> 8000 steps in 30 -> 42 s, 416.7 steps/s, 92,000 left (190.5 since the start: 8m03s)
    assert capsys.readouterr().out.splitlines()[-1] == "steps 8000/100000 (  8.0%) | 416.7 steps/s | ETA 3m40s"
    monkeypatch.setattr(plumbing, "PROGRESS_SECONDS", 30.0)
    report = plumbing.Run.progress(run, 5000, 5)  # the iteration starts at 42 s, a line was printed then
    now[0] += 20.0
    report(1000)
    assert capsys.readouterr().out == ""  # 20 s since the last line
    now[0] += 20.0
    report(2000)  # 2000 updates in 40 s: 50 a member, 250 in all; (100,000 - 8000 - 2000) / 50 s left
    assert capsys.readouterr().out == ("  gen 3: 2000/5000 updates of this iteration | steps 8000/100000 | "
                                       "250 updates/s | ETA 30m00s\n")
    now[0] += 1.0
    report(2100)
    assert capsys.readouterr().out == ""  # 1 s since that line, 41 s since the iteration began
    assert [plumbing.format_time(s) for s in (59.9, 60, 3599, 3600, 2 * 3600 + 61)] == \
        ["0m59s", "1m00s", "59m59s", "1h00m", "2h01m"]


def test_exploration_noise_is_in_action_units():
    """BEL's exploration noise: action + N(0, 0.1^2) in action units (the authors'), clipped to the
    bounds, on Pendulum (bounds +-2); not 0.1 times the half range."""
    env = plumbing.make_env("Pendulum-v1", 30)
    env.reset(seed=0)
    actor = td3_actor(2, 3, 1, (8,), low=-2.0, high=2.0)
    with torch.no_grad():  # an actor near its upper bound, so that some noisy actions need the clip
        actor.net[0][-1].bias.fill_(4.0)
    gen = torch.Generator().manual_seed(3)
    g = torch.Generator().set_state(gen.get_state())
    z = torch.stack([torch.randn(1, generator=g) for _ in range(30)])  # one draw per step, as in a roll-out
    _, length, rows = plumbing.rollout(env, actor, 0.1, gen)
    obs, action = rows[:, :3], rows[:, 3:4]
    with torch.no_grad():
        raw = actor(obs) + 0.1 * z
    expected = torch.clamp(raw, -2.0, 2.0)
    assert length == 30 and (raw > 2).sum() >= 5
    torch.testing.assert_close(action, expected, rtol=0, atol=1e-6)
    assert (action - actor(obs).detach()).abs().max() < 0.6  # 0.1 z, not 0.2 z


@pytest.mark.parametrize("script", ["bel", "td3_baseline"])
def test_noise_conventions_on_bounds_not_one(script, tmp_path):
    """BEL's noise is the authors' (absolute), the TD3 baseline's Fujimoto's (times max_action, here
    2): config.json records both in action units, and --help says which."""
    common = ["--env", "Pendulum-v1", "--hidden", "8,8", "--batch-size", "8", "--eval-episodes", "1",
              "--max-episode-steps", "50", "--threads", "1", "--out", str(tmp_path)]
    if script == "bel":
        run_dir = bel.train(bel.parse_args(common + ["--n-offspring", "2", "--warmup-steps", "100", "--total-steps", "200",
                                                   "--eval-every", "100"]))
        expected = {"exploration": [0.1], "policy": [0.2], "clip": [0.5]}
    else:
        run_dir = td3_baseline.main(common + ["--start-steps", "50", "--total-steps", "100", "--eval-every", "100"])
        expected = {"exploration": [0.2], "policy": [0.4], "clip": [1.0]}
    with open(os.path.join(run_dir, "config.json")) as f:
        got = json.load(f)["noise_in_action_units"]
    assert set(got) == set(expected) and all(got[k] == pytest.approx(v) for k, v in expected.items())
    help_text = {"bel": bel, "td3_baseline": td3_baseline}[script].build_parser().format_help()
    assert ("in action units" if script == "bel" else "times max_action") in help_text


@pytest.mark.parametrize("script, flag", [("bel", "--warmup-steps"), ("td3_baseline", "--start-steps")])
def test_random_steps_that_take_the_whole_run_are_warned_of(script, flag, capsys):
    """As many random steps before training (bel.py's warm-up, the TD3 baseline's start steps) as
    --total-steps: one warning line, for such a run trains no learner; one env step more, none."""
    parse = {"bel": bel.parse_args, "td3_baseline": td3_baseline.parse_args}[script]
    parse(["--total-steps", "300", flag, "300"])
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {flag} 300 is not below --total-steps 300"), err
    parse(["--total-steps", "301", flag, "300"])
    assert capsys.readouterr().err == ""


def test_a_run_resumed_by_the_other_script_is_one_line(first_run, td3_run, capsys):
    """bel.py --resume on a TD3 baseline run, td3_baseline.py --resume on a BEL run: one line naming
    the script that resumes it, exit 2, the run untouched; also with a flag that only the other script takes."""
    for main, run_dir, script, other, algo, flag in (
            (bel.main, td3_run, "bel.py", "td3_baseline.py", "td3", "--start-steps"),
            (td3_baseline.main, first_run, "td3_baseline.py", "bel.py", "bel", "--warmup-steps")):
        before = {name: open(os.path.join(run_dir, name), "rb").read() for name in ("config.json", "eval.csv")}
        for argv in (["--resume", run_dir], ["--resume", run_dir, flag, "5"]):
            code, err = exit_lines(main, argv, capsys)
            assert code == 2 and err == [f"{script}: error: {run_dir} is a {algo} run of {other}: resume it with "
                                         f"python {other} --resume {run_dir}"], err
        assert before == {name: open(os.path.join(run_dir, name), "rb").read() for name in before}


def test_td3_evaluates_every_5000_steps_by_default():
    """td3.py's default evaluation interval is Fujimoto's eval_freq, 5e3."""
    help_text = " ".join(td3_baseline.build_parser().format_help().split())
    assert re.search(r"--eval-every EVAL_EVERY .*?\(default: (\d+)\)", help_text.split("options:")[1]).group(1) == "5000"


@pytest.mark.parametrize("script", ["bel", "td3_baseline", "sweep"])
def test_help_shows_every_default(script):
    """--help gives each option that has a default with it, in the form one types it, and no
    "(default: None)" or "(default: False)" for options that are off unless given."""
    import sweep
    p = {"bel": bel, "td3_baseline": td3_baseline, "sweep": sweep}[script].build_parser()
    sections = {s.split()[0]: " ".join(s.split()) for s in re.split(r"\n  (?=-)", p.format_help())[1:]}
    assert not any("(default: None)" in s or "(default: False)" in s for s in sections.values())
    shown = [a for a in p._actions if a.option_strings and a.required is False
             and all(a.default is not x for x in (None, False, argparse.SUPPRESS))]
    assert len(shown) >= 5
    for a in shown:
        typed = a.default if isinstance(a.default, str) else str(a.default)
        assert f"(default: {typed})" in sections[a.option_strings[0]], sections[a.option_strings[0]]
    if script != "sweep":
        assert "(default: 256,256)" in sections["--hidden"]


@pytest.mark.script("-c", f"import bel; bel.HELDOUT_STATES = 300; bel.main({TINY + ['--run-dir', '{folder}/again']!r})")
def test_same_seed_same_run(finished, first_run, seed1_run):
    """Same seed, same CPU, one thread: a second run, in another process, gives identical evaluation
    returns, also when its diagnostics measure BRP's divergence on another number of held-out states
    (they have their own random stream, so what is logged changes no run)."""
    proc, folder = finished
    assert proc.returncode == 0, proc.stderr[-2000:]
    again = os.path.join(folder, "again")
    assert [r["return_mean"] for r in read_eval(again)] == [r["return_mean"] for r in read_eval(first_run)]
    heldout = [[r["brp_divergence_heldout"] for r in read_rows(d, "population.csv")] for d in (again, first_run)]
    assert heldout[0] != heldout[1]
    assert [r["return_mean"] for r in read_eval(seed1_run)] != [r["return_mean"] for r in read_eval(first_run)]


def subnormals_after(setup):
    """A script that runs `setup`, then counts the nonzero products x * 1 on all of torch's threads, x the
    smallest subnormal (bit pattern 1, made without float arithmetic; IEEE gives x * 1 = x)."""
    return pytest.mark.script("-c", f"import torch, bel, plumbing; {setup}; "
                              "x = torch.ones(1 << 20, dtype=torch.int32).view(torch.float32); "
                              "print(int((x * 1.0).count_nonzero()))")


@pytest.mark.parametrize("flushed", [
    pytest.param(False, marks=subnormals_after("torch.set_num_threads(2)"), id="torch"),
    pytest.param(True, marks=subnormals_after("plumbing.set_threads(2)"), id="set_threads"),
    # a flush after torch's threads exist reaches the calling thread only: this test sees every thread
    pytest.param(False, marks=subnormals_after("torch.set_num_threads(2); torch.ones(1 << 20).mul_(2); "
                                               "plumbing.set_threads(2)"), id="set_threads-too-late"),
])
def test_set_threads_flushes_subnormals_on_every_thread(flushed, finished):
    """plumbing.set_threads flushes subnormal floats to zero on all of torch's threads, if called
    before torch starts them."""
    proc, _ = finished
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (int(proc.stdout) == 0) is flushed, proc.stdout


@pytest.mark.parametrize("argv, message", [
    (["--env", "NoSuchEnv-v0"], "cannot make env"),
    (["--env", "HalfCheetah"], "env 'HalfCheetah' names no version: give one, such as HalfCheetah-v"),  # was the latest's
    (["--env", "CartPole-v1"], "Discrete action space"),
    (["--n-offspring", "0"], "--n-offspring"),
    (["--brp-max-delta", "-0.1"], "--brp-max-delta"),
    (["--btt-max-delta", "-1"], "--btt-max-delta"),
    (["--sigma", "-0.1"], "--sigma"),
    (["--hidden", "256,abc"], "--hidden"),
    (["--threads", "0"], "--threads"),
    (["--seed", "-1"], "--seed must be a finite number >= 0"),
    (["--env", "nosuchmodule:Bar-v0"], "cannot make env 'nosuchmodule:Bar-v0': No module named 'nosuchmodule'"),
    (["--tau", "1.5"], "--tau must be in [0, 1], got 1.5"),
    (["--gamma", "-0.5"], "--gamma must be in [0, 1], got -0.5"),
    (["--sigma", "inf"], "--sigma must be a finite number > 0, got inf"),
    (["--lr", "nan"], "--lr must be a finite number > 0, got nan"),
    (["--alpha", "inf"], "--alpha must be a finite number >= 0, got inf"),
    (["--brp-max-delta", "inf"], "--brp-max-delta must be a finite number >= 0, got inf"),
    (["--lr", "5", "--play", "runs/x"], "--play takes its settings from RUN_DIR/config.json; drop --lr"),
    (["--ensemble", "--alpha", "0.5", "--recombine", "distill"],
     "--ensemble (TD3-Ensemble) has no BRP, BTT or recombination; drop --alpha, --recombine"),
    (["--resume", ""], "argument --resume: needs a folder, got an empty path"),  # was a new 1M-step run
    (["--play", ""], "argument --play: needs a folder, got an empty path"),
    (["--run-dir", ""], "argument --run-dir: needs a folder, got an empty path"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    """Bad input: one line on stderr that names the problem, exit code 2, no run folder."""
    code, err = exit_lines(bel.main, argv + ["--out", str(tmp_path)], capsys)
    assert code == 2
    assert len(err) == 1 and message in err[0] and err[0].startswith("bel.py: error:")
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "3"], "--episodes goes with --play RUN_DIR"),
    (["--video-steps", "5"], "--video-steps goes with --play RUN_DIR"),
    (["--video", "out.gif"], "--video goes with --play RUN_DIR"),
    (["--play", "runs/x", "--video-steps", "5"], "--video-steps goes with --video FILE"),
    (["--play", "runs/x", "--video", ""], "--video needs a file name whose extension names its format, such as out.gif "
                                          "or out.mp4, got ''"),
    (["--play", "runs/x", "--video", "out"], "--video needs a file name whose extension names its format, such as "
                                             "out.gif or out.mp4, got 'out'"),
])
def test_play_options_out_of_place_are_one_line_and_exit_2(argv, message, tmp_path, capsys):
    """--play's options without --play (which trained a run, ignoring them), --video-steps without --video
    and a --video without an extension (imageio's warning, then a KeyError): one line, exit code 2."""
    play = "--play" in argv
    code, err = exit_lines(bel.main, argv if play else TINY + ["--out", str(tmp_path)] + argv, capsys)
    assert code == 2 and err == [f"bel.py: error: {message}"]
    assert not os.listdir(tmp_path)


def test_the_iteration_line_says_when_no_evaluation_was_made_yet(tmp_path, capsys):
    """An iteration that ends before the first evaluation says "eval none yet" (it said "eval nan"); the
    next, past 400 env steps, gives eval.csv's return."""
    run_dir = tiny_run(tmp_path, "--warmup-steps", "100", "--max-episode-steps", "100", "--total-steps", "500")
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("steps ")]
    assert [line.split(" | ")[3] for line in lines] == [
        "eval none yet", f"eval {float(read_eval(run_dir)[-1]['return_mean']):.1f}"], lines


def test_out_and_run_dir_together_are_one_line_and_exit_2(tmp_path, capsys):
    """--out beside --run-dir (--out was dropped without a word): one line, exit code 2, in both scripts."""
    short = ["--total-steps", "600", "--max-episode-steps", "100", "--eval-episodes", "1", "--hidden", "8,8", "--threads", "1"]
    for main in (bel.main, td3_baseline.main):
        code, err = exit_lines(main, short + ["--out", str(tmp_path / "out"), "--run-dir", str(tmp_path / "run")], capsys)
        assert code == 2 and err == [f"{main.__module__}.py: error: give --out (the folder for run folders) or "
                                      "--run-dir (the run folder itself), not both"]
        assert not os.listdir(tmp_path)


def test_a_run_dir_that_holds_a_run_is_one_line_and_exit_2(first_run, tmp_path, capsys):
    """--run-dir on a folder that holds a run: continue it with --resume where it has a checkpoint, else
    (--resume cannot) remove it or give another folder; the folder is left as it was."""
    run_dir = tmp_path / "run"
    shutil.copytree(first_run, run_dir)
    for checkpoint, message in ((True, f"holds a run already; continue it with --resume {run_dir}, or give another --run-dir"),
                                (False, "holds a run without checkpoint.pt, which cannot be resumed; remove the folder "
                                        "to start it again, or give another --run-dir")):
        if not checkpoint:
            os.remove(run_dir / "checkpoint.pt")
        files = sorted(os.listdir(run_dir))
        code, err = exit_lines(bel.main, TINY + ["--run-dir", str(run_dir)], capsys)
        assert code == 2 and err == [f"bel.py: error: {run_dir} {message}"] and sorted(os.listdir(run_dir)) == files


class SpacesEnv(gym.Env):
    """An env with the observation and action spaces it is given, for make_env's checks."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space


BOX = gym.spaces.Box(-1.0, 1.0, (3,))


@pytest.mark.parametrize("spaces, limit, message", [
    ((gym.spaces.Dict({"pos": BOX}), BOX), 50, "has a Dict observation space; BEL and TD3 take observation vectors"),
    ((gym.spaces.Box(0, 255, (8, 8, 3), np.uint8), BOX), 50, "has a Box of shape (8, 8, 3) observation space"),
    ((BOX, gym.spaces.Box(-1.0, 1.0, (2, 2))), 50, "has a Box of shape (2, 2) action space; BEL and TD3 need a bounded Box"),
    ((BOX, gym.spaces.Box(-np.inf, np.inf, (2,))), 50, "has an unbounded Box action space"),
    ((BOX, BOX), None, "has no time limit; give one with --max-episode-steps"),
], ids=["dict observations", "image observations", "2-D actions", "unbounded actions", "no time limit"])
@pytest.mark.parametrize("script", ["bel.py", "td3_baseline.py"])
def test_an_env_whose_spaces_we_cannot_use_is_one_line_and_exit_2(script, spaces, limit, message, tmp_path, capsys):
    """A registered env whose observations are not one vector, whose actions are not one bounded
    vector, or without a time limit: one line naming it, exit 2, no run folder (not a traceback
    from deep inside the run)."""
    env_id = "test_bel/Spaces-v0"
    gym.register(env_id, entry_point=lambda: SpacesEnv(*spaces), max_episode_steps=limit)
    try:
        main = {"bel.py": bel.main, "td3_baseline.py": td3_baseline.main}[script]
        code, err = exit_lines(main, ["--env", env_id, "--out", str(tmp_path)], capsys)
    finally:
        del gym.registry[env_id]
    assert code == 2 and len(err) == 1 and err[0].startswith(f"{script}: error: env {env_id!r} ") and message in err[0], err
    assert not os.listdir(tmp_path)


def test_td3_baseline_negative_seed_is_one_line_and_exit_2(tmp_path, capsys):
    code, err = exit_lines(td3_baseline.main, ["--seed", "-1", "--out", str(tmp_path)], capsys)
    assert code == 2 and err == ["td3_baseline.py: error: --seed must be a finite number >= 0, got -1"]
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize("script", ["bel.py", "td3_baseline.py"])
def test_out_that_cannot_be_created_is_one_line_and_exit_2(script, tmp_path, capsys):
    """An --out through a file: one line naming it, exit code 2, before anything runs."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    main = {"bel.py": bel.main, "td3_baseline.py": td3_baseline.main}[script]
    code, err = exit_lines(main, ["--out", str(blocker / "runs"), "--total-steps", "100000"], capsys)
    assert code == 2 and len(err) == 1 and "cannot create a run folder" in err[0], err
    assert "Not a directory" in err[0] and err[0].startswith(f"{script}: error:")


@pytest.mark.parametrize("code", [errno.EACCES, errno.EROFS], ids=["no permission", "read-only"])
def test_out_without_permission_is_one_line_and_exit_2(code, tmp_path, capsys, monkeypatch):
    """As root no folder refuses us, so the refusal is made: os.makedirs fails as the OS would."""
    def refuse(path, *a, **k):
        raise OSError(code, os.strerror(code), path)

    monkeypatch.setattr(plumbing.os, "makedirs", refuse)
    status, err = exit_lines(bel.main, TINY + ["--out", str(tmp_path)], capsys)
    assert status == 2 and len(err) == 1 and os.strerror(code) in err[0]


def full_disk_at(monkeypatch, name, after=0):
    """Makes the write of file `name` fail like a full disk, after `after` good writes of it: torch
    writes part of the file, then raises, as torch.save does when the disk fills up."""
    real_save, seen = torch.save, []

    def save(obj, f, *a, **k):
        if os.path.basename(str(f)) == name + ".tmp":
            seen.append(f)
            if len(seen) > after:
                with open(f, "wb") as out:
                    out.write(b"PK\x03\x04 part of a zip")
                raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", save)


@pytest.mark.parametrize("name", ["checkpoint.pt", "center.pt"])
def test_full_disk_is_one_line_exit_1_and_resume_finishes_the_run(name, first_run, tmp_path, capsys, monkeypatch):
    """A disk that fills up while a checkpoint or center.pt is written: one line naming the file and
    the free space, exit code 1, no .tmp left, the last good checkpoint kept; --resume then ends the
    run as the run done in one go (first_run, the same settings but a later end: its first 800 steps)."""
    full_disk_at(monkeypatch, name, after=1)
    code, err = exit_lines(bel.main, TINY + ["--total-steps", "800", "--out", str(tmp_path)], capsys)
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    assert code == 1 and len(err) == 1, err
    assert f"cannot write {os.path.join(run_dir, name)}" in err[0] and "MiB free there" in err[0]
    assert err[0].startswith("bel.py: error: ") and err[0].endswith(f"then resume with --resume {run_dir}")
    assert not [f for f in os.listdir(run_dir) if f.endswith(".tmp")]
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]["env_steps"] == 400
    monkeypatch.undo()
    bel.main(["--resume", run_dir])
    evals = read_rows(run_dir, "eval.csv")
    assert int(evals[-1]["steps"]) == 800
    assert evals == [r for r in read_rows(first_run, "eval.csv") if int(r["steps"]) <= 800]
    population = read_rows(run_dir, "population.csv")  # the tell at 800 steps writes generation 0's rows
    assert population and population == [r for r in read_rows(first_run, "population.csv") if int(r["generation"]) == 0]


def test_full_disk_on_a_csv_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    def no_space(self, row):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(csv.DictWriter, "writerow", no_space)
    code, err = exit_lines(bel.main, TINY + ["--out", str(tmp_path)], capsys)
    assert code == 1 and len(err) == 1
    assert "eval.csv (No space left on device;" in err[0]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EACCES], ids=["full", "read-only", "no permission"])
def test_a_failed_write_names_its_cause_and_the_fix(code, tmp_path):
    """A write refused by a full disk asks for space and says how much is free; one refused by a
    read-only filesystem or a permission asks for a writable folder, and says nothing of space."""
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    path = str(tmp_path / "eval.csv")
    message = str(plumbing.write_error(path, OSError(code, os.strerror(code), path)))
    assert message.startswith(f"cannot write {path} ({os.strerror(code)}")
    full = code == errno.ENOSPC
    assert ("MiB free there" in message) is full and ("free some space" in message) is full, message
    assert ("make the folder writable" in message) is not full, message
    assert message.endswith(f"then resume with --resume {tmp_path}")


SMOKE = ["--n-offspring", "2", "--hidden", "16,16", "--batch-size", "16", "--warmup-steps", "400", "--total-steps",
         "800", "--eval-every", "400", "--eval-episodes", "2", "--max-episode-steps", "200", "--threads", "1"]
OTHER_WARNINGS = ("import warnings, mujoco, numpy as np, plumbing; plumbing.quiet_known_warnings(); "
                  "warnings.warn('another', DeprecationWarning); "
                  "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint type=\"slide\"/>"
                  "<geom size=\"0.1\"/></body></worldbody></mujoco>'); d = mujoco.MjData(m); d.qvel[0] = np.nan; "
                  "mujoco.mj_step(m, d)")


@pytest.mark.script("bel.py", *SMOKE, "--out", "{folder}")
def test_the_smoke_command_prints_no_library_warnings(finished):
    """The README's smoke run (to 800 steps) shows none of gymnasium's -v4 and MuJoCo's settotalmass warnings."""
    proc, _ = finished
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    # "  gen" lines are the progress lines a slow (busy) machine prints within an iteration
    assert all(line.startswith(("bel on", "steps ", "  gen ", "done in")) for line in proc.stdout.splitlines())


@pytest.mark.script("-W", "always", "-c", OTHER_WARNINGS)
def test_other_library_warnings_still_come_through(finished):
    """Only those two are silenced: another DeprecationWarning, another MuJoCo warning still print."""
    proc, _ = finished
    assert "another" in proc.stderr and "Nan, Inf or huge value in QVEL" in proc.stderr


@pytest.mark.script("bel.py", "--env", "CartPole-v1", "--out", "{folder}")
def test_bad_input_from_the_shell_has_no_traceback(finished):
    proc, _ = finished
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "BEL and TD3 need a bounded Box" in proc.stderr


def test_ctrl_c_stops_at_the_next_iteration_with_a_checkpoint(tmp_path):
    """Ctrl-C stops the run after the current iteration, with a checkpoint and the command that
    resumes, exit code 0."""
    argv = TINY + ["--total-steps", "1000000", "--out", str(tmp_path)]
    proc = subprocess.Popen([sys.executable, "bel.py", *argv], cwd=HERE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("steps "):  # training has begun
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "Traceback" not in err
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    assert f"python bel.py --resume {run_dir}" in out
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    stopped_at = int(re.search(r"stopped at (\d+) env steps", out).group(1))
    assert ckpt["counters"]["env_steps"] == stopped_at >= 800  # the checkpoint is at the stop


def test_a_resumed_run_reports_the_evaluation_before_its_checkpoint(tmp_path, capsys, monkeypatch):
    """A stop between evaluations (evaluations every 1200 env steps, iterations of 400): the checkpoint
    at 1600 carries the evaluation at 1200, and the resumed run's line at 2000, before its next
    evaluation, reports that one's mean, not "none yet"."""
    real_roll_out = bel.Population.roll_out

    def roll_out(pop, *a):
        pop.run.stopping = pop.run.env_steps == 1200  # as a Ctrl-C during the iteration after that evaluation
        return real_roll_out(pop, *a)

    monkeypatch.setattr(bel.Population, "roll_out", roll_out)
    run_dir = tiny_run(tmp_path, "--eval-every", "1200", "--total-steps", "2400")
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]["env_steps"] == 1600
    at_1200, = read_eval(run_dir)
    assert int(at_1200["steps"]) == 1200
    capsys.readouterr()
    bel.main(["--resume", run_dir])
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("steps 2000/")]
    assert len(lines) == 1 and f"| eval {float(at_1200['return_mean']):.1f} |" in lines[0], lines


# ------------------------------------------------------------------------------------------------
# Checkpoints, resume, NaN stop, baselines, play, plot
# ------------------------------------------------------------------------------------------------

TIMING = {"wall_time", "update_time"}


def read_rows(run_dir, name, drop=TIMING):
    with open(os.path.join(run_dir, name)) as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def kill_at(argv, line_start, script="bel.py"):
    """Starts `script` and kills it with SIGKILL when a line starting with line_start appears (each
    progress line follows that iteration's checkpoint). A thread watches its output, so that the
    uninterrupted run can go on the other core meanwhile: join() the thread returned to wait for the kill."""
    proc = subprocess.Popen([sys.executable, script, *argv], cwd=HERE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)

    def watch():
        for line in proc.stdout:
            if line.startswith(line_start):
                proc.kill()
                break
        proc.wait()

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    return watcher


def test_resume_after_kill_equals_the_run_in_one_go(tmp_path, capsys):
    """kill -9 between checkpoints, then --resume: eval.csv, population.csv, generations.csv and the
    center equal those of the uninterrupted run (timing columns aside); rows written after the
    checkpoint are replaced. The buffer (700 rows) has wrapped before the kill: the final buffers'
    rows, size and ptr are the same too."""
    tiny = ["--total-steps", "2400", "--buffer-size", "700"]
    killed = kill_at(TINY + tiny + ["--out", str(tmp_path / "killed")], "steps 1200/")
    whole = tiny_run(tmp_path / "whole", *tiny)
    killed.join()
    run_dir = str(tmp_path / "killed" / os.listdir(tmp_path / "killed")[0])
    assert int(read_rows(run_dir, "eval.csv")[-1]["steps"]) < 2400
    buffer = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["buffer"]
    assert buffer["size"] == 700 and buffer["ptr"] == 1200 % 700  # the checkpoint after the wrap
    with open(os.path.join(run_dir, "eval.csv"), "a") as f:  # as if killed between a row and its checkpoint
        f.write("99999,9,9,0,0,123.0,0.0\n")
    gen = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]["generation"]
    with open(os.path.join(run_dir, "population.csv"), "a") as f:  # the generation in progress, whose rows come at its tell
        f.write(f"{gen},0,0.1,0.1,0.1,0.1,123.0\n")
    with open(os.path.join(run_dir, "generations.csv"), "a") as f:  # the next one's
        f.write(f"{gen + 1},99999,1,1,1,0\n")
    counters = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]
    capsys.readouterr()
    bel.main(["--resume", run_dir])
    assert "resuming at 1200 env steps" in capsys.readouterr().out
    assert "resumed_with" not in load_center(run_dir)[1]  # the same code on the same machine
    for name in ("eval.csv", "population.csv", "generations.csv"):
        assert read_rows(run_dir, name) == read_rows(whole, name)
    for column in TIMING:  # the clocks go on from the checkpoint's, not from 0
        times = [float(r[column]) for r in read_rows(run_dir, "eval.csv", drop=())]
        later = [t for r, t in zip(read_rows(run_dir, "eval.csv"), times) if int(r["steps"]) > 1200]
        assert times == sorted(times) and later and min(later) >= counters[column] > 0, (column, times, counters)
    a, _ = load_center(whole)
    b, _ = load_center(run_dir)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    ends = [torch.load(os.path.join(d, "checkpoint.pt"), weights_only=False)["buffer"] for d in (whole, run_dir)]
    assert ends[0]["size"] == ends[1]["size"] == 700 and ends[0]["ptr"] == ends[1]["ptr"]
    assert torch.equal(ends[0]["data"], ends[1]["data"])


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    """A save that dies half-way leaves the previous complete checkpoint in place."""
    path = str(tmp_path / "checkpoint.pt")
    plumbing.save_atomic({"step": 1, "x": torch.arange(5)}, path)

    def dies_half_way(obj, f):
        with open(f, "wb") as out:
            out.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        plumbing.save_atomic({"step": 2}, path)
    monkeypatch.undo()
    loaded = torch.load(path, weights_only=False)
    assert loaded["step"] == 1 and torch.equal(loaded["x"], torch.arange(5))


@pytest.fixture(scope="module")
def checkpointed_runs(tmp_path_factory):
    return tuple(background_runs("checkpointed_runs", tmp_path_factory))


@pytest.mark.parametrize("damage, message", [
    ("missing", "has no checkpoint.pt (a run killed before its first checkpoint, or a copy without it), so it cannot "
                "be resumed: start it again in a new folder"),
    ("truncated", "cannot read the checkpoint"),
    ("other sizes", "does not match"),
    ("older format", "older bel.py"),
    ("before the bounded step", "written before BRP's step was bounded"),
    ("no buffer", "is incomplete (KeyError 'buffer')"),
    ("an env's RNG short", "is incomplete (ValueError"),
])
def test_bad_checkpoint_is_one_line_and_exit_2(checkpointed_runs, damage, message, tmp_path, capsys):
    """A missing, partial, mismatched, older-format or hand-edited checkpoint: one clear line, exit code 2."""
    import shutil
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    if damage == "missing":
        os.remove(ckpt)
    elif damage == "truncated":
        data = open(ckpt, "rb").read()
        open(ckpt, "wb").write(data[:len(data) // 2])
    elif damage == "other sizes":
        shutil.copy(os.path.join(checkpointed_runs[1], "checkpoint.pt"), ckpt)
    elif damage in ("no buffer", "an env's RNG short"):  # a file that reads and matches config.json
        state = torch.load(ckpt, weights_only=False)
        state.pop("buffer") if damage == "no buffer" else state["env_rngs"].pop()
        torch.save(state, ckpt)
    elif damage == "before the bounded step":  # its generation state had BRP's divergences alone
        state = torch.load(ckpt, weights_only=False)
        state["generation"]["brp_divergences"] = [s.get("brp_divergence") for s in state["generation"].pop("brp_stats")]
        torch.save(state, ckpt)
    else:  # as written before the batched learner: no format in its metadata
        state = torch.load(ckpt, weights_only=False)
        del state["meta"]["format"]
        torch.save(state, ckpt)
    code, err = exit_lines(bel.main, ["--resume", run_dir], capsys)
    assert code == 2 and len(err) == 1 and message in err[0]


def damage_csv(path, damage):
    """The CSV at `path` with its first data row's first cell not a number, an extra cell, its last row
    cut short, another first line, or gone."""
    lines = open(path, newline="").read().splitlines(keepends=True)
    if damage == "missing":
        os.remove(path)
        return
    if damage == "not a number":
        lines[1] = "abc" + lines[1][lines[1].index(","):]
    elif damage == "an extra cell":
        lines[1] = lines[1].rstrip("\r\n") + ",9\r\n"
    elif damage == "last row cut short":
        lines[-1] = lines[-1][:lines[-1].rindex(",")] + "\r\n"
    else:
        lines[0] = "garbage\r\n"
    open(path, "w", newline="").write("".join(lines))


@pytest.mark.parametrize("name, damage, message", [
    ("eval.csv", "not a number", "is damaged (line 2: ValueError invalid literal for int() with base 10: 'abc')"),
    ("eval.csv", "an extra cell", "is damaged (line 2 has more cells than its header)"),
    ("eval.csv", "last row cut short", "has fewer cells than its header)"),
    ("population.csv", "another header", "is damaged (its header is not generation,offspring,"),
    ("generations.csv", "missing", "is missing"),
])
def test_a_damaged_log_stops_the_resume_with_one_line(checkpointed_runs, name, damage, message, tmp_path, capsys):
    """A resume rewrites each CSV with the rows written up to its checkpoint. One that is damaged
    or gone (by hand, or a bad copy) stops it with one line naming the file, exit 2, and the
    checkpoint left as it was: rewriting it would lose its rows for good."""
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    path = os.path.join(run_dir, name)
    damage_csv(path, damage)
    before = open(os.path.join(run_dir, "checkpoint.pt"), "rb").read()
    code, err = exit_lines(bel.main, ["--resume", run_dir], capsys)
    assert code == 2 and len(err) == 1 and err[0].startswith(f"bel.py: error: cannot resume: {path} ") and message in err[0], err
    assert err[0].endswith("copy it again from the run, or start a new run")
    assert open(os.path.join(run_dir, "checkpoint.pt"), "rb").read() == before
    shutil.copy(os.path.join(checkpointed_runs[0], name), path)  # the file copied again: the resume goes on
    bel.main(["--resume", run_dir])
    assert read_rows(run_dir, name) == read_rows(checkpointed_runs[0], name)


@pytest.mark.parametrize("edit, message", [
    (lambda cfg: [1, 2], "is not a run's config (a JSON object)"),
    (lambda cfg: {**cfg, "n_offspring": "two"}, "argument --n-offspring: invalid int value: 'two'"),
    (lambda cfg: {k: v for k, v in cfg.items() if k != "lr"}, "config.json has no lr"),
    (lambda cfg: {k: v for k, v in cfg.items() if k != "env"}, "config.json has no env"),
    (lambda cfg: {k: v for k, v in cfg.items() if k != "algo"}, "config.json has no algo, which names the script"),
    (lambda cfg: {**cfg, "lr": None}, "config.json: lr is null"),
    (lambda cfg: {**cfg, "ensemble": "no"}, "ensemble is 'no', not true or false"),
    (lambda cfg: {**cfg, "threads_used": "2"}, "records '2' threads"),
    (lambda cfg: {**cfg, "seed": -5}, "config.json: seed must be a finite number >= 0, got -5; the run cannot be resumed"),
    (lambda cfg: {**cfg, "tau": 2.0}, "config.json: tau must be in [0, 1], got 2.0; the run cannot be resumed"),
])
def test_bad_config_on_resume_is_one_line_and_exit_2(checkpointed_runs, edit, message, tmp_path, capsys):
    """A hand-edited config.json: not an object, a value of the wrong type, a setting it lacks (never
    the parser's default: the run may have meant another): one clear line, exit code 2."""
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    path = os.path.join(run_dir, "config.json")
    cfg = json.load(open(path))
    json.dump(edit(cfg), open(path, "w"))
    code, err = exit_lines(bel.main, ["--resume", run_dir], capsys)
    assert code == 2 and len(err) == 1 and message in err[0], err


def test_resume_refuses_other_settings(checkpointed_runs, capsys):
    code, err = exit_lines(bel.main, ["--resume", checkpointed_runs[0], "--alpha", "0"], capsys)
    assert code == 2 and len(err) == 1 and "--alpha" in err[0]


def test_resume_without_threads_keeps_the_runs_thread_count(checkpointed_runs, tmp_path, capsys):
    """A run started without --threads used all cores: its resume uses the count config.json
    recorded (threads_used), not the resuming machine's, unless --threads is given. Where that count
    is above this machine's cores, one warning line says so and names the --threads to give."""
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    cfg = json.load(open(os.path.join(run_dir, "config.json")))
    cores = os.cpu_count()
    for used, warned in ((cores + 5, True), (1, False)):
        cfg["threads"], cfg["threads_used"] = None, used
        json.dump(cfg, open(os.path.join(run_dir, "config.json"), "w"))
        assert bel.parse_args(["--resume", run_dir]).threads == used
        err = capsys.readouterr().err.strip().splitlines()
        assert err == ([f"warning: {run_dir} ran on {used} threads and this machine has {cores} cores; it resumes on "
                        f"{used}, as the same run (--threads {cores} is faster here and differs in the last bits)"]
                       if warned else []), err
    cfg["threads_used"] = cores + 5
    json.dump(cfg, open(os.path.join(run_dir, "config.json"), "w"))
    assert bel.parse_args(["--resume", run_dir, "--threads", "3"]).threads == 3
    assert capsys.readouterr().err == ""


def test_a_run_folder_in_use_is_refused_with_one_line(checkpointed_runs, tmp_path, capsys):
    """While a process holds the run folder (flock, as a live run does), a resume of it and a sweep
    job that would start it afresh stop with one line; the folder is left as it was."""
    import fcntl
    import sweep
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    holder = os.open(run_dir, os.O_RDONLY)
    fcntl.flock(holder, fcntl.LOCK_EX)
    try:
        code, err = exit_lines(bel.main, ["--resume", run_dir], capsys)
        assert code == 2 and len(err) == 1 and "in use by another process" in err[0], err
        os.remove(os.path.join(run_dir, "checkpoint.pt"))  # as if killed before its first checkpoint
        with open(os.path.join(run_dir, "eval.csv")) as f:
            header = f.readline()
        with open(os.path.join(run_dir, "eval.csv"), "w") as f:
            f.write(header)
        assert sweep.status(run_dir) == "new"
        before = sorted(os.listdir(run_dir))
        with pytest.raises(plumbing.UsageError, match="in use by another process"):
            sweep.Job("bel", TINY, run_dir)()
        assert sorted(os.listdir(run_dir)) == before
    finally:
        os.close(holder)


def test_a_filesystem_without_locks_warns_and_goes_on(tmp_path, capsys, monkeypatch):
    """flock refused by the filesystem (ENOLCK, as some NFS mounts): a warning, and the run goes on."""
    def no_locks(fd, how):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(plumbing.fcntl, "flock", no_locks)
    assert plumbing.lock_run_dir(str(tmp_path)) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: cannot lock {tmp_path} on this filesystem ({os.strerror(errno.ENOLCK)})")
    import sweep  # a sweep job there, on a folder killed before its first checkpoint, starts it afresh
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")
    sweep.Job("bel", TINY + ["--total-steps", "400"], str(run_dir))()
    assert sweep.status(str(run_dir)) == "done"


@pytest.mark.parametrize("content", [b"not a checkpoint", bytes(range(256)) * 4], ids=["text", "noise"])
def test_a_damaged_center_is_one_line_for_play_and_bench(first_run, content, tmp_path, capsys):
    """center.pt as text or as noise: bel.py --play and bench.py --brp say so in one line, exit code 2
    (torch's own message, which advises weights_only=False, is not passed on)."""
    import bench
    run_dir = tmp_path / "run"
    shutil.copytree(first_run, run_dir)
    (run_dir / "center.pt").write_bytes(content)
    for main, argv, start in [(bel.main, ["--play", str(run_dir), "--episodes", "1"], "bel.py: error: cannot load the center"),
                              (bench.main, ["--brp", str(run_dir)], "bench.py: error: cannot load the center")]:
        code, err = exit_lines(main, argv, capsys)
        assert code == 2 and len(err) == 1 and err[0].startswith(start) and "again from its run" in err[0], err


@pytest.mark.parametrize("change", [{"obs_dim": None}, {"hidden": "abc"}, {"action_low": "abc"}, {"env": 5},
                                    {"max_episode_steps": "abc"}, {"max_episode_steps": 0}, {"env": "Hopper-v4"},
                                    {"obs_dim": 0}, {"act_dim": 6.0}, {"action_high": [0.5] * 6}],
                         ids=["no obs_dim", "hidden a string", "action_low a string", "env a number", "limit a string",
                              "limit 0", "another env's sizes", "obs_dim 0", "act_dim a float", "other bounds"])
def test_a_damaged_config_is_one_line_for_play_and_bench(first_run, change, tmp_path, capsys):
    """A config.json without a policy field, or with one of another type or shape, or action bounds
    other than its env's: bel.py --play and bench.py --brp name config.json in one line, exit code 2
    (not a traceback or a warning from the Actor or gymnasium)."""
    import bench
    run_dir = tmp_path / "run"
    shutil.copytree(first_run, run_dir)
    cfg = json.load(open(run_dir / "config.json"))
    cfg.update(change)
    json.dump({k: v for k, v in cfg.items() if v is not None}, open(run_dir / "config.json", "w"))
    for main, argv in [(bel.main, ["--play", str(run_dir), "--episodes", "1"]), (bench.main, ["--brp", str(run_dir)])]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code, err = exit_lines(main, argv, capsys)
        assert code == 2 and len(err) == 1 and f"{run_dir}/config.json does not describe the center policy" in err[0], err
        assert not [w for w in caught if "out of date" not in str(w.message)], [str(w.message) for w in caught]


def test_memory_run_out_is_one_line_and_exit_1(capsys):
    """torch's and numpy's allocations beyond any machine (4 PB, 8 PB), and the error CUDA's allocator
    raises: one line naming the sizes to lower, exit code 1; any other RuntimeError is not taken for one."""
    def cuda_allocate():
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 4.00 PiB")

    for allocate, memory in ((lambda: torch.empty(10 ** 15), "memory"), (lambda: np.empty(10 ** 15), "memory"),
                             (cuda_allocate, "GPU memory")):
        code, err = exit_lines(lambda argv: plumbing.cli("bel.py", allocate), [], capsys)
        assert code == 1 and err == [f"bel.py: error: out of {memory}; give smaller sizes (networks, batch, "
                                     "population, buffer or grid)"], err

    def fails():
        raise RuntimeError("another error")

    with pytest.raises(RuntimeError, match="another error"):
        plumbing.cli("bel.py", fails)


@pytest.mark.parametrize("where", ["reading", "restoring"])
def test_memory_run_out_on_resume_is_not_a_damaged_checkpoint(where, checkpointed_runs, tmp_path, capsys, monkeypatch):
    """An allocation that fails while --resume reads the checkpoint (torch.load) or restores it into the
    learner and buffer is the out-of-memory line, exit 1, not "cannot read" or "incomplete"; the
    folder is left as it was, its lock released."""
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    before = {name: open(os.path.join(run_dir, name), "rb").read() for name in sorted(os.listdir(run_dir))}

    def no_memory(*args, **kwargs):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:116] data. DefaultCPUAllocator: can't allocate memory: "
                           "you tried to allocate 1099511627776 bytes. Error code 12 (Cannot allocate memory)")

    monkeypatch.setattr(*((plumbing.torch, "load") if where == "reading" else (bel.Population, "load")), no_memory)
    code, err = exit_lines(bel.main, ["--resume", run_dir], capsys)
    assert code == 1 and err == ["bel.py: error: out of memory; give smaller sizes (networks, batch, population, "
                                 "buffer or grid)"], err
    assert {name: open(os.path.join(run_dir, name), "rb").read() for name in sorted(os.listdir(run_dir))} == before
    fd = plumbing.lock_run_dir(run_dir)  # released: this process can take it again
    assert fd is not None
    os.close(fd)


def test_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    """An exploding learning rate makes a loss infinite or NaN: the run stops naming generation and
    offspring, exit code 1, and the checkpoint written at the first evaluation is intact."""
    code, err = exit_lines(bel.main, TINY + ["--lr", "1e30", "--out", str(tmp_path)], capsys)
    assert code == 1 and len(err) == 1
    assert re.search(r"generation 0, offspring \d: .*not finite", err[0])
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert ckpt["counters"]["env_steps"] == 400
    assert all(torch.isfinite(v).all() for v in ckpt["learner"]["critic"].values())


def test_td3_baseline_stops_at_a_nan_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    """The TD3 baseline with an exploding learning rate: at the next evaluation the run stops, exit
    code 1 and one line, before a NaN return reaches eval.csv; the checkpoint of the evaluation
    before stays intact."""
    code, err = exit_lines(td3_baseline.main, ["--env", "Pendulum-v1", "--max-episode-steps", "50", "--start-steps", "100",
                                               "--total-steps", "300", "--eval-every", "100", "--eval-episodes", "1",
                                               "--hidden", "8,8", "--batch-size", "8", "--threads", "1", "--lr", "1e30",
                                               "--out", str(tmp_path)], capsys)
    assert code == 1 and len(err) == 1 and "at 200 env steps" in err[0] and "not finite" in err[0], err
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    assert [r["steps"] for r in read_eval(run_dir)] == ["100"]
    assert all(math.isfinite(float(r["return_mean"])) for r in read_eval(run_dir))
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert ckpt["counters"]["env_steps"] == 100
    assert all(torch.isfinite(v).all() for v in ckpt["learner"]["critic"].values())


@pytest.mark.parametrize("cause", ["unreachable target", "non-finite center"])
def test_brp_that_cannot_go_on_is_one_line_and_exit_1(cause, tmp_path, capsys, monkeypatch):
    """perturb's RuntimeError in a run: a BRP target beyond any divergence HalfCheetah's bounds
    allow (at most 2 on [-1, 1]), or a center with non-finite parameters, ends the run with one
    line naming the generation and the cause, exit code 1, the checkpoint before it kept."""
    extra = ["--brp-max-delta", "100"]
    if cause == "non-finite center":
        extra = []

        def nan_center(actors, returns):
            center = copy.deepcopy(actors[0])
            with torch.no_grad():
                next(center.parameters()).fill_(float("nan"))
            return center

        monkeypatch.setattr(bel, "recombine", nan_center)
    code, err = exit_lines(bel.main, TINY + extra + ["--out", str(tmp_path)], capsys)
    assert code == 1 and len(err) == 1, err
    expected = "could not reach divergence" if cause == "unreachable target" else "needs a finite center"
    assert err[0].startswith("bel.py: error: generation 0: BRP") and expected in err[0], err[0]
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]["env_steps"] == 400


def test_population_csv_records_brp_and_btt(first_run):
    """One row per offspring and generation; BRP's achieved divergence is within eps of its target,
    and every target lies in [0, Delta_max]."""
    rows = read_rows(first_run, "population.csv")
    gens = sorted({int(r["generation"]) for r in rows})
    assert gens == list(range(len(gens))) and len(rows) == 2 * len(gens) and len(gens) >= 2
    for r in rows:
        if r["btt_target"]:
            assert 0 <= float(r["btt_target"]) <= 1.0 and 0 <= float(r["brp_target"]) <= 0.1
            assert abs(float(r["brp_divergence"]) - float(r["brp_target"])) <= 5e-3
            assert float(r["trained_divergence"]) >= 0
    assert [r["btt_target"] for r in rows if r["generation"] == "0"] == ["", ""]


def test_generations_csv_records_the_center_and_brp_steps(first_run):
    """Every BEL run writes BRP's diagnostics: one generations.csv row per new center, whose largest
    |w| per layer (the last row's) is that of center.pt, and each offspring's held-out divergence,
    largest step and share on the least sensitive 1% in population.csv."""
    gens = read_rows(first_run, "generations.csv")
    assert [int(r["generation"]) for r in gens] == list(range(1, len(gens) + 1)) and len(gens) >= 2
    steps = [int(r["env_steps"]) for r in gens]
    assert steps == sorted(steps) and steps[0] >= 400
    center, _ = load_center(first_run)
    layers = [m for m in center.modules() if isinstance(m, nn.Linear)]
    assert [float(gens[-1][f"center_max_w{k}"]) for k in (1, 2, 3)] == pytest.approx(
        [m.weight.abs().max().item() for m in layers], rel=1e-6)
    assert all(0 <= float(r["center_rare_units"]) <= 1 for r in gens)
    for r in read_rows(first_run, "population.csv"):
        if r["btt_target"]:
            assert float(r["brp_divergence_heldout"]) > 0 and float(r["brp_max_step"]) > 0
            assert float(r["brp_divergence_heldout"]) != float(r["brp_divergence"])  # other states
            assert 0 < float(r["brp_low_sens_share"]) <= 1


def test_center_stays_bounded_over_many_generations(tmp_path):
    """Six generations of a short 64-64 run with the default step: the center's largest |w| stays
    below 10 in every generation. Eq. 6's literal step (--brp-step literal) takes this run past 300
    in four and past 1e5 in five; at 16-16 it stays below 10 too, so the test runs at 64-64."""
    run_dir = tiny_run(tmp_path, "--hidden", "64,64", "--max-episode-steps", "100", "--total-steps", "1600",
                       "--eval-every", "4000", "--eval-episodes", "1")
    gens = read_rows(run_dir, "generations.csv")
    assert len(gens) == 6
    largest = [max(float(r[f"center_max_w{k}"]) for k in (1, 2, 3)) for r in gens]
    assert max(largest) < 10, largest


def member_actors(learner):
    """Each member's actor weights as flat(Actor) orders them, read off the batched learner (no Actor
    is built, so the global RNG is not drawn)."""
    with torch.no_grad():
        return [torch.cat([t for w, b in zip(learner.actor.weights, learner.actor.biases)
                           for t in (w[i].T.flatten(), b[i, 0].flatten())]).clone() for i in range(learner.n)]


class LoopTrace:
    """Spies on what bel.train hands from one component to the next, recording each value as it
    passes: the noisy roll-outs (actor, return, transitions), the actor loss and step count given
    to TD3.train and every member's actor before and after it, the center BRP perturbs and the
    children it returns, the actors set on the learner, the BTT targets drawn and the actors
    evaluated, and BRP's states, Sens, step and when it ran. Each spy calls the real function."""

    def __init__(self, monkeypatch):
        self.rollouts, self.trains, self.brp_centers, self.btt_targets, self.evaluated = [], [], [], [], []
        self.trained = []  # per TD3.train call: every member's actor (flat) before it and after it
        self.children, self.actors_set, self.brp_states, self.brp_at, self.brp_sens, self.brp_steps = [], [], [], [], [], []
        real_rollout, real_train, real_brp, real_set = bel.rollout, td3.TD3.train, bel.brp, td3.TD3.set_actors
        real_targets, real_evaluate = bel.stratified_targets, plumbing.evaluate

        def rollout(env, actor, noise_std=0.0, generator=None, **kw):
            out = real_rollout(env, actor, noise_std, generator, **kw)
            if noise_std > 0:
                self.rollouts.append((copy.deepcopy(actor), out[0], out[2]))
            return out

        def train(learner, buffer, n_steps, actor_loss=None, generator=None, progress=None):
            self.trains.append((n_steps, actor_loss))
            before = member_actors(learner)
            out = real_train(learner, buffer, n_steps, actor_loss, generator, progress)
            self.trained.append((before, member_actors(learner)))
            return out

        def perturb_center(center, states, *a, **k):
            self.brp_centers.append(copy.deepcopy(center))
            self.brp_states.append(states.clone())
            self.brp_at.append(len(self.rollouts))  # after this many roll-outs
            self.brp_sens.append(k.get("sens"))
            self.brp_steps.append(k.get("step"))
            children, targets = real_brp(center, states, *a, **k)
            self.children.append([flat(c) for c in children])
            return children, targets

        def set_actors(learner, actors):
            self.actors_set.append([flat(a) for a in actors])
            return real_set(learner, actors)

        def targets(*a, **k):
            self.btt_targets.append(real_targets(*a, **k))
            return self.btt_targets[-1]

        def evaluate(env, actor, episodes):
            self.evaluated.append(flat(actor))
            return real_evaluate(env, actor, episodes)

        monkeypatch.setattr(bel, "rollout", rollout)
        monkeypatch.setattr(td3.TD3, "train", train)
        monkeypatch.setattr(bel, "brp", perturb_center)
        monkeypatch.setattr(td3.TD3, "set_actors", set_actors)
        monkeypatch.setattr(bel, "stratified_targets", targets)
        monkeypatch.setattr(plumbing, "evaluate", evaluate)

    def iterations(self, n):
        """The roll-outs grouped by iteration: n offspring each."""
        return [self.rollouts[k:k + n] for k in range(0, len(self.rollouts), n)]


def hand_recombination(episodes):
    """Section 4.1 by hand: sum_r w_r theta_(r), offspring ranked by the returns of their own
    roll-outs (best first), as an Actor."""
    returns = [ret for _, ret, _ in episodes]
    ranked = sorted(range(len(episodes)), key=lambda i: -returns[i])
    w = hand_rank_weights(len(episodes))
    theta = sum(w[r] * flat(episodes[i][0]).double() for r, i in enumerate(ranked))
    center = copy.deepcopy(episodes[0][0])
    torch.nn.utils.vector_to_parameters(theta.float(), center.parameters())
    return center, theta


def hand_eq8(q1, pi, obs, center, targets, sigma, alpha):
    """Eq. 8 per member by hand: -mean Q1 + alpha * (-ln N(d; target, sigma)), d of eq. 7."""
    with torch.no_grad():
        losses = []
        for i, target in enumerate(targets):
            d = float(torch.sqrt(((pi[i].double() - center(obs[i]).double()) ** 2).mean()))
            nll = 0.5 * ((d - target) / sigma) ** 2 + math.log(sigma * math.sqrt(2 * math.pi))
            losses.append(-float(q1[i].double().mean()) + alpha * nll)
    return losses


def test_the_loop_hands_each_component_the_right_values(tmp_path, monkeypatch):
    """Figure 1 as the loop runs it, checked against hand computations of what passed through:
    each generation's center is the rank-weighted sum (weights written here) of the very offspring
    rolled out in that generation, ranked by their own returns; BRP perturbs that center, with
    --brp-step and eq. 5's Sens of that center on BRP's own states, and it is the one evaluated and
    saved; BRP's offspring are the learners' new actors; once a center
    exists, the actor loss given to TD3.train is eq. 8 toward that center with the BTT targets
    drawn at its tell; before, eq. 4 (no loss given); every iteration trains lambda x the mean
    length of the last roll-outs, starting from BRP's offspring, and the actors rolled out are the
    members' actors as that training left them; every offspring explores from its own env state with
    its own noise; and every offspring's episode lands in the shared buffer, in order."""
    trace, agents = LoopTrace(monkeypatch), []
    real_td3 = bel.TD3
    monkeypatch.setattr(bel, "TD3", lambda *a, **k: agents.append(real_td3(*a, **k)) or agents[-1])
    n, sigma, alpha, btt_max, expl = 3, 0.2, 0.5, 0.6, 0.15  # none of them the default: each must reach its component
    run_dir = tiny_run(tmp_path, "--n-offspring", str(n), "--total-steps", "2200", "--sigma", str(sigma),
                       "--alpha", str(alpha), "--brp-step", "floor", "--btt-max-delta", str(btt_max), "--expl-noise",
                       str(expl), "--policy-noise", "0.3", "--noise-clip", "0.4", "--gamma", "0.9", "--tau", "0.05")
    iterations = trace.iterations(n)
    assert trace.brp_steps == ["floor"] * 3 and all(len(s) == 64 for s in trace.brp_states)  # TINY's --brp-states
    agent, = agents
    assert (agent.gamma, agent.tau) == (0.9, 0.05)
    assert float(agent.policy_noise) == pytest.approx(0.3) and float(agent.noise_clip) == pytest.approx(0.4)
    for targets in trace.btt_targets:
        check_stratified(targets, n, btt_max)
    seeds = plumbing.stream_seeds(0, n)  # offspring i's exploration stream is word 2i: its first episode replayed
    for i, (actor, _, rows) in enumerate(iterations[0]):
        gen = torch.Generator().manual_seed(seeds[2 * i])
        z = torch.stack([torch.randn(6, generator=gen) for _ in range(len(rows))])
        with torch.no_grad():
            torch.testing.assert_close(rows[:, 17:23], torch.clamp(actor(rows[:, :17]) + expl * z, -1, 1), rtol=0, atol=1e-6)
    assert len(iterations) == 3 and len(trace.trains) == 3 and len(trace.brp_centers) == 3
    assert len(trace.evaluated) == 4  # after the warm-up, then after each iteration
    g = torch.Generator().manual_seed(0)
    for k, episodes in enumerate(iterations):
        center, theta = hand_recombination(episodes)
        torch.testing.assert_close(flat(trace.brp_centers[k]).double(), theta, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(trace.brp_sens[k].double(), brute_force_sensitivity(center, trace.brp_states[k]),
                                   rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(trace.evaluated[k + 1].double(), theta, rtol=1e-6, atol=1e-6)
        assert all(torch.equal(a, c) for a, c in zip(trace.actors_set[k], trace.children[k]))
        before, after = trace.trained[k]
        for i, (actor, _, _) in enumerate(episodes):
            assert torch.equal(flat(actor), after[i]) and not torch.allclose(flat(actor), before[i])
            assert k == 0 or torch.equal(before[i], trace.children[k - 1][i])
        with torch.no_grad():  # the noise added at each step, where the action was not clipped to the bounds
            noise = [rows[:200, 17:23] - actor(rows[:200, :17]) for actor, _, rows in episodes]
        inside = [rows[:200, 17:23].abs() < 1 for _, _, rows in episodes]
        for i in range(n):
            for j in range(i):
                assert not torch.equal(episodes[i][2][0, :17], episodes[j][2][0, :17])  # the reset states
                both = inside[i] & inside[j]
                assert both.sum() > 100 and not torch.allclose(noise[i][both], noise[j][both], atol=1e-4)
        n_steps, loss = trace.trains[k]
        assert n_steps == (n * 200 if k == 0 else round(np.mean([len(rows) for _, _, rows in iterations[k - 1]]) * n))
        if k == 0:
            assert loss is None
            continue
        previous, _ = hand_recombination(iterations[k - 1])
        q1, pi = torch.randn(n, 16, 1, generator=g), torch.rand(n, 16, 6, generator=g) * 2 - 1
        obs = torch.randn(n, 16, 17, generator=g)
        got = loss(q1, pi, obs).tolist()
        assert got == pytest.approx(hand_eq8(q1, pi, obs, previous, trace.btt_targets[k - 1], sigma, alpha),
                                    rel=1e-5, abs=1e-5)
    saved, _ = load_center(run_dir)
    assert torch.equal(flat(saved), trace.evaluated[-1])
    buffer = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["buffer"]
    rolled = torch.cat([rows for _, _, rows in trace.rollouts])
    assert buffer["size"] == 400 + len(rolled) and torch.equal(buffer["data"][400:], rolled)


def test_the_loop_where_episodes_end_early(tmp_path, monkeypatch, capsys):
    """Hopper's episodes end early and unevenly (mostly under 60 steps, the limit is 200), so an
    iteration no longer ends a generation. Checked against the traced roll-outs: each iteration
    trains lambda x the mean length of the last roll-outs (first the warm-up's completed episodes);
    a tell (BRP) comes at the first iteration whose updates since the last tell reach lambda x 200;
    an evaluation at the first iteration end at or past each multiple of --eval-every; and
    population.csv's trained divergence is eq. 7 between each offspring and the center it was
    trained toward. kill -9 after a checkpoint taken inside a generation, then --resume: the
    uninterrupted run's files."""
    trace = LoopTrace(monkeypatch)
    n, limit, every, total = 2, 200, 150, 1400
    hopper = ["--env", "Hopper-v4", "--n-offspring", str(n), "--total-steps", str(total), "--eval-every", str(every)]
    whole = tiny_run(tmp_path / "whole", *hopper)
    lengths = [[len(rows) for _, _, rows in it] for it in trace.iterations(n)]
    ended = (400 + np.cumsum([sum(it) for it in lengths])).tolist()
    marks = [m for m in range(every, total + 1, every) if m > 400] + [total]  # the warm-up's evaluation at 400
    evals = [400] + sorted({min(s for s in ended if s >= m) for m in marks})
    tells = [at // n - 1 for at in trace.brp_at]  # iterations after which BRP ran
    kill_step = next((s for s in evals[1:-1] if ended.index(s) not in tells), None)  # a checkpoint inside a generation
    assert kill_step is not None, (evals, tells)

    kill_at(TINY + hopper + ["--out", str(tmp_path / "killed")], f"steps {kill_step}/").join()
    run_dir = str(tmp_path / "killed" / os.listdir(tmp_path / "killed")[0])
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert state["generation"]["since_tell"] > 0  # inside a generation
    # The warm-up's episodes from this checkpoint's buffer, which has not wrapped yet (the final one may have).
    # Random actions topple Hopper long before 200 steps, so every warm-up episode ends in a termination.
    ends = torch.nonzero(state["buffer"]["data"][:400, -1]).flatten().tolist()
    completed = np.diff([-1, *ends]).tolist()

    expected, hand_tells, since = [], [], 0
    for k in range(len(lengths)):
        expected.append(round(np.mean(completed if k == 0 else lengths[k - 1]) * n))
        since += expected[-1]
        if since >= n * limit:
            hand_tells.append(k)
            since = 0
    assert [s for s, _ in trace.trains] == expected
    assert tells == hand_tells
    assert len(set(expected)) > 2 and len(tells) >= 2 and len(tells) < len(lengths) - 2

    assert [int(r["steps"]) for r in read_rows(whole, "eval.csv")] == evals and len(trace.evaluated) == len(evals)

    rows = read_rows(whole, "population.csv")
    for j, k in enumerate(tells):
        logged = [r["trained_divergence"] for r in rows if int(r["generation"]) == j]
        if j == 0:
            assert logged == [""] * n  # generation 0 was not trained toward a center
            continue
        hand = [eq7_numpy(actor, trace.brp_centers[j - 1], trace.brp_states[j]) for actor, _, _ in trace.iterations(n)[k]]
        assert [float(x) for x in logged] == pytest.approx(hand, rel=1e-5)

    capsys.readouterr()
    bel.main(["--resume", run_dir])
    assert f"resuming at {kill_step} env steps" in capsys.readouterr().out
    for name in ("eval.csv", "population.csv", "generations.csv"):
        assert read_rows(run_dir, name) == read_rows(whole, name)
    a, _ = load_center(whole)
    b, _ = load_center(run_dir)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def test_the_ensemble_evaluates_its_fittest_offspring(tmp_path, monkeypatch):
    """TD3-Ensemble (section 5.3): no recombination; each evaluation is of the offspring with the
    highest return in that iteration's roll-outs (the argmax computed here)."""
    trace = LoopTrace(monkeypatch)
    n = 3
    bel.train(bel.parse_args(ENSEMBLE_TINY + ["--out", str(tmp_path), "--n-offspring", str(n), "--total-steps", "1600"]))
    iterations = trace.iterations(n)
    assert len(iterations) == 2 and len(trace.evaluated) == 3 and not trace.brp_centers
    assert all(loss is None for _, loss in trace.trains)
    for episodes, evaluated in zip(iterations, trace.evaluated[1:]):
        best = int(np.argmax([ret for _, ret, _ in episodes]))
        assert torch.equal(evaluated, flat(episodes[best][0]))
        assert not any(torch.equal(evaluated, flat(a)) for i, (a, _, _) in enumerate(episodes) if i != best)


def test_distillation_is_handed_the_rolled_out_offspring_and_their_returns(tmp_path, monkeypatch):
    """--recombine distill (Figure 3's ablation) runs end to end: eq. 9 gets the offspring rolled out
    in that generation, in order, with the returns of their own roll-outs; its student starts from
    the center (first the random actor of the init seed, built here) and becomes the center BRP
    perturbs."""
    trace, handed = LoopTrace(monkeypatch), []
    real_distill = bel.distill

    def distill(center, actors, returns, states, **k):
        given = flat(center)
        student = real_distill(center, actors, returns, states, **k)
        handed.append((given, [flat(a) for a in actors], list(returns), flat(student)))
        return student

    monkeypatch.setattr(bel, "distill", distill)
    n = 3
    run_dir = tiny_run(tmp_path, "--recombine", "distill", "--n-offspring", str(n), "--total-steps", "1600")
    iterations = trace.iterations(n)
    assert len(handed) == len(iterations) == 2
    assert int(read_eval(run_dir)[-1]["generation"]) == 2
    assert [r["generation"] for r in read_rows(run_dir, "population.csv") if r["brp_target"]] == ["1"] * n
    torch.manual_seed(plumbing.stream_seeds(0, n)[2 * n])  # the init seed
    starts = [flat(Actor(17, 6, -np.ones(6), np.ones(6), (16, 16)))] + [flat(c) for c in trace.brp_centers[:-1]]
    for (given, actors, returns, student), episodes, center, start in zip(handed, iterations, trace.brp_centers, starts):
        assert returns == [ret for _, ret, _ in episodes]
        assert all(torch.equal(a, flat(e[0])) for a, e in zip(actors, episodes))
        assert torch.equal(given, start) and not any(torch.allclose(given, a) for a in actors)
        assert torch.equal(flat(center), student) and not torch.allclose(student, given)


@pytest.fixture(scope="module")
def td3_run(tmp_path_factory):
    return background_runs("td3_run", tmp_path_factory)[0]


@pytest.fixture(scope="module")
def ensemble_run(tmp_path_factory):
    return background_runs("ensemble_run", tmp_path_factory)[0]


def test_td3_baseline_end_to_end(td3_run):
    """python td3_baseline.py writes the same eval.csv format, one row per --eval-every steps, and a loadable actor."""
    run_dir = td3_run
    assert "__td3__" in run_dir
    rows = read_eval(run_dir)
    assert list(rows[0]) == ["steps", "generation", "updates", "wall_time", "update_time", "return_mean", "return_std"]
    assert [int(r["steps"]) for r in rows] == [500, 1000, 1500]
    # policy delay 2: one actor step per two critic steps, updates counted per critic step from step 500
    assert int(rows[-1]["updates"]) == 1000
    actor, cfg = load_center(run_dir)
    assert cfg["lr"] == 3e-4 and cfg["policy_delay"] == 2 and cfg["algo"] == "td3"


class EverySecondEpisodeEndsAt(gym.Wrapper):
    """Terminates every second episode at a chosen step; the others run to the time limit. Records
    each step's (terminated, truncated)."""

    def __init__(self, env, step):
        super().__init__(env)
        self.stop, self.t, self.episode, self.flags = step, 0, -1, []

    def reset(self, **kwargs):
        self.t, self.episode = 0, self.episode + 1
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        term = term or (self.episode % 2 == 1 and self.t == self.stop)
        self.flags.append((term, trunc))
        return obs, r, term, trunc, info


def test_td3_baseline_loop_by_hand(tmp_path, monkeypatch):
    """Fujimoto's loop on Pendulum (bounds +-2, so max_action 2), with terminations and time-limit
    truncations: exactly --start-steps random actions, then exploration noise of std 0.1 x 2; the
    learner's target noise 0.2 x 2 clipped at 0.5 x 2; one actor step per two critic steps; and
    the buffer's done flag is the env's `terminated`, 0 at a truncation (the target bootstraps)."""
    envs, agents, randoms, stds, actor_steps = [], [], [], [], []
    real_make, real_random, real_noisy, real_update = td3_baseline.make_env, td3_baseline.random_action, \
        td3_baseline.noisy_action, td3.TD3.update

    def make_env(env_id, max_episode_steps=None):
        envs.append(EverySecondEpisodeEndsAt(real_make(env_id, max_episode_steps), 35))
        return envs[-1]

    def make_agent(*a, **k):
        agents.append(td3.TD3(*a, **k))
        return agents[-1]

    def random_action(*a):
        randoms.append(1)
        return real_random(*a)

    def noisy_action(action, std, space, generator):
        stds.append(std.clone())
        return real_noisy(action, std, space, generator)

    def update(agent, batch, noise, actor_loss=None):
        before = flat(agent.actor)
        out = real_update(agent, batch, noise, actor_loss)
        actor_steps.append(not torch.equal(before, flat(agent.actor)))
        return out

    for name, spy in [("make_env", make_env), ("TD3", make_agent), ("random_action", random_action),
                      ("noisy_action", noisy_action)]:
        monkeypatch.setattr(td3_baseline, name, spy)
    monkeypatch.setattr(td3.TD3, "update", update)
    # Episodes of 50, 35, 50, ... steps: the run ends with an episode, where its last checkpoint is written.
    run_dir = td3_baseline.main(["--env", "Pendulum-v1", "--max-episode-steps", "50", "--total-steps", "255",
                                 "--start-steps", "85", "--eval-every", "255", "--eval-episodes", "1",
                                 "--hidden", "8,8", "--batch-size", "8", "--threads", "1", "--out", str(tmp_path)])
    assert len(randoms) == 85 and len(stds) == 170
    assert all(torch.equal(s, torch.tensor([0.1 * (2.0 - -2.0) / 2])) for s in stds)
    agent, = agents
    assert agent.policy_noise.tolist() == pytest.approx([0.4]) and agent.noise_clip.tolist() == pytest.approx([1.0])
    assert actor_steps == [k % 2 == 1 for k in range(170)]
    flags = envs[0].flags
    assert any(term for term, _ in flags) and any(trunc for _, trunc in flags)
    stored = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["buffer"]["data"][:, -1]
    assert stored.tolist() == [float(term) for term, _ in flags]


def test_bel_loop_on_bounds_not_one_by_hand(tmp_path, monkeypatch):
    """BEL on Pendulum (bounds +-2), with terminations and time-limit truncations: exploration noise
    of std 0.1 and the learner's target noise 0.2 clipped at 0.5, the authors' absolute values (not
    times max_action); and the shared buffer's done flag is the env's `terminated`, 0 at a
    truncation, row for row over the warm-up and every offspring's roll-out."""
    made, agents, stds, flags = [], [], [], []
    real_make, real_noisy = bel.make_env, plumbing.noisy_action

    def make_env(env_id, max_episode_steps=None):
        made.append(EverySecondEpisodeEndsAt(real_make(env_id, max_episode_steps), 35))
        if len(made) != 2:  # the warm-up env, then the evaluation env (its steps never enter the buffer), then the offspring's
            made[-1].flags = flags  # one list: the steps in the order they happened
        return made[-1]

    def make_agent(*a, **k):
        agents.append(td3.TD3(*a, **k))
        return agents[-1]

    def noisy_action(action, std, space, generator):
        stds.append(std)
        return real_noisy(action, std, space, generator)

    monkeypatch.setattr(bel, "make_env", make_env)
    monkeypatch.setattr(bel, "TD3", make_agent)
    monkeypatch.setattr(plumbing, "noisy_action", noisy_action)
    # Warm-up 35 + 50 + 15 steps, then iterations of two 35-step and two 50-step episodes: 340 in all, no wrap-around.
    run_dir = bel.train(bel.parse_args(["--env", "Pendulum-v1", "--max-episode-steps", "50", "--n-offspring", "2",
                                        "--warmup-steps", "100", "--total-steps", "340", "--eval-every", "340",
                                        "--eval-episodes", "1", "--hidden", "8,8", "--batch-size", "8", "--threads", "1",
                                        "--out", str(tmp_path)]))
    assert len(made) == 4 and len(made[1].flags) > 0
    assert len(stds) == 240 and all(float(s) == pytest.approx(0.1) for s in stds)
    agent, = agents
    assert float(agent.policy_noise) == pytest.approx(0.2) and float(agent.noise_clip) == pytest.approx(0.5)
    assert any(term for term, _ in flags) and any(trunc for _, trunc in flags)
    buffer = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["buffer"]
    assert buffer["size"] == len(flags) == 340
    assert buffer["data"][:340, -1].tolist() == [float(term) for term, _ in flags]


def test_td3_baseline_draws_each_stream_from_its_own_seed_word(tmp_path):
    """td3_baseline.py --seed 3 on Pendulum (bounds +-2), random start steps only: the networks are
    those that torch's global seed set to word 0 of SeedSequence(3) builds, the random actions are
    uniform draws of a generator seeded with word 1, and the training env is reset with word 2 (and
    then without a seed), transition by transition over two episodes. (Word 3, the evaluation env's:
    test_evaluation_is_the_saved_policy_without_noise_on_the_eval_seeds.)"""
    words = [int(w) for w in np.random.SeedSequence(3).generate_state(4)]
    run_dir = td3_baseline.main(["--env", "Pendulum-v1", "--seed", "3", "--max-episode-steps", "30",
                                 "--total-steps", "60", "--start-steps", "60", "--eval-every", "60",
                                 "--eval-episodes", "1", "--hidden", "8,8", "--threads", "1", "--out", str(tmp_path)])
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    torch.manual_seed(words[0])
    fresh = td3.TD3(3, 1, [-2.0], [2.0], (8, 8))
    for net in ("actor", "critic"):
        built, run = getattr(fresh, net).state_dict(), state["learner"][net]
        assert built.keys() == run.keys() and all(torch.equal(built[k], run[k]) for k in built), net
    gen, env, rows = torch.Generator().manual_seed(words[1]), gym.make("Pendulum-v1", max_episode_steps=30), []
    for episode in range(2):
        obs, done = env.reset(seed=words[2] if episode == 0 else None)[0], False
        while not done:
            action = -2.0 + 4.0 * torch.rand(1, generator=gen)
            next_obs, reward, terminated, truncated, _ = env.step(action.numpy())
            rows.append(np.concatenate([obs, action.numpy(), [reward], next_obs, [float(terminated)]]))
            obs, done = next_obs, terminated or truncated
    assert state["buffer"]["size"] == 60
    assert torch.equal(state["buffer"]["data"], torch.tensor(np.array(rows), dtype=torch.float32))


def test_td3_baseline_incomplete_checkpoint_is_one_line_and_exit_2(td3_run, tmp_path, capsys):
    import shutil
    run_dir = str(tmp_path / "run")
    shutil.copytree(td3_run, run_dir)
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    state = torch.load(ckpt, weights_only=False)
    del state["learner"]["critic"]
    torch.save(state, ckpt)
    code, err = exit_lines(td3_baseline.main, ["--resume", run_dir], capsys)
    assert code == 2 and len(err) == 1 and "is incomplete (KeyError 'critic')" in err[0]


def test_ensemble_end_to_end(ensemble_run):
    """--ensemble: the same learners and buffer, no generations, no population rows."""
    run_dir = ensemble_run
    assert "__td3-ensemble__" in run_dir
    rows = read_eval(run_dir)
    assert {r["generation"] for r in rows} == {"0"} and int(rows[-1]["steps"]) >= 1400
    assert read_rows(run_dir, "population.csv") == []


@pytest.mark.parametrize("run, members", [("first_run", 2), ("ensemble_run", 2), ("td3_run", 0)])
def test_evaluation_is_the_saved_policy_without_noise_on_the_eval_seeds(run, members, request):
    """Section 5.3's protocol: the last row of eval.csv is the mean and std over --eval-episodes of
    the saved policy (BEL: the center; --ensemble: its fittest offspring; TD3: its actor), run
    without noise in an env seeded once with the evaluation stream's seed (the run seed's
    SeedSequence word after the offspring's 2 per member and 3 more: init, minibatches, warm-up or
    training env), whose earlier evaluation episodes took the resets before, and nothing else."""
    run_dir = request.getfixturevalue(run)
    actor, cfg = load_center(run_dir)
    rows = read_eval(run_dir)
    eval_seed = int(np.random.SeedSequence(cfg["seed"]).generate_state(2 * members + 4)[2 * members + 3])
    env = gym.make(cfg["env"], max_episode_steps=cfg["max_episode_steps"])
    env.reset(seed=eval_seed)
    for _ in range((len(rows) - 1) * cfg["eval_episodes"]):
        env.reset()
    returns = []
    for _ in range(cfg["eval_episodes"]):
        obs, done, total = env.reset()[0], False, 0.0
        while not done:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    assert (rows[-1]["return_mean"], rows[-1]["return_std"]) == (f"{np.mean(returns):.6f}", f"{np.std(returns):.6f}")


def test_play_prints_the_center_returns(first_run, capsys):
    """--play: one line per episode of the saved center without noise, then their mean and std;
    the first episode's return is that of a roll-out written here (the env seeded with --seed 0)."""
    bel.main(["--play", first_run, "--episodes", "3"])
    out = capsys.readouterr().out.splitlines()
    returns = [float(re.fullmatch(r"episode (\d): return (-?[\d.]+)", line).group(2)) for line in out[:3]]
    mean, std = re.search(r": (-?[\d.]+) \+- ([\d.]+) over 3 episodes$", out[3]).groups()
    # each printed value is rounded to 0.1
    assert float(mean) == pytest.approx(np.mean(returns), abs=0.1) and float(std) == pytest.approx(np.std(returns), abs=0.1)
    actor, cfg = load_center(first_run)
    env = gym.make(cfg["env"], max_episode_steps=cfg["max_episode_steps"])
    env.reset(seed=0)  # --seed 0 seeds the env; each episode then starts with a plain reset
    obs, _ = env.reset()
    total, done = 0.0, False
    while not done:
        with torch.no_grad():
            obs, reward, terminated, truncated, _ = env.step(actor(torch.as_tensor(obs, dtype=torch.float32)).numpy())
        total, done = total + reward, terminated or truncated
    assert f"{total:.1f}" == f"{returns[0]:.1f}"


def test_plot_groups_runs_and_tables_final_and_best(first_run, seed1_run, tmp_path):
    """plot.py: one table row per (env, algorithm) with final and best returns as mean +- std over
    seeds, computed here by hand from eval.csv; PNGs when matplotlib is there, else a clear message."""
    import plot
    out = tmp_path / "plots"
    try:
        plot.main([first_run, seed1_run, "--out", str(out)])
        has_mpl = True
    except SystemExit as e:
        assert e.code == 1
        has_mpl = False
    table = (out / "results.md").read_text().splitlines()
    assert len(table) == 3 and "| HalfCheetah-v4 | bel | 0-1 |" in table[2]
    runs = [[float(r["return_mean"]) for r in read_eval(d)] for d in (first_run, seed1_run)]
    final, best = np.array([r[-1] for r in runs]), np.array([max(r) for r in runs])
    cells = [c.strip() for c in table[2].split("|")[1:-1]]
    assert cells[4:7] == [f"{final.mean():.1f} ± {final.std():.1f}", f"{best.mean():.1f} ± {best.std():.1f}",
                          f"{final[0]:.1f} / {final[1]:.1f}"]
    minutes = np.mean([float(read_eval(d)[-1]["wall_time"]) for d in (first_run, seed1_run)]) / 60
    head = git_in(HERE, "rev-parse", "HEAD").stdout.strip()[:7]
    dirty = "+dirty" if git_in(HERE, "status", "--porcelain", "--untracked-files=no").stdout.strip() else ""
    assert cells[7] == f"{minutes:.0f} min" and cells[8] == (head + dirty if head else "not recorded")
    assert (out / "learning_curves.png").exists() == has_mpl
    assert (out / "diversity.png").exists() == has_mpl


def test_plot_until_reads_a_run_as_it_stood_then(first_run, tmp_path, capsys):
    """plot.py --until N: the table's final, best and wall time are those of the evaluations whose
    grid step (a multiple of --eval-every) is at most N, taken here by hand from eval.csv; the
    generations and offspring are those logged by that evaluation's env step, a run that ends before
    N is read at its end with a line that says so, and a bad N gets one line and exit 2."""
    import plot
    rows = read_eval(first_run)
    every = json.load(open(os.path.join(first_run, "config.json")))["eval_every"]
    until = int(rows[1]["steps"]) // every * every + every // 2  # between the 2nd and 3rd evaluations
    kept = [r for r in rows if int(r["steps"]) // every * every <= until]
    assert 0 < len(kept) < len(rows)
    run = plot.load_run(first_run, until)
    cells = [c.strip() for c in plot.table(plot.group_runs([run])).splitlines()[2].split("|")[1:-1]]
    returns = [float(r["return_mean"]) for r in kept]
    assert cells[3] == str(int(kept[-1]["steps"]) // every * every)
    assert cells[4:6] == [f"{returns[-1]:.1f} ± 0.0", f"{max(returns):.1f} ± 0.0"]
    assert cells[7] == plot.format_hours(float(kept[-1]["wall_time"]))
    logged = [int(g["env_steps"]) for g in read_rows(first_run, "generations.csv")]
    assert [int(g["env_steps"]) for g in run["generations"]] == [s for s in logged if s <= int(kept[-1]["steps"])]
    assert 0 < len(run["generations"]) < len(logged) and run["center"] is None
    n = json.load(open(os.path.join(first_run, "config.json")))["n_offspring"]  # a tell logs n offspring, one center
    assert len(run["population"]) == n * len(run["generations"])
    total = json.load(open(os.path.join(first_run, "config.json")))["total_steps"]
    capsys.readouterr()
    try:  # between two evaluations: read at the earlier, with no line (the run goes on past it)
        plot.main([first_run, "--until", str(until), "--out", str(tmp_path / "between")])
    except SystemExit as e:
        assert e.code == 1
    assert "ends at" not in capsys.readouterr().err
    try:
        plot.main([first_run, "--until", str(10 * total), "--out", str(tmp_path / "past")])
    except SystemExit as e:  # no matplotlib: the table is written and printed all the same
        assert e.code == 1
    out = capsys.readouterr()
    assert out.err.splitlines()[0] == (f"plot.py: {first_run} ends at {total} env steps, before --until {10 * total}: "
                                       "read at its last evaluation")
    assert f"| {total} | {float(rows[-1]['return_mean']):.1f} ± 0.0 |" in out.out
    for bad in ("0", "-5"):
        with pytest.raises(SystemExit) as e:
            plot.main([first_run, "--until", bad, "--out", str(tmp_path)])
        assert e.value.code == 2


def test_plot_until_updates_reads_runs_per_gradient_step(tmp_path, capsys):
    """plot.py --until-updates N: each run at its last evaluation whose updates in all (eval.csv's
    updates times the learners: TD3-Ensemble's 5, TD3's 1) are at most N, worked out here by hand;
    a run that ends below N is read at its end with a line that says so. A budget below a run's first
    evaluation, a config without n_offspring, N <= 0 and --until beside it: one line each."""
    import plot
    steps = [100, 200, 300, 400]
    fake_run(tmp_path, 0, steps, [1.0, 2.0, 3.0, 4.0], updates=[0, 100, 200, 300], algo="td3")
    fake_run(tmp_path, 0, steps, [5.0, 6.0, 7.0, 8.0], updates=[0, 40, 80, 120], algo="td3-ensemble")  # 0/200/400/600 in all
    runs = [str(tmp_path / d) for d in sorted(os.listdir(tmp_path))]

    def rows(budget):
        try:
            plot.main([*runs, "--until-updates", str(budget), "--out", str(tmp_path / "out")])
        except SystemExit as e:  # no matplotlib: the table is written all the same
            assert e.code == 1
        table = (tmp_path / "out" / "results.md").read_text().splitlines()[2:]
        return [tuple(c.strip() for c in line.split("|")[2:7]) for line in table], capsys.readouterr().err
    table, err = rows(300)
    assert table == [("td3", "0", "400", "4.0 ± 0.0", "4.0 ± 0.0"), ("td3-ensemble", "0", "200", "6.0 ± 0.0", "6.0 ± 0.0")]
    assert "ends at" not in err
    table, err = rows(500)
    assert table == [("td3", "0", "400", "4.0 ± 0.0", "4.0 ± 0.0"), ("td3-ensemble", "0", "300", "7.0 ± 0.0", "7.0 ± 0.0")]
    assert f"plot.py: {runs[0]} ends at 300 updates in all, before --until-updates 500: read at its last evaluation" in err
    table, err = rows(800)
    assert table[1] == ("td3-ensemble", "0", "400", "8.0 ± 0.0", "8.0 ± 0.0")
    assert f"plot.py: {runs[1]} ends at 600 updates in all, before --until-updates 800: read at its last evaluation" in err
    late = fake_run(tmp_path, 1, [100, 200], [1.0, 2.0], updates=[50, 150], algo="td3")
    with pytest.raises(SystemExit, match=rf"^plot\.py: error: {re.escape(late)} has no evaluation at or before --until-updates 10$"):
        plot.load_run(late, until_updates=10)
    cfg = json.load(open(os.path.join(runs[1], "config.json")))
    json.dump({k: v for k, v in cfg.items() if k != "n_offspring"}, open(os.path.join(runs[1], "config.json"), "w"))
    with pytest.raises(SystemExit, match=r"is not a complete run folder \(config\.json has no n_offspring\)"):
        plot.load_run(runs[1])
    for argv, message in ((["--until-updates", "0"], "--until-updates must be a positive number of gradient updates, got 0"),
                          (["--until-updates", "5", "--until", "5"], "--until and --until-updates each set the budget: give one")):
        code, err = exit_lines(plot.main, [runs[0], *argv], capsys)
        assert code == 2 and err == [f"plot.py: error: {message}"], err


def test_plot_leaves_out_a_run_before_its_first_evaluation(first_run, tmp_path, capsys):
    """A run folder whose eval.csv has its header alone: left out with a note, the table made of the
    others; with no other run, one line alone and exit 2. An --out it cannot write (results.md or a PNG): one line."""
    import plot
    young = tmp_path / "young"
    shutil.copytree(first_run, young)
    with open(young / "eval.csv") as f:
        header = f.readline()
    (young / "eval.csv").write_text(header)
    try:
        plot.main([str(young), first_run, "--out", str(tmp_path / "out")])
    except SystemExit as e:  # no matplotlib: the table is written and printed all the same
        assert e.code == 1
    out = capsys.readouterr()
    assert f"{young} has no evaluation yet; left out" in out.err
    rows = [r for r in out.out.splitlines() if r.startswith("| HalfCheetah-v4")]
    assert len(rows) == 1 and f"{float(read_eval(first_run)[-1]['return_mean']):.1f} ± 0.0" in rows[0]
    code, err = exit_lines(plot.main, [str(young), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and err == [f"plot.py: error: {young} has no evaluation yet"]
    shutil.copytree(young, tmp_path / "young2")
    code, err = exit_lines(plot.main, [str(young), str(tmp_path / "young2"), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and err == ["plot.py: error: none of the 2 runs has an evaluation yet"]
    (tmp_path / "file").write_text("")
    code, err = exit_lines(plot.main, [first_run, "--out", str(tmp_path / "file" / "sub")], capsys)
    assert code == "plot.py: error: cannot write " + str(tmp_path / "file" / "sub") + "/results.md (Not a directory); give another --out"
    if importlib.util.find_spec("matplotlib"):
        (tmp_path / "pngs" / "learning_curves.png").mkdir(parents=True)
        code, err = exit_lines(plot.main, [first_run, "--out", str(tmp_path / "pngs")], capsys)
        assert code == (f"plot.py: error: cannot write {tmp_path}/pngs/learning_curves.png (Is a directory); results.md "
                        "was written; give another --out")


def config_with(**change):
    """A damage: config.json's text with `change` made."""
    return lambda text: json.dumps({**json.loads(text), **change})


def last_cell(text, k, value):
    """A CSV's text with the k-th field of its last row replaced."""
    lines = text.splitlines()
    cells = lines[-1].split(",")
    return "\n".join(lines[:-1] + [",".join(cells[:k] + [value] + cells[k + 1:])]) + "\n"


TD3_RESULT = os.path.join(HERE, "results", "halfcheetah-64-100k", "HalfCheetah-v4__td3__seed0")


@pytest.mark.parametrize("name, damage, message", [
    ("eval.csv", lambda text: "noise\nmore noise\n", "eval.csv line 2: steps is None"),
    ("eval.csv", lambda text: text.rstrip("\n").rsplit(",", 2)[0] + ",xyz,0.1\n", "return_mean is 'xyz'"),
    ("eval.csv", lambda text: text[:-20], "eval.csv line"),
    ("population.csv", lambda text: "noise\nmore noise\n", "population.csv line 2: generation is None"),
    ("config.json", lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "eval_every"}),
     "config.json has no eval_every"),
    ("config.json", lambda text: "[1, 2]", "config.json is not a JSON object"),
    ("config.json", lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "alpha"}),
     "config.json has no alpha"),
    ("eval.csv", lambda text: text.rstrip("\n").rsplit(",", 1)[0] + "\n", "eval.csv line 5 has fewer fields"),
    ("generations.csv", lambda text: last_cell(text, 2, "oops"), "generations.csv line 4: center_max_w1 is 'oops'"),
    ("population.csv", lambda text: last_cell(text, 2, ""), "population.csv line 7: brp_target is ''"),
    ("eval.csv", lambda text: last_cell(text, 5, "inf"), "eval.csv line 5: return_mean is 'inf'"),
    ("population.csv", lambda text: last_cell(text, 3, "nan"), "population.csv line 7: brp_divergence is 'nan'"),
    ("config.json", config_with(eval_every=0), "config.json has eval_every 0, where the run wrote a whole number >= 1"),
    ("config.json", config_with(eval_every="400"), 'config.json has eval_every "400", where'),
    ("config.json", config_with(seed=[0]), "config.json has seed [0], where the run wrote a whole number >= 0"),
    ("config.json", config_with(seed=True), "config.json has seed true, where"),
    ("config.json", config_with(algo=3), "config.json has algo 3, where the run wrote a string"),
    ("config.json", config_with(alpha="0.5"), 'config.json has alpha "0.5", where the run wrote a number'),
    ("config.json", config_with(git=None), "config.json has git null, where the run wrote a commit and whether it was dirty"),
    ("config.json", config_with(resumed_with="abc"), 'config.json has resumed_with "abc", where the run wrote a list of'),
    ("config.json", config_with(resumed_with=[{"commit": 5, "dirty": False}]), "config.json has resumed_with"),
    ("config.json", config_with(hidden=64), "config.json has hidden 64, where the run wrote a list of layer sizes"),
    ("config.json", config_with(hidden=[64, 0]), "config.json has hidden [64, 0], where"),
])
def test_plot_of_a_damaged_run_folder_is_one_line(first_run, name, damage, message, tmp_path, capsys):
    """A run folder whose files do not read as a run's (noise, a cell that is not a finite number or
    emptied, a cut-off last line, a config.json without what plot.py reads, or with a value of another
    type): one line naming the folder, before any file is written."""
    import plot
    run = tmp_path / "run"
    shutil.copytree(first_run, run)
    (run / name).write_text(damage((run / name).read_text()))
    code, err = exit_lines(plot.main, [str(run), "--out", str(tmp_path / "out")], capsys)
    assert code.startswith(f"plot.py: error: {run} is not a complete run folder (") and message in code, code
    assert not os.path.exists(tmp_path / "out")


@pytest.mark.skipif(not importlib.util.find_spec("matplotlib"), reason="the PNGs need matplotlib")
def test_plot_leaves_no_png_of_an_earlier_plot(first_run, tmp_path, capsys):
    """A TD3 run plotted into a folder where a BEL run's plot drew diversity.png and center_weights.png:
    those two, of a run not in the new table, are removed, and the line says so."""
    import plot
    plot.main([first_run, "--out", str(tmp_path)])
    assert {"diversity.png", "center_weights.png"} <= set(os.listdir(tmp_path))
    capsys.readouterr()
    plot.main([TD3_RESULT, "--out", str(tmp_path)])
    assert sorted(os.listdir(tmp_path)) == ["learning_curves.png", "results.md"]
    assert capsys.readouterr().out.splitlines()[-1] == (f"wrote {tmp_path}/results.md, learning_curves.png; removed the "
                                                        "earlier diversity.png and center_weights.png, of runs not in "
                                                        "this table")


def test_plot_of_bad_options_is_one_line_and_exit_2(first_run, tmp_path, capsys):
    """A bad option, one run given twice, a path that is no folder, an empty or repeated --weights-also, a
    --weights-also run that center_weights.png does not draw: one line, exit code 2."""
    import plot
    run = tmp_path / "run"
    for argv in (["--until", "abc", first_run], ["--bogus", first_run], [], [first_run, first_run + "/"]):
        code, err = exit_lines(plot.main, argv, capsys)
        assert code == 2 and len(err) == 1 and err[0].startswith("plot.py: error: "), err
    for argv, message in [([str(run / "nope")], f"{run}/nope is not a folder; give run folders written by bel.py or "
                                                 "td3_baseline.py"),
                          ([first_run, "--weights-also"], "argument --weights-also: expected at least one argument"),
                          ([first_run, "--weights-also", first_run, first_run + "/"], f"{first_run}/ is given twice to --weights-also"),
                          ([first_run, "--weights-also", TD3_RESULT], f"{TD3_RESULT} is a td3 run; --weights-also takes BEL runs")]:
        code, err = exit_lines(plot.main, argv + ["--out", str(tmp_path / "out")], capsys)
        assert code == 2 and len(err) == 1 and err[0].startswith(f"plot.py: error: {message}"), err


def test_plot_gives_a_row_per_network_size(checkpointed_runs, tmp_path, capsys, monkeypatch):
    """Two bel runs of seed 0 on one env, 16-16 and 8-8: not one row of two seeds 0 but a row per size,
    the size among the label's tags (after bf16 where it is there), each with its own run's final, in
    the table and the plots, the smaller size first; --compare takes those labels. Only where the sizes vary on that env. Runs
    of one size that differ in another setting are still refused, and a run without hidden among sizes."""
    import plot
    pyplot = argparse.Namespace()  # a stand-in, so that the plots' labels are checked without matplotlib too
    monkeypatch.setitem(sys.modules, "matplotlib", argparse.Namespace(use=lambda backend: None, pyplot=pyplot))
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", pyplot)
    drawn = {}
    monkeypatch.setattr(plot, "plot_curves", lambda plt, groups, path: drawn.update(curves=[a for _, a in groups]))
    for name in ("diversity", "center_weights"):
        monkeypatch.setattr(plot, f"plot_{name}", lambda plt, runs, path, name=name:
                            drawn.update({name: {r["algo"] for r in runs}}))
    plot.main([*checkpointed_runs, "--out", str(tmp_path / "out")])
    assert drawn == {"curves": ["bel (8-8)", "bel (16-16)"], **dict.fromkeys(("diversity", "center_weights"),
                                                                               {"bel (8-8)", "bel (16-16)"})}
    rows = [line.split(" | ") for line in (tmp_path / "out" / "results.md").read_text().splitlines()[2:]]
    finals = [f"{float(read_eval(d)[-1]['return_mean']):.1f}" for d in checkpointed_runs]
    assert [(r[1], r[2], r[6]) for r in rows] == [("bel (8-8)", "0", finals[1]), ("bel (16-16)", "0", finals[0])]
    capsys.readouterr()
    plot.main([*checkpointed_runs, "--compare", "bel (8-8)", "bel (16-16)"])
    assert capsys.readouterr().out.startswith("HalfCheetah-v4: bel (8-8) above bel (16-16) at ")
    runs = [plot.load_run(fake_run(tmp_path, seed, [100], [1.0], hidden=hidden, matmul="bf16", lr=lr))
            for seed, hidden, lr in ((0, [8, 8], 3e-4), (1, [8, 8], 1e-3), (0, [16, 16], 3e-4))]
    with pytest.raises(SystemExit, match=r"the td3 \(bf16, 8-8\) runs on Pendulum-v1 differ in lr \(0\.0003, 0\.001\)"):
        plot.group_runs(runs)
    elsewhere = plot.load_run(fake_run(tmp_path, 0, [100], [1.0], hidden=[8, 8], matmul="bf16", env="HalfCheetah-v4"))
    assert list(plot.group_runs(runs[::2] + [elsewhere])) == [
        ("HalfCheetah-v4", "td3 (bf16)"), ("Pendulum-v1", "td3 (bf16, 8-8)"), ("Pendulum-v1", "td3 (bf16, 16-16)")]
    unsized = plot.load_run(fake_run(tmp_path, 1, [100], [1.0], matmul="bf16"))
    with pytest.raises(SystemExit, match=rf"{re.escape(unsized['path'])}/config.json has no hidden, and other td3 \(bf16\) "
                                         "runs on Pendulum-v1 ran at other sizes; give plot.py the runs of one size"):
        plot.group_runs(runs[::2] + [unsized])


def test_plot_counts_a_seed_once(first_run, tmp_path, capsys):
    """The same run in two folders (copied twice, say): not one row of seeds 0, 0 but one line naming
    both folders; the same path given twice is refused too."""
    import plot
    copy = str(tmp_path / "copy")
    shutil.copytree(first_run, copy)
    code, err = exit_lines(plot.main, [first_run, copy, "--out", str(tmp_path / "out")], capsys)
    assert code == f"plot.py: error: {first_run} and {copy} are both the bel run on HalfCheetah-v4 of seed 0: give one of them"
    code, err = exit_lines(plot.main, [first_run, first_run, "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and err == [f"plot.py: error: {first_run} is given twice: each run counts once"]
    assert not os.path.exists(tmp_path / "out")


def test_plot_mechanisms_reads_what_brp_btt_and_the_rank_weights_did(tmp_path, capsys):
    """plot.py --mechanisms on a population.csv built here, each figure worked out by hand: 6 BRP
    offspring in 2 generations, 5 within eps (misses 0.001-0.006), held-out / target ratios 1..6
    (median 3.5; over targets above 0.05 the ratios 2, 3, 5, 6), steps and shares with known medians,
    trained = 2 x BTT target (correlation 1, mean |trained - target| = mean target), returns rising
    with the BRP target in one generation and falling in the other (Spearman +1, -1: 0 +- 1.00) and
    falling with the BTT target in both (-1 +- 0), so the best return is at the lowest BTT target in 2
    of 2; the center's widths and rare units from the last generations.csv row. eps is brp.brp's. A
    run without BRP and an older one without the step's columns give what they hold, a TD3 run its
    center.pt's largest |w| per weight matrix (biases left out); --mechanisms
    beside --compare, and a return that is not a number, are one line."""
    import inspect
    import brp
    import plot
    assert plot.EPS == inspect.signature(brp.brp).parameters["eps"].default
    brp_target = [0.02, 0.06, 0.1, 0.03, 0.08, 0.09]
    reached = [0.021, 0.064, 0.106, 0.03, 0.083, 0.09]
    ratio = [1, 2, 3, 4, 5, 6]
    btt = [0.9, 0.5, 0.2, 0.1, 0.4, 0.7]
    returns = [1, 2, 3, 3, 2, 1]
    steps, shares = [1, 2, 3, 4, 5, 10], [0.01, 0.02, 0.03, 0.04, 0.05, 0.5]
    bel_cfg = dict(algo="bel", alpha=1.0, brp_max_delta=0.1, recombine="linear", brp_step="authors", n_offspring=3)

    def bel_run(rows, header, generations=True, **cfg):
        run = fake_run(tmp_path, 0, [1000, 2000], [1.0, 2.0], **{**bel_cfg, **cfg})
        with open(os.path.join(run, "population.csv"), "w") as f:
            f.write(",".join(header) + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
        if generations:
            with open(os.path.join(run, "generations.csv"), "w") as f:
                f.write("generation,env_steps,center_max_w1,center_max_w2,center_max_w3,center_rare_units\n"
                        "1,2000,9,9,9,0.5\n2,3000,1.5,22.5,0.125,0.25\n")
        return run

    header = ["generation", "offspring", "brp_target", "brp_divergence", "brp_divergence_heldout", "brp_max_step",
              "brp_low_sens_share", "btt_target", "trained_divergence", "return"]
    first = [[0, i, "", "", "", "", "", "", "", 5] for i in range(3)]  # generation 0: no targets
    rows = first + [[1 + i // 3, i % 3, brp_target[i], reached[i], brp_target[i] * ratio[i], steps[i], shares[i], btt[i],
                     2 * btt[i], returns[i]] for i in range(6)]
    full = bel_run(rows, header)
    no_brp = bel_run(first + [[1 + i // 3, i % 3, 0.0, 0.0, 0.0, "", "", btt[i], 2 * btt[i], returns[i]] for i in range(6)],
                     header, brp_max_delta=0.0)
    old = bel_run([r[:4] + r[7:9] for r in rows], header[:4] + header[7:9], generations=False, brp_step="literal")
    td3 = fake_run(tmp_path, 0, [1000, 2000], [1.0, 2.0])
    actor = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    with torch.no_grad():
        actor[0].weight.fill_(0.5), actor[2].weight.fill_(-0.25), actor[2].bias.fill_(100.0)
        actor[0].weight[1, 2] = -7.5
    torch.save(actor.state_dict(), os.path.join(td3, "center.pt"))
    plot.main([full, no_brp, old, td3, "--mechanisms"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[:5] == [
        f"{full} (Pendulum-v1, bel, seed 0): 2 generations with targets, 6 offspring",
        "  BRP: 5 of 6 within 0.005 of the target (largest miss 0.00600); held-out divergence / target 3.50 at the "
        "median (1.00-6.00), 4.00 (2.00-6.00) over the 4 with a target above 0.05; largest step 3.5 at the median (10 at most), "
        "share on the least sensitive 1% 3.5% at the median (50.0% at most)",
        f"  BTT: divergence after training against its target, correlation 1.000, mean |trained - target| {sum(btt) / 6:.3f}",
        "  returns: rank correlation within a generation with the BRP target 0.00 ± 1.00, the BTT target -1.00 ± 0.00; "
        "best return at the lowest BTT target in 2 of 2 generations, at the highest in 0",
        "  center at 3000 env steps: largest |w| per layer 1.5 / 22.5 / 0.125; rare units on BRP's states 25.0%"], lines
    assert lines[5:] == [  # in the table's row order
        f"{old} (Pendulum-v1, bel (literal eq. 6), seed 0): 2 generations with targets, 6 offspring",
        "  BRP: 5 of 6 within 0.005 of the target (largest miss 0.00600)", lines[2],
        f"{no_brp} (Pendulum-v1, bel (no BRP), seed 0): 2 generations with targets, 6 offspring",
        "  BRP: none (every target 0)", lines[2],
        "  returns: rank correlation within a generation with the BTT target -1.00 ± 0.00; best return at the lowest "
        "BTT target in 2 of 2 generations, at the highest in 0", lines[4],
        f"{td3} (Pendulum-v1, td3, seed 0): no BRP or BTT targets",
        "  center.pt: largest |w| per layer 7.5 / 0.25"], lines
    # A zero target (left out of the held-out ratio), tied returns (mean ranks: x = 0.5, 0.5, 2 against
    # y = 0, 1, 2, so rho = 1.5 / sqrt(1.5 * 2)) and a generation whose returns are all equal (no rho).
    zero = bel_run([[1, i, t, t, h, "", "", b, 2 * b, r] for i, (t, h, b, r) in
                    enumerate([(0.0, 0.0, 0.1, 1), (0.05, 0.1, 0.2, 1), (0.1, 0.3, 0.3, 2)])]
                   + [[2, i, t, t, 2 * t, "", "", b, 2 * b, 4] for i, (t, b) in enumerate([(0.02, 0.1), (0.04, 0.2), (0.06, 0.3)])],
                   header, generations=False)
    plot.main([zero, "--mechanisms"])
    rho = f"{1.5 / math.sqrt(1.5 * 2):.2f} (in 1 of 2 generations; in the others one of them is constant)"
    assert capsys.readouterr().out.splitlines()[1:] == [
        "  BRP: 6 of 6 within 0.005 of the target (largest miss 0.00000); held-out divergence / target 2.00 at the median "
        "of the 5 with a target above 0 (2.00-3.00), 2.50 (2.00-3.00) over the 2 with a target above 0.05", lines[2].replace(
            f"{sum(btt) / 6:.3f}", f"{(0.1 + 0.2 + 0.3) / 3:.3f}"),
        f"  returns: rank correlation within a generation with the BRP target {rho}, the BTT target {rho}; best return at "
        "the lowest BTT target in 1 of 2 generations, at the highest in 1"]
    code, err = exit_lines(plot.main, [full, "--mechanisms", "--compare", "bel", "td3"], capsys)
    assert code == 2 and err == ["plot.py: error: --mechanisms goes alone, not with --compare"], err
    bad = bel_run([r[:-1] + ["x"] if r[0] == 2 else r for r in rows], header)
    code, err = exit_lines(plot.main, [bad, "--mechanisms"], capsys)
    assert code == f"plot.py: error: {bad} is not a complete run folder (population.csv line 8: return is 'x'); copy it again from its run"


def fake_run(root, seed, steps, returns, wall=600.0, updates=None, **settings):
    """A run folder with only what plot.py reads: config.json and eval.csv (`wall`: the wall time of
    every row, or a list of one per row; `updates`: eval.csv's updates, one per row, 0 by default).
    BEL and TD3-Ensemble runs have 5 learners unless `n_offspring` says otherwise."""
    path = root / f"seed{seed}-{len(os.listdir(root))}"
    path.mkdir()
    config = {"env": "Pendulum-v1", "algo": "td3", "seed": seed, "eval_every": 100, "lr": 3e-4, **settings}
    if config["algo"] != "td3":
        config.setdefault("n_offspring", 5)
    (path / "config.json").write_text(json.dumps(config))
    walls = wall if isinstance(wall, list) else [wall] * len(steps)
    lines = ["steps,generation,updates,wall_time,update_time,return_mean,return_std"]
    lines += [f"{s},0,{u},{w},0,{r},0" for s, r, w, u in zip(steps, returns, walls, updates or [0] * len(steps))]
    (path / "eval.csv").write_text("\n".join(lines) + "\n")
    return str(path)


def test_plot_curve_and_table_of_seeds_on_other_grids(tmp_path):
    """Three seeds evaluated at different steps and for different lengths, given out of order: the
    curve is the mean and population std (ddof 0) over seeds at the steps every seed has; the table
    row's env steps span the seeds' last evaluations (each seed's final read there), its finals in
    seed order; a seed of another lr is refused."""
    import statistics
    import plot
    grids = {0: ([100, 200, 300, 400], [1.0, 2.0, 3.0, 4.0]), 1: ([100, 300, 400, 500], [10.0, 30.0, 40.0, 50.0]),
             2: ([100, 200, 300], [-5.0, 0.0, 7.0])}
    paths = [fake_run(tmp_path, seed, *grids[seed], wall=600.0 * (seed + 1)) for seed in (2, 0, 1)]
    runs = [plot.load_run(p) for p in paths]
    steps, mean, std = plot.curve(runs)
    assert steps.tolist() == [100, 300]
    at = {s: [dict(zip(*grids[seed]))[s] for seed in (0, 1, 2)] for s in (100, 300)}
    assert mean.tolist() == pytest.approx([statistics.mean(at[s]) for s in (100, 300)])
    assert std.tolist() == pytest.approx([statistics.pstdev(at[s]) for s in (100, 300)])
    cells = [c.strip() for c in plot.table(plot.group_runs(runs)).splitlines()[2].split("|")[1:-1]]
    finals = [grids[seed][1][-1] for seed in (0, 1, 2)]
    last = sorted(grids[seed][0][-1] for seed in (0, 1, 2))
    assert cells[2:5] == ["0-2", f"{last[0]}-{last[-1]}", f"{statistics.mean(finals):.1f} ± {statistics.pstdev(finals):.1f}"]
    assert cells[6:8] == [" / ".join(f"{x:.1f}" for x in finals), "20 min"]
    other = plot.load_run(fake_run(tmp_path, 3, [100], [0.0], lr=1e-3))
    with pytest.raises(SystemExit, match=r"the td3 runs on Pendulum-v1 differ in lr \(0\.0003, 0\.001\)"):
        plot.group_runs(runs + [other])


def test_plot_labels_the_last_evaluation_by_the_runs_total_steps(tmp_path):
    """1400 env steps evaluated every 400: the evaluations at 400, 812 and 1203 env steps are labelled
    by the multiples of 400 they crossed, the last, at the end, by 1400, not by 1200 beside the one
    before; the table's env steps read 1400, and --until 1300 leaves it out."""
    import plot
    path = fake_run(tmp_path, 0, [400, 812, 1203, 1405], [1.0, 2.0, 3.0, 4.0], eval_every=400, total_steps=1400)
    run = plot.load_run(path)
    assert run["steps"].tolist() == [400, 800, 1200, 1400]
    cells = [c.strip() for c in plot.table(plot.group_runs([run])).splitlines()[2].split("|")[1:-1]]
    assert cells[3:5] == ["1400", "4.0 ± 0.0"]
    assert plot.load_run(path, until=1300)["steps"].tolist() == [400, 800, 1200]


def test_plot_rows_per_env_read_on_the_eval_grid(tmp_path):
    """Evaluations come a little past the multiples of --eval-every: --until 300 keeps the one of the
    300 mark (at 318 env steps) and none after; a last evaluation exactly at --total-steps is labelled
    by it; a row's wall time is its runs' last evaluation's; runs of two envs make one row each, with
    their own seeds' mean and population std (written here with statistics)."""
    import statistics
    import plot
    path = fake_run(tmp_path, 0, [105, 212, 318, 407], [1.0, 5.0, 3.0, 9.0], wall=[60.0, 600.0, 3600.0, 7200.0])

    def cells(runs, row=0):
        return [c.strip() for c in plot.table(plot.group_runs(runs)).splitlines()[2 + row].split("|")[1:-1]]

    run = plot.load_run(path, until=300)
    assert run["steps"].tolist() == [100, 200, 300]
    assert cells([run])[3:6] == ["300", "3.0 ± 0.0", "5.0 ± 0.0"] and cells([run])[7] == plot.format_hours(3600.0)
    assert cells([plot.load_run(path)])[7] == plot.format_hours(7200.0) != plot.format_hours(3600.0)
    exact = fake_run(tmp_path, 1, [400, 812, 1203, 1400], [1.0, 2.0, 3.0, 4.0], eval_every=400, total_steps=1400)
    assert plot.load_run(exact)["steps"].tolist() == [400, 800, 1200, 1400]
    finals = {"Pendulum-v1": [-150.0, -250.0], "Hopper-v4": [900.0, 1500.0]}
    runs = [plot.load_run(fake_run(tmp_path, seed, [100, 200], [0.0, finals[env][seed]], env=env))
            for env in finals for seed in (0, 1)]
    rows = {cells(runs, k)[0]: cells(runs, k) for k in range(2)}
    assert len(plot.table(plot.group_runs(runs)).splitlines()) == 4 and set(rows) == set(finals)
    for env, f in finals.items():
        assert rows[env][4] == f"{statistics.mean(f):.1f} ± {statistics.pstdev(f):.1f}"


def test_plot_compare_counts_evaluations_above_welch_t_and_first_to_each_threshold(tmp_path, capsys):
    """plot.py --compare A B, against counts and formulas written here: the evaluations (at the steps
    both rows have) where A's seed mean is strictly above B's, how many of the last it is above at
    each, the same per seed, Welch's t of the
    finals (statistics.variance, ddof 1), and each seed's first evaluation at or above a threshold;
    it writes no file. At the shared evaluations: how often A's seed mean is above every seed of B or
    below every one, and every seed of A above every seed of B or below (all strict), and the means
    over them. Rows that share no env, one row twice, --weights-also beside it, and --thresholds
    without --compare or not numbers: one line, exit 2."""
    import statistics
    import plot
    steps = {0: [100, 200, 300, 400], 1: [100, 300, 400]}  # B's seed 1 on another grid
    a = {0: dict(zip(steps[0], [1.0, 5.0, 7.0, 9.0])), 1: dict(zip(steps[0], [3.0, 2.0, 6.0, 12.0]))}
    b = {0: dict(zip(steps[0], [2.0, 3.0, 6.0, 8.0])), 1: dict(zip(steps[1], [2.0, 6.5, 11.0]))}
    for seed in (0, 1):
        fake_run(tmp_path, seed, list(a[seed]), list(a[seed].values()), algo="td3", lr=1e-3)
        fake_run(tmp_path, seed, list(b[seed]), list(b[seed].values()), algo="td3-ensemble", lr=1e-3, n_offspring=5)
    runs = [str(tmp_path / d) for d in sorted(os.listdir(tmp_path))]
    out, thresholds = tmp_path / "out", [6.0, 6.5, 10.0]
    plot.main(runs + ["--compare", "td3", "td3-ensemble", "--thresholds", "6,6.5,10", "--out", str(out)])
    lines = capsys.readouterr().out.splitlines()
    assert not out.exists()
    common = set.intersection(*(set(r) for r in (*a.values(), *b.values())))
    above = sum(statistics.mean(a[s][k] for s in a) > statistics.mean(b[s][k] for s in b) for k in common)
    per_seed = [sum(a[s][k] > v for k, v in b[s].items()) for s in (0, 1)]
    won = [statistics.mean(a[s][k] for s in a) > statistics.mean(b[s][k] for s in b) for k in sorted(common)]
    last = len(list(itertools.takewhile(bool, reversed(won))))
    assert lines[0] == (f"Pendulum-v1: td3 above td3-ensemble at {above} of {len(common)} evaluations (seed means), "
                        f"at each of the last {last}; seed for seed (0-1): {per_seed[0]} of 4 / {per_seed[1]} of 3")
    fa, fb = [a[s][400] for s in (0, 1)], [b[s][400] for s in (0, 1)]
    t = (statistics.mean(fa) - statistics.mean(fb)) / math.sqrt(statistics.variance(fa) / 2 + statistics.variance(fb) / 2)
    assert lines[1] == (f"Pendulum-v1: finals {statistics.mean(fa):.1f} ± {statistics.pstdev(fa):.1f} against "
                        f"{statistics.mean(fb):.1f} ± {statistics.pstdev(fb):.1f}, Welch's t {t:.2f}")

    shared = sorted(common)
    mean_a = [statistics.mean(a[s][k] for s in a) for k in shared]
    assert lines[2] == (f"Pendulum-v1: at the 3 shared evaluations, td3's seed mean above every td3-ensemble seed at 0, below every one at "
                        f"0; every td3 seed above every td3-ensemble seed at 0, below at 0; mean over them "
                        f"{statistics.mean(mean_a):.1f} against {statistics.mean(b[s][k] for s in b for k in shared):.1f}")

    def first(returns):
        return " / ".join(next((str(s) for s, v in returns.items() if v >= th), "never") for th in thresholds)

    assert lines[3:] == [f"Pendulum-v1, seed {s}: first at or above 6 / 6.5 / 10: td3 {first(a[s])}, td3-ensemble {first(b[s])}"
                         for s in (0, 1)]
    assert (above, per_seed, first(b[0]), first(b[1])) == (2, [3, 2], "300 / 400 / never", "300 / 300 / 400")  # ties in
    (tmp_path / "spread").mkdir()  # three seeds against two, ties at the fourth evaluation
    a = [[5, 1, 1, 4, 0, 7, 9], [6, 6, 2, 4, 1, 8, 10], [7, 8, 3, 4, 11, 9, 11]]
    b = [[1, 2, 4, 4, 5, 1, 2, 100], [2, 3, 5, 4, 6, 1, 3, 100]]  # B evaluated once more, at 800: not shared
    steps = [100 * (k + 1) for k in range(8)]
    spread = [plot.load_run(fake_run(tmp_path / "spread", seed, steps[:len(returns)], returns, algo=algo, lr=1e-3))
              for algo, seeds in (("td3", a), ("td3-ensemble", b)) for seed, returns in enumerate(seeds)]
    columns = [([x[k] for x in a], [y[k] for y in b]) for k in range(7)]
    tally = [sum(statistics.mean(x) > max(y) for x, y in columns), sum(statistics.mean(x) < min(y) for x, y in columns),
             sum(min(x) > max(y) for x, y in columns), sum(max(x) < min(y) for x, y in columns)]
    assert tally == [4, 2, 3, 1]  # four different counts: none can stand for another
    means = statistics.mean(statistics.mean(x) for x, _ in columns), statistics.mean(v for _, y in columns for v in y)
    won = [statistics.mean(x) > statistics.mean(y) for x, y in columns]
    last = len(list(itertools.takewhile(bool, reversed(won))))
    assert (sum(won), last) == (4, 2)  # above at 4 of 7, but at each of the last 2 only
    assert plot.compare(plot.group_runs(spread), "td3", "td3-ensemble")[0].startswith(
        f"Pendulum-v1: td3 above td3-ensemble at {sum(won)} of 7 evaluations (seed means), at each of the last {last}; ")
    assert plot.compare(plot.group_runs(spread), "td3", "td3-ensemble")[2] == (
        f"Pendulum-v1: at the 7 shared evaluations, td3's seed mean above every td3-ensemble seed at {tally[0]}, below every one at "
        f"{tally[1]}; every td3 seed above every td3-ensemble seed at {tally[2]}, below at {tally[3]}; mean over them "
        f"{means[0]:.1f} against {means[1]:.1f}")
    (tmp_path / "apart").mkdir()  # grids that share no evaluation: no line of them, and no numpy warning
    apart = [plot.load_run(fake_run(tmp_path / "apart", 0, [at], [1.0], algo=algo, lr=1e-3))
             for at, algo in ((100, "td3"), (200, "td3-ensemble"))]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert plot.compare(plot.group_runs(apart), "td3", "td3-ensemble") == [
            "Pendulum-v1: td3 above td3-ensemble at 0 of 0 evaluations (seed means), at each of the last 0",
            "Pendulum-v1: finals 1.0 ± 0.0 against 1.0 ± 0.0"]
    (tmp_path / "level").mkdir()  # finals that do not vary: no t
    level = [plot.load_run(fake_run(tmp_path / "level", seed, [100], [5.0], algo=algo, lr=1e-3))
             for seed in (0, 1) for algo in ("td3", "td3-ensemble")]
    assert plot.compare(plot.group_runs(level), "td3", "td3-ensemble")[1] == "Pendulum-v1: finals 5.0 ± 0.0 against 5.0 ± 0.0"
    for argv, message in [(["--compare", "td3", "bel"], "no env has both 'td3' and 'bel' among these runs; their rows: "
                                                          "'td3', 'td3-ensemble'"),
                          (["--thresholds", "6"], "--thresholds goes with --compare LABEL OTHER"),
                          (["--compare", "td3", "td3"], "--compare takes two different rows, got 'td3' twice"),
                          (["--compare", "td3", "td3-ensemble", "--weights-also", runs[0]],
                           "--weights-also goes with the plots, not with --compare"),
                          (["--compare", "td3", "td3-ensemble", "--thresholds", "6,x"],
                           "--thresholds takes returns separated by commas, such as 3000,5000, got '6,x'")]:
        code, err = exit_lines(plot.main, runs + argv + ["--out", str(out)], capsys)
        assert code == 2 and err == [f"plot.py: error: {message}"] and not out.exists()


class KeepAxes:
    """matplotlib.pyplot for plot.py's drawing functions, keeping the axes of each figure made."""

    def __init__(self, plt):
        self.plt, self.axes = plt, []

    def __getattr__(self, name):
        return getattr(self.plt, name)

    def subplots(self, *args, **kwargs):
        fig, axes = self.plt.subplots(*args, **kwargs)
        self.axes.append(np.ravel(axes))
        return fig, axes


def test_plot_draws_the_curve_and_the_divergences_it_reads(tmp_path):
    """learning_curves.png: the line is the mean over seeds at their common steps; diversity.png: BRP's
    panel is brp_divergence against brp_target, BTT's trained_divergence against btt_target, per
    offspring row of population.csv, generation 0 (no targets yet) left out."""
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import plot
    plt.close("all")
    population = [(0, "", "", "", ""), (1, 0.02, 0.019, 0.03, 0.04), (1, 0.08, 0.083, 0.09, 0.07),
                  (2, 0.06, 0.058, 0.01, 0.02)]
    paths = []
    for seed, grid in ((0, ([100, 200], [1.0, 3.0])), (1, ([100, 200], [2.0, 7.0]))):
        paths.append(fake_run(tmp_path, seed, *grid, algo="bel", brp_max_delta=0.1, alpha=1.0, recombine="linear",
                              brp_step="authors"))
        lines = ["generation,offspring,brp_target,brp_divergence,btt_target,trained_divergence,return"]
        lines += [f"{g},0,{a},{b},{c},{d},0" for g, a, b, c, d in population] if seed == 0 else []
        (tmp_path / os.path.basename(paths[-1]) / "population.csv").write_text("\n".join(lines) + "\n")
    runs = [plot.load_run(p) for p in paths]
    kept_plt = KeepAxes(plt)
    plot.plot_curves(kept_plt, plot.group_runs(runs), str(tmp_path / "curves.png"))
    x, y = kept_plt.axes[0][0].lines[0].get_data()
    assert list(x) == [100, 200] and list(y) == [1.5, 5.0]
    assert plot.plot_diversity(kept_plt, runs, str(tmp_path / "diversity.png"))
    brp_ax, btt_ax = kept_plt.axes[1]
    kept = [row for row in population if row[3] != ""]
    assert brp_ax.collections[0].get_offsets().tolist() == [[a, b] for _, a, b, _, _ in kept]
    assert btt_ax.collections[0].get_offsets().tolist() == [[c, d] for _, _, _, c, d in kept]
    assert plt.get_fignums() == []  # each figure closed once saved: a sweep or a test draws many


def test_plot_draws_the_centers_largest_weight(tmp_path):
    """center_weights.png: a run with generations.csv is a line of the largest center_max_w column per
    generation (the layer holding it differs from row to row here); one with only center.pt is a point
    at its largest |entry| of a weight matrix (a negative one here; a larger bias left out)."""
    import plot
    gens = [(10, 1.5, 0.2, 3.0), (20, 4.0, 0.5, 2.0), (30, 0.1, 6.0, 5.0)]
    bel_settings = {"algo": "bel", "brp_max_delta": 0.1, "alpha": 1.0, "recombine": "linear", "brp_step": "authors"}
    with_gens = fake_run(tmp_path, 0, [10, 30], [1.0, 2.0], **bel_settings)
    lines = ["generation,env_steps,center_max_w1,center_max_w2,center_max_w3"]
    lines += [f"{k + 1},{s},{a},{b},{c}" for k, (s, a, b, c) in enumerate(gens)]
    (tmp_path / os.path.basename(with_gens) / "generations.csv").write_text("\n".join(lines) + "\n")
    only_center = fake_run(tmp_path, 1, [10, 30], [1.0, 2.0], total_steps=30, **bel_settings)
    actor = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    with torch.no_grad():
        for p in actor.parameters():
            p.uniform_(-1, 1)
        actor[0].weight[1, 2], actor[2].bias[0] = -7.5, 100.0
    torch.save(actor.state_dict(), os.path.join(only_center, "center.pt"))
    runs = [plot.load_run(p) for p in (with_gens, only_center)]
    assert runs[1]["center"] == [7.5, actor[2].weight.abs().max().item()]  # per weight matrix, biases left out
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.close("all")
    kept_plt = KeepAxes(plt)
    assert plot.plot_center_weights(kept_plt, runs, str(tmp_path / "center_weights.png"))
    ax, = kept_plt.axes[0]
    x, y = ax.lines[0].get_data()
    assert list(x) == [s for s, *_ in gens] and list(y) == [max(w) for _, *w in gens]
    assert ax.collections[0].get_offsets().tolist() == [[30, 7.5]]
    assert plt.get_fignums() == []  # each figure closed once saved: a sweep or a test draws many


def test_plot_keeps_bf16_runs_apart_from_fp32_ones(bf16_run, first_run):
    """plot.py's table gives a --matmul bf16 run its own row beside the fp32 run of the same algorithm
    and seed, each with its own final return from its own eval.csv."""
    import plot
    rows = plot.table(plot.group_runs([plot.load_run(first_run), plot.load_run(bf16_run[0])])).splitlines()[2:]
    finals = {c[1]: c[4] for c in ([x.strip() for x in row.split("|")[1:-1]] for row in rows)}
    assert finals == {name: f"{float(read_eval(d)[-1]['return_mean']):.1f} ± 0.0"
                      for name, d in (("bel", first_run), ("bel (bf16)", bf16_run[0]))}
    assert plot.label({"algo": "td3", "matmul": "bf16"}) == "td3 (bf16)" and plot.label({"algo": "td3"}) == "td3"


def test_plot_names_the_seeds_as_sweep_takes_them():
    """A table row names its seeds (a grid still filling up shows which), in sweep.py's --seeds form."""
    import plot
    import sweep
    for seeds, text in [([2, 0, 1], "0-2"), ([1], "1"), ([0, 3, 7], "0,3,7"), ([4, 5], "4-5")]:
        assert plot.format_seeds(seeds) == text
        assert sweep.parse_seeds(text) == sorted(seeds)


def test_readme_tables_are_plot_tables_of_the_committed_runs():
    """Every results table in the README is, row for row, what plot.py computes from the committed
    run folders of its results/ folder, and each of those folders' results.md says the same."""
    import glob
    import plot
    readme = open(os.path.join(HERE, "README.md")).read()
    folders = sorted(d for d in glob.glob(os.path.join(HERE, "results", "*")) if glob.glob(os.path.join(d, "*__*")))
    assert folders
    for folder in folders:
        table = plot.table(plot.group_runs([plot.load_run(d) for d in sorted(glob.glob(os.path.join(folder, "*__*")))]))
        assert open(os.path.join(folder, "results.md")).read().strip() == table, folder
        for row in table.splitlines()[2:]:
            assert row in readme, row


def test_readme_screens_table_is_plot_until_300k_of_the_committed_runs():
    """The screens' table beside the 1M controls is plot.py --until 300000 over the README's own
    command's run folders: in results/screens-64-300k/at-300k/results.md and in the README."""
    import glob
    import plot
    res = os.path.join(HERE, "results")
    runs = sorted(glob.glob(os.path.join(res, "screens-64-300k", "*__*"))) + sorted(
        glob.glob(os.path.join(res, "halfcheetah-64-1m", "*__bel__*")) + glob.glob(os.path.join(res, "halfcheetah-64-1m", "*__td3-ensemble__*"))
        + glob.glob(os.path.join(res, "walker2d-64-1m", "*__*")))
    table = plot.table(plot.group_runs([plot.load_run(d, until=300000) for d in runs]))
    assert open(os.path.join(res, "screens-64-300k", "at-300k", "results.md")).read().strip() == table
    readme = open(os.path.join(HERE, "README.md")).read()
    assert "--until 300000" in readme
    for row in table.splitlines()[2:]:
        assert row in readme, row


def test_results_readme_weights_table_is_what_its_command_prints():
    """results/README.md's table of the committed centers' largest |w| per layer: its own command,
    run as written, prints every row of it, and the table names every center of its seven folders."""
    import glob
    text = open(os.path.join(HERE, "results", "README.md")).read()
    command = text[text.index("The rows (with the other 28's) are printed by"):].split("```bash\n", 1)[1].split("\n```")[0]
    proc = subprocess.run(["bash", "-c", command], cwd=HERE, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    printed = proc.stdout.splitlines()
    assert len(printed) == len(glob.glob(os.path.join(HERE, "results", "*", "*__*", "center.pt")))
    header = "| run | layer 1 | layer 2 | output layer | output weights above 10 |\n|---|---|---|---|---|\n"
    rows = text[text.index(header) + len(header):].split("\n\n")[0].splitlines()
    folders = ("halfcheetah-64-100k", "halfcheetah-64-1m", "halfcheetah-256-1m", "walker2d-64-1m", "figure3a", "figure3bc",
               "control-50k")
    assert rows == sorted(r for r in printed if r.split("/")[0][3:] in folders)


def test_readme_comparisons_are_what_plot_compare_prints():
    """The plot.py --compare commands the READMEs give, run as written, print the comparisons their
    claims cite: item b's evaluations above and who reaches each return first, seed for seed; item
    f's evaluations above (same seed too) and Welch's t; item c's above item b's BEL seed mean and
    above all three of its seeds (rows of one label at two network sizes)."""
    readme, results = (open(os.path.join(HERE, *p)).read() for p in (["README.md"], ["results", "README.md"]))

    def run(text, anchor):
        command = " ".join(text[text.index(anchor):].split("`", 2)[1].split())  # one that wraps a line, joined
        proc = subprocess.run(["bash", "-c", command], cwd=HERE, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0 and command.startswith("python plot.py "), proc.stderr[-2000:]
        return proc.stdout.splitlines()

    b = run(readme, "e.g. item b's ")
    above = re.search(r"above td3-ensemble at (\d+ of \d+) evaluations", b[0]).group(1)
    assert f"BEL's mean above at {above} evaluations" in readme
    firsts = [[[int(x[:-1]) for x in part.rsplit(" ", 5)[1:] if x != "/"] for part in line.split(": ", 2)[2].split(", ")]
              for line in b[3:]]
    ahead = collections.Counter("bel" if x < y else "td3-ensemble" if y < x else "level"
                                for bel, ens in firsts for x, y in zip(bel, ens))
    assert f"BEL in {ahead['bel']} of 9 pairs, TD3-Ensemble in {ahead['td3-ensemble']}, level in {ahead['level']}" in readme
    f = run(results, "e.g. item f against item b's control:")
    above, *seeds = re.findall(r"(\d+) of 100", f[0])
    assert f"above the mean at {above} of 100 (same seed: {seeds[0]}, {seeds[1]} and {seeds[2]})" in readme
    assert re.search(rf"Welch's t [\d.]+ and {re.escape(f[1].rsplit(' ', 1)[1])}\)", readme)
    c = run(results, "above all three of them at ")
    above = re.search(r"above .* at (\d+ of 100) evaluations \(seed means\)", c[0]).group(1)
    every = re.search(r"seed mean above every .* seed at (\d+),", c[2]).group(1)
    assert f"64-64 BEL seeds at {above} evaluations and above all three of them at {every} (" in " ".join(results.split())


def test_results_readme_item_e_figures_are_what_their_commands_print():
    """results/README's item e: the BRP, BTT, rank-weight and center figures of seed 0 are what its
    plot.py --mechanisms command prints, BEL against TD3-Ensemble (evaluations above, the last ones
    above throughout, means, first to each return) what its --compare command prints, and BEL's and
    TD3-Ensemble's returns after 950k updates in all what its --until-updates command prints, each
    command run as written."""
    text = open(os.path.join(HERE, "results", "README.md")).read()
    section = " ".join(text[text.index("### Item e:"):].split("\n### ")[0].split())

    def printed(anchor):
        command = section[section.index(anchor):].split("`", 2)[1]
        proc = subprocess.run(["bash", "-c", command], cwd=HERE, capture_output=True, text=True, timeout=120)
        no_matplotlib = proc.returncode == 1 and proc.stderr.splitlines() == [
            "plot.py: error: matplotlib is not installed, so no PNGs were drawn (results.md was written); pip install matplotlib"]
        assert (proc.returncode == 0 or no_matplotlib) and command.startswith("python plot.py "), proc.stderr[-2000:]
        return proc.stdout

    out = printed("the 197 generations with BRP; ")
    runs = {m.group(1): m.group(2) for m in re.finditer(r"__(bel|td3-ensemble|td3)__seed0 \(.*\n((?:  .*\n)+)", out)}
    bel = runs["bel"]
    n = re.search(r"BRP: (\d+) of \1 within 0\.005 of the target \(largest miss ([\d.]+)\)", bel)
    ratio = re.search(r"target ([\d.]+) at the median \(([\d.]+)-([\d.]+)\), ([\d.]+) \(([\d.]+)-([\d.]+)\) over the (\d+)", bel)
    step = re.search(r"largest step ([\d.]+) at the median \(([\d.]+) at most\), share on the least sensitive 1% "
                     r"([\d.]+%) at the median \(([\d.]+%) at most\)", bel)
    btt = re.search(r"correlation ([\d.]+), mean \|trained - target\| ([\d.]+)", bel)
    ranks = re.search(r"BRP target (-?[\d.]+ ± [\d.]+), the BTT target (-?[\d.]+ ± [\d.]+); best return at the lowest "
                      r"BTT target in (\d+ of \d+) generations, at the highest in (\d+)", bel)
    widths = {k: re.search(r"largest \|w\| per layer ([\d.]+ / [\d.]+ / [\d.]+)", v).group(1) for k, v in runs.items()}
    minus = str.maketrans("-", "−")
    for figure in (f"every one of the {n.group(1)} BRP offspring within ε = 5e-3 of its target (largest miss {n.group(2)})",
                   f"held-out divergence {ratio.group(1)}× the target at the median over all {n.group(1)}",
                   f"({ratio.group(2)}–{ratio.group(3)}×; {ratio.group(4)}×, {ratio.group(5)}–{ratio.group(6)}×, over the "
                   f"{ratio.group(7)} with a target above 0.05",
                   f"largest step {step.group(1)} at the median ({step.group(2)} at most)",
                   f"1% of parameters {step.group(3)} at the median ({step.group(4)} at most)",
                   f"(correlation {btt.group(1)}, mean |achieved − target| {btt.group(2)})",
                   f"(rank correlation {ranks.group(1).translate(minus)}, mean ± s.e.), its BTT target does "
                   f"({ranks.group(2).translate(minus)})",
                   f"has the best return in {ranks.group(3)} generations, the farthest in {ranks.group(4)}",
                   f"per layer at 1M: {widths['bel']}, against TD3-Ensemble's {widths['td3-ensemble']}, TD3's {widths['td3']}"):
        assert figure in section, figure
    above, last = re.search(r"at (\d+ of \d+) evaluations \(seed means\), at each of the last (\d+)",
                            compared := printed("BEL against TD3-Ensemble, seed 0: BEL ahead** (")).groups()
    means = re.search(r"mean over them ([\d.]+) against ([\d.]+)", compared).groups()
    firsts = compared.splitlines()[3].split(": ")[2].split(", ")
    assert f"BEL is above at {above} evaluations and at each of the last {last}; mean over evaluations " \
           f"{float(means[0]):.0f} against {float(means[1]):.0f}" in section
    assert f"First to 5000 / 9000 / 11000: {firsts[0].split(') ')[1]} against {firsts[1].split(') ')[1]}" in section
    table = [row for row in printed("steps: 975k; ").splitlines()[2:] if row.startswith("| ")]
    rows = {row.split(" | ")[1]: row.split(" | ")[6].split(" / ")[0] for row in table}  # seed 0's
    assert f"BEL is at {float(rows['bel (bf16)']):.0f}" in section
    assert f"TD3-Ensemble at 200k is at {float(rows['td3-ensemble (bf16)']):.0f}" in section


def github_anchors(text):
    """The ids GitHub gives a markdown file's headings: lower case, punctuation but - dropped, spaces
    as -, and -1, -2, ... after a heading's second, third, ... occurrence."""
    seen, anchors = collections.Counter(), set()
    for heading in re.findall(r"^#+ (.+)$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        anchors.add(slug + (f"-{seen[slug]}" if seen[slug] else ""))
        seen[slug] += 1
    return anchors


def test_readme_claims_table_links_resolve():
    """Every link in the README's claims table resolves: a results folder that exists, or a heading
    of README.md or results/README.md with that anchor."""
    readme = open(os.path.join(HERE, "README.md")).read()
    claims = readme[readme.index("### The paper's claims beside our evidence"):]
    claims = claims[:claims.index("\n### ", 1)]
    links = re.findall(r"\]\(([^)]+)\)", claims)
    assert len([l for l in links if l.startswith("results/")]) >= 5 and len(links) >= 15

    for link in links:
        path, _, anchor = link.partition("#")
        path = os.path.join(HERE, path or "README.md")
        assert os.path.exists(path), link
        if anchor:
            assert anchor in github_anchors(open(path).read()), link


@pytest.mark.parametrize("ablation", [["--brp-max-delta", "0"], ["--alpha", "0"]])
def test_figure_3_ablations_run(ablation, tmp_path):
    """The ablations of Figure 3 run end to end (distillation's in
    test_distillation_is_handed_the_rolled_out_offspring_and_their_returns); without BRP every
    offspring starts as the center."""
    run_dir = tiny_run(tmp_path, *ablation, "--total-steps", "1200")
    assert int(read_eval(run_dir)[-1]["generation"]) >= 2
    rows = [r for r in read_rows(run_dir, "population.csv") if r["brp_target"]]
    assert rows
    if ablation[0] == "--brp-max-delta":
        assert all(float(r["brp_target"]) == 0 and float(r["brp_divergence"]) == 0 for r in rows)


@pytest.mark.script("bench.py", "--quick")
def test_bench_quick_runs_to_the_end(finished):
    proc, _ = finished
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("| ")]
    assert [line.split(".")[0] for line in lines[1:]] == ["| 1", "| 2", "| 3", "| 3", "| 3", "| 4", "| 5"]
    ratios = [float(re.search(r"\(([\d.]+)x[;)]", line).group(1)) for line in lines if line.startswith("| 3")]
    assert ratios[0] == 1.0 and all(r > 0 for r in ratios)
    assert re.search(r"\| 2\. BRP.*\| [\d.]+ s; 100% \|", lines[2]), lines[2]  # every offspring within eps


def test_bench_brp_compares_the_step_forms_on_a_saved_center(first_run, capsys):
    """bench.py --brp on a run folder: one row per step form and target, the literal step with all
    of ||step||^2 on the least sensitive 1%, then the search metric's rows (eq. 7, the authors')."""
    import bench
    bench.brp_steps([first_run], targets=(0.05,), draws=1, search=64, heldout=200)
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "---" not in line]
    steps = [r[1] for r in rows if r[1] in ("authors", "floor", "literal")]
    assert steps == ["authors", "floor", "literal"]
    literal = next(r for r in rows if r[1] == "literal")
    assert "no draw" not in literal[3] and float(literal[4].split()[0]) > 0.9, literal
    assert [r[1] for r in rows if r[1].startswith(("eq. 7", "authors'"))] == ["eq. 7", "authors' (mean of per-state norms)"]


# ------------------------------------------------------------------------------------------------
# The TD3 baseline's resume, and sweeps (sweep.py, submitit)
# ------------------------------------------------------------------------------------------------

TD3_TINY = ["--env", "HalfCheetah-v4", "--hidden", "8,8", "--batch-size", "8", "--start-steps", "200",
            "--eval-every", "200", "--eval-episodes", "1", "--max-episode-steps", "100", "--threads", "1"]


def test_td3_baseline_resume_after_kill_equals_the_run_in_one_go(tmp_path, monkeypatch):
    """td3_baseline.py --resume: killed with kill -9 after a checkpoint, it ends with the eval.csv
    and center of the run done in one go. Evaluations every 150 env steps fall inside the 100-step
    episodes; the checkpoints come at the episode ends after them, and only there (the first end
    at or after each evaluation, written here)."""
    settings = ["--total-steps", "1200", "--eval-every", "150"]
    killed = kill_at(TD3_TINY + settings + ["--run-dir", str(tmp_path / "killed")], "steps 750/", "td3_baseline.py")
    saved, real_save = [], td3_baseline.save
    monkeypatch.setattr(td3_baseline, "save", lambda run, *a: saved.append(run.env_steps) or real_save(run, *a))
    whole = td3_baseline.main(TD3_TINY + settings + ["--out", str(tmp_path / "whole")])
    evals = [int(r["steps"]) for r in read_rows(whole, "eval.csv")]
    assert evals == list(range(150, 1201, 150)) and saved == sorted({-(-e // 100) * 100 for e in evals})
    killed.join()
    run_dir = str(tmp_path / "killed")
    assert int(read_rows(run_dir, "eval.csv")[-1]["steps"]) < 1200
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["counters"]["env_steps"] in (600, 800)
    td3_baseline.main(["--resume", run_dir])
    assert read_rows(run_dir, "eval.csv") == read_rows(whole, "eval.csv")
    a, _ = load_center(whole)
    b, _ = load_center(run_dir)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


SWEEP_RUN = ["--total-steps", "600", "--hidden", "8,8", "--batch-size", "8", "--eval-every", "200",
             "--eval-episodes", "1", "--max-episode-steps", "100", "--threads", "1", "--warmup-steps", "200",
             "--start-steps", "200", "--n-offspring", "2"]


def sweep_cmd(out, *extra, algos="bel,td3", seeds="0-1"):
    run = SWEEP_RUN if "td3" in algos.split(",") else SWEEP_RUN[:-4] + SWEEP_RUN[-2:]  # no --start-steps
    return [sys.executable, "sweep.py", "--envs", "HalfCheetah-v4", "--seeds", seeds, "--algos", algos,
            "--out", str(out), "--parallel", "2", *run, *extra]


def test_sweep_runs_the_grid_once_and_tabulates_it(tmp_path, capsys, monkeypatch):
    """Every (env, algo, seed) of a grid is one job, with its own folder at a stable path, its env and
    seed. Two algos x one seed with the local executor: one finished run folder per job, the run
    options where each script takes them, results.md by plot.py; a second call trains nothing; one
    with other settings, or an --out that cannot be a folder, is one line."""
    import sweep
    out = tmp_path / "sweep"
    grid = sweep_cmd(out, seeds="0-2")[2:]
    grid[grid.index("--envs") + 1] = "HalfCheetah-v4,Hopper-v4"
    planned = {os.path.basename(j.run_dir): (j.script, j.argv) for j in sweep.jobs(sweep.parse_args(grid))}
    assert sorted(planned) == sorted(f"{e}__{a}__seed{s}" for e in ("HalfCheetah-v4", "Hopper-v4")
                                     for a in ("bel", "td3") for s in (0, 1, 2))
    for name, (script, argv) in planned.items():
        env, algo, seed = name.split("__")
        assert script == {"bel": "bel", "td3": "td3_baseline"}[algo]
        assert argv[:4] == ["--env", env, "--seed", seed[len("seed"):]] and argv.count("--seed") == 1
    sweep.main(sweep_cmd(out, seeds="0")[2:])  # in this process (the other sweep tests start sweep.py from the shell)
    assert "2 runs in" in capsys.readouterr().out
    names = ["HalfCheetah-v4__bel__seed0", "HalfCheetah-v4__td3__seed0"]
    assert sorted(d for d in os.listdir(out) if d.startswith("HalfCheetah")) == names
    for name in names:
        rows = read_eval(out / name)
        assert int(rows[-1]["steps"]) >= 600
        cfg = json.load(open(out / name / "config.json"))
        assert (cfg["n_offspring"] == 2 and cfg["warmup_steps"] == 200) if "bel" in name else cfg["start_steps"] == 200
        assert cfg["seed"] == 0 and cfg["hidden"] == [8, 8]
    table = (out / "results.md").read_text()
    assert "| HalfCheetah-v4 | bel | 0 | 600 |" in table and "| HalfCheetah-v4 | td3 | 0 | 600 |" in table
    stamps = {name: os.path.getmtime(out / name / "eval.csv") for name in names}
    sweep.main(sweep_cmd(out, "--threads", "2", seeds="0")[2:])  # another thread count is the same runs
    assert "2 done, 0 to run" in capsys.readouterr().out
    assert stamps == {name: os.path.getmtime(out / name / "eval.csv") for name in names}
    ex = FakeExecutor()  # to SLURM, the same grid with seed 1 added: only seed 1's runs are submitted
    monkeypatch.setattr(sweep, "executor", lambda args: ex)
    sweep.main(sweep_cmd(out, "--cluster", "slurm", seeds="0-1")[2:])
    printed = capsys.readouterr().out
    assert "sweep of 4 runs in" in printed and "2 done, 2 to run (slurm)" in printed, printed
    assert [os.path.basename(d) for d in ex.submitted] == ["HalfCheetah-v4__bel__seed1", "HalfCheetah-v4__td3__seed1"]
    monkeypatch.undo()
    # Other settings over the same folders: one line naming the first folder and the setting, before any job.
    code, err = exit_lines(sweep.main, sweep_cmd(out, "--lr", "5e-4", "--hidden", "16,16", seeds="0")[2:], capsys)
    assert code == 2 and err == [f"sweep.py: error: {out}/HalfCheetah-v4__bel__seed0 holds a run with --hidden 8,8, "
                                 "--lr 0.001, where this grid gives --hidden 16,16, --lr 0.0005: give another --out, "
                                 "or the run's settings"], err
    cfg_path = out / "HalfCheetah-v4__bel__seed0" / "config.json"  # as written before --brp-step: eq. 6 literally
    json.dump({k: v for k, v in json.load(open(cfg_path)).items() if k != "brp_step"}, open(cfg_path, "w"))
    code, err = exit_lines(sweep.main, sweep_cmd(out, seeds="0")[2:], capsys)
    assert code == 2 and len(err) == 1 and "holds a run with --brp-step literal, where this grid gives --brp-step authors" in err[0]
    (tmp_path / "file").write_text("")
    code, err = exit_lines(sweep.main, sweep_cmd(tmp_path / "file")[2:], capsys)
    assert code == 2 and err == [f"sweep.py: error: cannot make the sweep's folder --out {tmp_path / 'file'} (File exists); "
                                 "give another --out"], err


def test_sweep_counts_a_run_as_its_own_only_with_its_settings(first_run, tmp_path):
    """sweep.check_settings on a folder written before --brp-step (eq. 6 literally): refused under the
    bounded default for BEL, but not for a run without BRP (TD3-Ensemble, --brp-max-delta 0), whose
    step is no setting, nor for a TD3-Ensemble run that recorded another alpha (which sweep.py gave
    such runs before bel.py --ensemble refused it); the thread count never matters."""
    import sweep
    run_dir = tmp_path / "run"
    shutil.copytree(first_run, run_dir)
    cfg = {k: v for k, v in json.load(open(run_dir / "config.json")).items() if k != "brp_step"}
    for extra, change, refused in [([], {}, True), (["--ensemble"], {"ensemble": True}, False),
                                   (["--ensemble"], {"ensemble": True, "alpha": 0.5, "brp_states": 7}, False),
                                   (["--brp-max-delta", "0"], {"brp_max_delta": 0.0}, False),
                                   (["--brp-step", "literal", "--threads", "2"], {}, False)]:
        json.dump({**cfg, **change}, open(run_dir / "config.json", "w"))
        job = sweep.Job("bel", TINY + ["--seed", "0", *extra], str(run_dir))
        if refused:
            with pytest.raises(plumbing.UsageError, match="holds a run with --brp-step literal, where this grid gives "
                                                           "--brp-step authors"):
                sweep.check_settings(job)
        else:
            sweep.check_settings(job)
    json.dump(cfg, open(run_dir / "config.json", "w"))  # a finished run is no run of a longer grid
    held = cfg["total_steps"]
    with pytest.raises(plumbing.UsageError, match=f"holds a run with --total-steps {held}, where this grid gives "
                                                  f"--total-steps {2 * held}"):
        sweep.check_settings(sweep.Job("bel", TINY + ["--seed", "0", "--brp-step", "literal", "--total-steps",
                                                      str(2 * held)], str(run_dir)))


def test_sweep_takes_each_env_and_seed_once_and_none_of_the_grids_options(tmp_path, capsys, monkeypatch):
    """An env, seed or algo named twice is one job (two jobs must never share a run folder); an option the
    grid sets (its seed, env, folder, TD3-Ensemble's --ensemble), in either spelling, is one line and exit 2;
    a local job is never cut off by submitit's own time limit (2 minutes by default)."""
    import sweep
    grid = ["--envs", "HalfCheetah-v4,HalfCheetah-v4", "--seeds", "0,0,1", "--algos", "bel,bel",
            "--out", str(tmp_path / "sweep")]
    assert [os.path.basename(j.run_dir) for j in sweep.jobs(sweep.parse_args(grid))] == [
        "HalfCheetah-v4__bel__seed0", "HalfCheetah-v4__bel__seed1"]
    for option in (["--seed=3"], ["--env=Hopper-v4"], ["--ensemble"], ["--run-dir", "x"], ["--resume=x"], ["--play"]):
        code, err = exit_lines(lambda argv: plumbing.cli("sweep.py", sweep.parse_args, argv), grid + option, capsys)
        assert code == 2 and err == [f"sweep.py: error: {option[0]} is set by the grid; drop it"], err
    assert not os.path.exists(tmp_path / "sweep")
    monkeypatch.setenv("PYTHONPATH", "")
    one_week = 7 * 24 * 60  # above the longest run measured here (a 1M fp32 BEL at 256-256 on an AVX2 EPYC, about 36 h)
    assert sweep.executor(sweep.parse_args(grid)).parameters["timeout_min"] >= one_week


def test_sweep_resumes_a_job_killed_mid_run(tmp_path, capsys):
    """kill -9 of the sweep and its job mid-run; the same command again resumes the run from its
    checkpoint, keeping the rows written up to it as they were, and ends with the eval.csv returns of an
    uninterrupted run."""
    import sweep
    cmd = sweep_cmd(tmp_path / "killed", "--total-steps", "1000", algos="bel", seeds="0")
    run_dir = tmp_path / "killed" / "HalfCheetah-v4__bel__seed0"
    proc = subprocess.Popen(cmd, cwd=HERE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def kill_after_two_evaluations():  # watched from a thread: the uninterrupted run goes on the other core meanwhile
        deadline = time.time() + 300
        while time.time() < deadline and not (os.path.exists(run_dir / "checkpoint.pt") and len(read_eval(run_dir)) >= 2):
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()

    killer = threading.Thread(target=kill_after_two_evaluations, daemon=True)
    killer.start()
    job = next(sweep.jobs(sweep.parse_args(cmd[2:])))
    whole = bel.train(bel.parse_args(job.argv + ["--run-dir", str(tmp_path / "whole")]))  # the same run, in one go
    killer.join()
    assert int(read_eval(run_dir)[-1]["steps"]) < 1000
    saved = torch.load(run_dir / "checkpoint.pt", weights_only=False)["counters"]["env_steps"]
    before = [r for r in read_eval(run_dir) if int(r["steps"]) <= saved]  # wall times too: resumed, not run again
    capsys.readouterr()
    sweep.main(cmd[2:])
    assert "0 done, 1 to run" in capsys.readouterr().out
    assert before and read_eval(run_dir)[:len(before)] == before
    assert [r["return_mean"] for r in read_eval(run_dir)] == [r["return_mean"] for r in read_eval(whole)]


def test_ctrl_c_in_a_local_sweep_stops_each_job_safely(tmp_path):
    """Ctrl-C in the terminal of a local sweep (SIGINT to its whole process group): the job stops
    after its iteration with a checkpoint and the sweep says how to continue, exit code 0 as for one
    run; submitit's controller is not interrupted, so nothing prints a traceback or kills the job.
    The sweep is started from another folder, where its job still finds the scripts."""
    import sweep
    out = tmp_path / "sweep"
    cmd = sweep_cmd(out, "--total-steps", "100000", algos="bel", seeds="0")
    cmd[1], cmd[cmd.index("--parallel") + 1] = os.path.join(HERE, "sweep.py"), "1"
    run_dir = out / "HalfCheetah-v4__bel__seed0"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = subprocess.Popen(cmd, cwd=elsewhere, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not (run_dir / "checkpoint.pt").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    out_text, err = proc.communicate(timeout=300)
    logs = "".join(open(f).read() for f in glob.glob(str(out / "submitit" / "*" / "*.err")))
    assert proc.returncode == 0 and "Traceback" not in out_text + err + logs, out_text + err + logs
    assert "Ctrl-C: each running job stops after its iteration with a checkpoint" in out_text
    assert "  HalfCheetah-v4__bel__seed0: resume" in out_text, out_text
    assert out_text.strip().splitlines()[-2:] == [
        "no finished runs to tabulate", "stopped with 1 of 1 runs to finish; run the same command again to continue them"]
    assert sweep.status(str(run_dir)) == "resume" and not (out / "results.md").exists()  # a stopped run is in no table
    job_out = "".join(open(f).read() for f in glob.glob(str(out / "submitit" / "*" / "*.out")))
    assert "Ctrl-C: stopping after this iteration with a checkpoint" in job_out and "stopped at " in job_out, job_out


def test_sweep_starts_afresh_a_job_killed_before_its_first_checkpoint(tmp_path, capsys):
    """A job killed with kill -9 after its first evaluation and before its first checkpoint: a grid of
    other settings stops with one line and leaves the folder as it was; the same grid says the run
    starts over, runs it again, and it ends as a run never killed."""
    import sweep
    grid = ["--envs", "HalfCheetah-v4", "--seeds", "0", "--algos", "bel", "--out", str(tmp_path / "sweep"),
            *SWEEP_RUN[:-4], *SWEEP_RUN[-2:]]
    args = sweep.parse_args(grid)
    job = next(sweep.jobs(args))
    kill = ("import os, signal, plumbing, sweep; "
            "plumbing.Run.save_checkpoint = lambda *a: os.kill(os.getpid(), signal.SIGKILL); "
            f"sweep.Job({job.script!r}, {job.argv!r}, {job.run_dir!r})()")
    proc = subprocess.Popen([sys.executable, "-c", kill], cwd=HERE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    fresh = bel.train(bel.parse_args(job.argv + ["--run-dir", str(tmp_path / "fresh")]))  # meanwhile, on the other core
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == -signal.SIGKILL, err[-2000:]
    assert os.path.exists(os.path.join(job.run_dir, "config.json"))
    assert not os.path.exists(os.path.join(job.run_dir, "checkpoint.pt")) and sweep.status(job.run_dir) == "restart"
    evaluated = read_rows(job.run_dir, "eval.csv")
    assert evaluated
    capsys.readouterr()
    code, err = exit_lines(sweep.main, grid + ["--lr", "0.002"], capsys)
    assert code == 2 and err == [f"sweep.py: error: {job.run_dir} holds a run with --lr 0.001, where this grid gives "
                                 "--lr 0.002: give another --out, or the run's settings"]
    assert read_rows(job.run_dir, "eval.csv") == evaluated
    other = tmp_path / "sweep" / "HalfCheetah-v4__bel__seed1"  # a grid refused for another folder: no word of a restart
    shutil.copytree(job.run_dir, other)
    code, err = exit_lines(sweep.main, [("0-1" if a == "0" and grid[k - 1] == "--seeds" else a) for k, a in enumerate(grid)],
                           capsys)
    assert code == 2 and len(err) == 1 and err[0].startswith(f"sweep.py: error: {other} holds a run with --seed 0"), err
    shutil.rmtree(other)
    sweep.main(grid)  # the sweep itself runs it, not counting it done
    out = capsys.readouterr()
    assert out.err.splitlines()[0] == f"{job.run_dir} holds evaluations but no checkpoint.pt: it starts over"
    assert f"sweep of 1 runs in {tmp_path / 'sweep'}: 0 done, 1 to run (local)" in out.out.splitlines()
    assert sweep.status(job.run_dir) == "done"
    for name in ("eval.csv", "population.csv"):
        assert read_rows(job.run_dir, name) == read_rows(fresh, name)


@pytest.mark.parametrize("change, message", [
    (["--algos", "bel,nope"], "unknown algo nope"),
    (["--envs", "NoSuchEnv-v0"], "cannot make env"),
    (["--envs", ","], "--envs ',' names no env; give ids such as HalfCheetah-v4,Walker2d-v4"),
    (["--envs", "Walker2d"], "env 'Walker2d' names no version: give one, such as Walker2d-v"),
    (["--seeds", "5-3"], "empty range"),
    (["--nope", "1"], "no run of this grid takes --nope 1"),
    (["--seed", "3"], "--seed is set by the grid"),
    (["--total-steps", "-5"], "HalfCheetah-v4__bel__seed0: --total-steps must be at least 1, got -5"),
    (["--hidden", "abc"], "argument --hidden"),
    (["--parallel", "0"], "--parallel must be at least 1, got 0"),
    (["--time-min", "-5"], "--time-min must be at least 1, got -5"),
    (["--gpus", "-1"], "--gpus must be a finite number >= 0, got -1"),
    (["--partition", "gpu"], "--partition goes with --cluster slurm"),  # was ignored by the local executor
    (["--cpus", "4"], "--cpus goes with --cluster slurm"),
])
def test_bad_grid_is_one_line_and_exit_2_before_any_job(change, message, tmp_path, capsys):
    import sweep
    argv = sweep_cmd(tmp_path / "sweep")[2:]  # without python sweep.py
    for flag, value in zip(change[::2], change[1::2]):
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    code, err = exit_lines(sweep.main, argv, capsys)
    assert code == 2 and len(err) == 1 and message in err[0] and err[0].startswith("sweep.py: error:"), err
    assert not os.path.exists(tmp_path / "sweep")


def test_a_grid_warns_once_of_runs_that_train_nothing(tmp_path, capsys):
    """A grid whose --total-steps is below TD3's 25k start steps and BEL's 10k warm-up: each
    script's warning once, not once per run, and the grid goes on."""
    import sweep
    sweep.parse_args(["--envs", "HalfCheetah-v4", "--seeds", "0-2", "--algos", "bel,td3-ensemble,td3",
                      "--out", str(tmp_path / "sweep"), "--total-steps", "2000"])
    warned = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert sorted(warned) == sorted(f"warning: {flag} {steps} is not below --total-steps 2000: this run takes random "
                                    f"actions only and trains no learner (give a smaller {flag})"
                                    for flag, steps in (("--start-steps", 25000), ("--warmup-steps", 10000)))


def test_an_ablations_own_flag_wins_over_a_run_option():
    """--alpha 0.5 beside bel and bel-no-btt: bel runs with alpha 0.5, bel-no-btt keeps its alpha 0
    (Figure 3b's no-BTT arm), each in its folder."""
    import sweep
    args = sweep.parse_args(["--envs", "HalfCheetah-v4", "--seeds", "0", "--algos", "bel,bel-no-btt,bel-no-brp",
                             "--out", "unused", "--alpha", "0.5", "--brp-max-delta", "0.2"])
    ran = {os.path.basename(j.run_dir): bel.parse_args(j.argv) for j in sweep.jobs(args)}
    assert {name: (a.alpha, a.brp_max_delta) for name, a in ran.items()} == {
        "HalfCheetah-v4__bel__seed0": (0.5, 0.2), "HalfCheetah-v4__bel-no-btt__seed0": (0.0, 0.2),
        "HalfCheetah-v4__bel-no-brp__seed0": (0.5, 0.0)}


def test_bels_own_options_go_to_no_td3_ensemble_job():
    """--alpha and --brp-step beside bel and td3-ensemble: bel's jobs get them, td3-ensemble's (which bel.py
    --ensemble now refuses them for) do not; a grid where no run takes them is one line."""
    import sweep
    grid = ["--envs", "HalfCheetah-v4", "--seeds", "0", "--out", "unused", "--alpha", "0.5", "--brp-step", "floor"]
    args = sweep.parse_args(grid + ["--algos", "bel,td3-ensemble"])
    argv = {os.path.basename(j.run_dir): j.argv for j in sweep.jobs(args)}
    assert argv["HalfCheetah-v4__bel__seed0"][4:8] == ["--alpha", "0.5", "--brp-step", "floor"]
    assert not {"--alpha", "--brp-step"} & set(argv["HalfCheetah-v4__td3-ensemble__seed0"])
    with pytest.raises(plumbing.UsageError, match=r"no run of this grid takes --alpha 0\.5 \(bel\.py; td3-ensemble has"):
        sweep.parse_args(grid + ["--algos", "td3-ensemble"])
    with pytest.raises(plumbing.UsageError, match=r"no run of this grid takes --nope 1 \(bel\.py\)$"):
        sweep.parse_args(grid[:6] + ["--nope", "1", "--algos", "td3-ensemble"])


def test_sweep_with_a_failed_job_exits_1_naming_it(tmp_path, capsys):
    """A job that stops at a NaN (--lr 1e30): the sweep names it with the job's own one-line error and
    exits 1. The job ends in an exception that submitit records (its result file), so the sweep does
    not wait for a result that never comes."""
    import sweep
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(sweep_cmd(tmp_path / "sweep", "--lr", "1e30", algos="bel", seeds="0")[2:])
    printed = capsys.readouterr()
    assert exit_info.value.code == 1, printed.out + printed.err[-2000:]
    assert "HalfCheetah-v4__bel__seed0: failed (bel.py: error: generation 0, offspring 0: " in printed.out, printed.out
    assert len(glob.glob(str(tmp_path / "sweep" / "submitit" / "*" / "*_result.pkl"))) == 1
    assert "1 of 1 runs failed (HalfCheetah-v4__bel__seed0)" in printed.err.strip().splitlines()[-1]


class FakeExecutor:
    """submitit's executor as sweep.py uses it, without processes: the k-th local job submitted
    finishes on its (k + 2)-th poll, so no two finish at once, leaving a finished run's eval.csv and
    config.json (steps 600 of 600); `before` holds how many were in flight at each submit.
    submit_array (SLURM) records the jobs it is given."""

    def __init__(self):
        self.in_flight, self.submitted, self.before = [], [], []

    def submit(self, job):
        executor, polls, needed = self, [], len(self.submitted) + 2

        class Future:
            paths = types.SimpleNamespace(stderr="log")

            def done(self):
                polls.append(1)
                if len(polls) == needed:
                    executor.in_flight.remove(job.run_dir)
                    os.makedirs(job.run_dir)
                    with open(os.path.join(job.run_dir, "eval.csv"), "w") as f:
                        f.write("steps\n600\n")
                    json.dump({"total_steps": 600}, open(os.path.join(job.run_dir, "config.json"), "w"))
                return len(polls) >= needed

            def result(self):
                return job.run_dir

        self.before.append(len(self.in_flight))
        self.in_flight.append(job.run_dir)
        self.submitted.append(job.run_dir)
        return Future()

    def submit_array(self, jobs):
        self.submitted += [job.run_dir for job in jobs]
        return [types.SimpleNamespace(job_id=f"4242_{i}") for i in range(len(jobs))]


def test_local_sweep_runs_parallel_jobs_at_a_time_and_says_when_plot_cannot_tabulate(tmp_path, capsys, monkeypatch):
    """--parallel N with the local executor: five jobs of different lengths, each submitted once, N of
    them in flight while enough are left (all five at N = 9), a next one as soon as one finishes (not
    once a batch has). Then plot.py over the
    finished runs: a run folder it cannot read is one line and exit 1; plot.py's own exit without
    matplotlib (results.md written, no PNG) is not an error of the sweep."""
    import plot
    import sweep
    tabulated = []
    monkeypatch.setattr(sweep, "time", types.SimpleNamespace(sleep=lambda seconds: None))
    monkeypatch.setattr(plot, "main", lambda argv: tabulated.append(argv))
    names = [f"HalfCheetah-v4__bel__seed{s}" for s in range(5)]
    for parallel, before in ((1, [0, 0, 0, 0, 0]), (2, [0, 1, 1, 1, 1]), (9, [0, 1, 2, 3, 4])):
        ex = FakeExecutor()
        monkeypatch.setattr(sweep, "executor", lambda args: ex)
        cmd = sweep_cmd(tmp_path / f"parallel{parallel}", algos="bel", seeds="0-4")[2:]
        cmd[cmd.index("--parallel") + 1] = str(parallel)
        sweep.main(cmd)
        assert [os.path.basename(d) for d in ex.submitted] == names and ex.before == before, (parallel, ex.before)
        printed = capsys.readouterr().out
        assert all(f"  {name}: done" in printed for name in names), printed
        assert [os.path.basename(d) for d in tabulated.pop()[:5]] == names
    for code, line in ((1, None), ("plot.py: error: x holds no eval.csv", "x holds no eval.csv")):
        def stops(argv, code=code):
            raise SystemExit(code)
        monkeypatch.setattr(plot, "main", stops)
        monkeypatch.setattr(sweep, "executor", lambda args: FakeExecutor())
        cmd = sweep_cmd(tmp_path / f"plot{code != 1}", algos="bel", seeds="0")[2:]
        if line is None:
            sweep.main(cmd)
            assert capsys.readouterr().err == ""
        else:
            code, err = exit_lines(sweep.main, cmd, capsys)
            assert code == 1 and err == [f"sweep.py: error: plot.py could not tabulate the finished runs: {line}"], err


def test_sweep_submits_to_slurm_with_its_flags(tmp_path):
    """No SLURM here: stand-ins for sbatch (it records the script it is given) and srun on PATH. The
    array job asks for the partition, time limit, CPUs, GPUs and parallelism given, and for the
    signal before the time limit on which submitit checkpoints and requeues the job. --device cuda
    is left to the nodes: this machine's lack of CUDA refuses only a local grid."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text('#!/bin/bash\nfor a in "$@"; do [ -f "$a" ] && cat "$a" >> "$SBATCH_LOG"; done\n'
                                    'echo "Submitted batch job 4242"\n')
    (bin_dir / "srun").write_text("#!/bin/bash\nexit 0\n")
    for f in ("sbatch", "srun"):
        os.chmod(bin_dir / f, 0o755)
    log = tmp_path / "sbatch.log"
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "SBATCH_LOG": str(log)}
    cmd = sweep_cmd(tmp_path / "sweep", "--cluster", "slurm", "--partition", "gpu", "--time-min", "90",
                    "--cpus", "4", "--gpus", "1", "--device", "cuda")  # checked where the jobs run, not here
    cmd[cmd.index("--parallel") + 1] = "3"
    proc = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("SLURM job 4242_") == 4
    if not torch.cuda.is_available():
        local = subprocess.run(sweep_cmd(tmp_path / "local", "--device", "cuda"), cwd=HERE, capture_output=True,
                               text=True, timeout=120)
        assert local.returncode == 2 and local.stderr.strip().splitlines() == [
            "sweep.py: error: HalfCheetah-v4__bel__seed0: --device cuda was asked for but torch sees no CUDA device; "
            "use --device cpu"], local.stderr
    script = log.read_text()
    for line in ("#SBATCH --array=0-3%3", "#SBATCH --partition=gpu", "#SBATCH --time=90",
                 "#SBATCH --cpus-per-task=4", "#SBATCH --gpus-per-node=1", "#SBATCH --signal=USR2@"):
        assert line in script, line


def test_sweep_to_slurm_without_slurm_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    """--cluster slurm where srun is not on PATH: one line that says so and what to do, and nothing else
    printed, before any run folder."""
    import sweep
    monkeypatch.setenv("PATH", str(tmp_path))  # no srun here
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(sweep_cmd(tmp_path / "sweep", "--cluster", "slurm")[2:])
    printed = capsys.readouterr()
    err = printed.err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and printed.out == "", printed
    assert err[0].startswith("sweep.py: error: --cluster slurm needs SLURM here") and err[0].endswith("use --cluster local")
    assert not glob.glob(str(tmp_path / "sweep" / "HalfCheetah*"))


def test_play_video_writes_a_gif_or_says_why(first_run, tmp_path):
    """--play --video: a GIF of the first episode where MuJoCo renders offscreen, else one line and exit 2."""
    gif = tmp_path / "center.gif"
    proc = subprocess.run([sys.executable, "bel.py", "--play", first_run, "--episodes", "1", "--video", str(gif),
                           "--video-steps", "10"],
                          cwd=HERE, capture_output=True, text=True, timeout=300)
    if proc.returncode == 0:
        assert gif.read_bytes()[:4] == b"GIF8" and "(10 frames)" in proc.stdout
    else:
        assert proc.returncode == 2 and "cannot render offscreen" in proc.stderr and "Traceback" not in proc.stderr


# ------------------------------------------------------------------------------------------------
# --matmul bf16: the learner's update only; exact fp32 everywhere else
# ------------------------------------------------------------------------------------------------

def precision():
    """What a CPU matmul does here: "bf16" under bf16 autocast, else oneDNN's fp32 setting."""
    if torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16:
        return "bf16"
    return torch.backends.mkldnn.matmul.fp32_precision


def spy(seen, name, fn):
    """fn, recording the matmul precision in force at each call under seen[name]."""
    def wrapped(*a, **k):
        seen.setdefault(name, set()).add(precision())
        return fn(*a, **k)
    return wrapped


@pytest.fixture(scope="module")
def bf16_run(tmp_path_factory):
    """A tiny BEL run with --matmul bf16, with the precision in force at each step of the loop
    and what the run printed to stderr, and the same run again in another process."""
    seen, patch = {}, pytest.MonkeyPatch()
    for module, name in [(td3.TD3, "update"), (bel, "brp"), (bel, "sensitivity"), (bel, "divergence"),
                         (bel, "recombine"), (bel, "rollout"), (plumbing, "evaluate")]:
        patch.setattr(module, name, spy(seen, name, getattr(module, name)))
    again = tmp_path_factory.mktemp("bf16-again") / "run"  # the same run in another process, on the other core
    proc = subprocess.Popen([sys.executable, "bel.py", *TINY, "--matmul", "bf16", "--run-dir", str(again)], cwd=HERE,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    before, err = precision(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            run_dir = tiny_run(tmp_path_factory.mktemp("bf16"), "--matmul", "bf16")
    finally:
        patch.undo()
        again_err = proc.communicate(timeout=300)[1]
    assert proc.returncode == 0, again_err[-2000:]
    return run_dir, seen, before, err.getvalue(), str(again)


def test_matmul_bf16_is_scoped_to_the_learners_update(bf16_run):
    """With --matmul bf16 every TD3 update runs under bf16 autocast, and BRP (eq. 5 and its search),
    the logged divergences, recombination, roll-outs and evaluation under the setting the process
    had before, which is left as it was."""
    _, seen, before, _, _ = bf16_run
    assert before != "bf16" and precision() == before
    assert set(seen) == {"update", "brp", "sensitivity", "divergence", "recombine", "rollout", "evaluate"}
    assert seen.pop("update") == {"bf16"}
    assert all(v == {before} for v in seen.values()), seen


def test_brp_under_matmul_bf16_puts_every_offspring_within_eps(bf16_run):
    """BRP's divergences (measured in fp32, as the test above shows) are within eps of their targets."""
    rows = [r for r in read_rows(bf16_run[0], "population.csv") if r["brp_target"]]
    assert len(rows) >= 4
    assert all(abs(float(r["brp_divergence"]) - float(r["brp_target"])) <= 5e-3 for r in rows)


def test_same_seed_twice_with_matmul_bf16_gives_the_same_run(bf16_run, first_run):
    """A second bf16 run of the seed, in another process, equals the first, file for file, and differs
    from the fp32 run."""
    again = bf16_run[-1]
    assert read_rows(again, "population.csv") != read_rows(first_run, "population.csv")
    for name in ("eval.csv", "population.csv", "generations.csv"):
        assert read_rows(again, name) == read_rows(bf16_run[0], name)
    assert all(torch.equal(a, b) for a, b in zip(load_center(again)[0].state_dict().values(),
                                                  load_center(bf16_run[0])[0].state_dict().values()))


def test_config_records_the_matmul_and_the_cpus_bf16_units(bf16_run, first_run):
    """config.json has matmul, cpu_bf16 (amx_bf16, avx512_bf16 or an ARM CPU's bf16 in /proc/cpuinfo)
    and bf16_in_effect (whether a bf16 product differs from fp32's here); where the CPU has no bf16
    units, a bf16 run says in one line that it is slower than fp32 here."""
    flags = set(open("/proc/cpuinfo").read().split()) if os.path.exists("/proc/cpuinfo") else set()
    run_dir, _, _, err, _ = bf16_run
    assert json.load(open(os.path.join(run_dir, "config.json")))["matmul"] == "bf16"
    cfg = json.load(open(os.path.join(first_run, "config.json")))
    assert cfg["matmul"] == "fp32" and cfg["cpu_bf16"] is bool(flags & {"amx_bf16", "avx512_bf16", "bf16"})
    a, b = torch.ones(64, 64), torch.full((64, 64), 1 + 2 ** -10)  # 1 + 2^-10 rounds to 1 in bf16
    with td3.matmul_precision("bf16"):
        rounded = torch.equal((a @ b).float(), torch.full((64, 64), 64.0))
    assert rounded and cfg["bf16_in_effect"] is True  # autocast rounds on every CPU, with bf16 units or not
    notes = [line for line in err.splitlines() if "--matmul bf16" in line]
    assert len(notes) == (0 if cfg["cpu_bf16"] else 1) and all("slower than fp32" in line for line in notes)


def test_resume_keeps_the_runs_matmul(checkpointed_runs, bf16_run, tmp_path, capsys):
    """A resume takes the run's matmul (fp32 for a config.json from before the option); another
    --matmul on --resume is one line and exit 2. sweep.py passes --matmul to both scripts."""
    assert bel.parse_args(["--resume", bf16_run[0]]).matmul == "bf16"
    old = tmp_path / "old"
    old.mkdir()
    cfg = json.load(open(os.path.join(checkpointed_runs[0], "config.json")))
    json.dump({k: v for k, v in cfg.items() if k != "matmul"}, open(old / "config.json", "w"))
    assert bel.parse_args(["--resume", str(old)]).matmul == "fp32"
    code, err = exit_lines(bel.main, ["--resume", checkpointed_runs[0], "--matmul", "bf16"], capsys)
    assert code == 2 and len(err) == 1 and "made with --matmul fp32" in err[0]
    import sweep
    options = sweep.parse_args(["--envs", "HalfCheetah-v4", "--seeds", "0", "--algos", "bel,td3", "--out",
                                str(tmp_path / "s"), "--matmul", "bf16"]).options
    assert options == {"bel": ["--matmul", "bf16"], "td3": ["--matmul", "bf16"]}


def test_matmul_precision_is_restored_after_train_even_when_it_fails():
    """TD3.train(matmul="bf16") leaves the process's setting as it found it, after a failing
    actor loss too, and an fp32 learner trained after it equals one trained before it, bit for bit."""
    def learner(matmul):
        torch.manual_seed(0)
        return td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=2, batch_size=8, matmul=matmul)

    buf = td3.ReplayBuffer(OBS, ACT, 16)
    buf.extend(td3.transition_rows(*zip(*make_transitions([0, 1, 0, 0, 1, 0], 2))))
    before = precision()
    assert before != "bf16"
    first = learner("fp32")
    first.train(buf, 5, generator=torch.Generator().manual_seed(1))
    inside = []
    learner("bf16").train(buf, 5, lambda q1, pi, obs: inside.append(precision()) or -q1.mean((1, 2)),
                          torch.Generator().manual_seed(1))
    assert inside == ["bf16"] * 5 and precision() == before

    def failing(q1, pi, obs):
        raise ValueError("a failing actor loss")
    with pytest.raises(ValueError):
        learner("bf16").train(buf, 1, failing)
    assert precision() == before
    again = learner("fp32")
    again.train(buf, 5, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(p, q) for p, q in zip(first.online, again.online))


def test_bench_precision_and_numerics_run_on_a_saved_state(first_run, capsys):
    """bench.py --precision --quick: fp32 and bf16 rows with their ratio at each thread count;
    numerics.py on a run's checkpoint: every loss and layer, and the drift of two fp32 learners on
    one minibatch stream is exactly 0, on two streams above 0; bf16's errors lie in (0, 5%), its
    gradients' cosines in (0.5, 1] and its drift above 0."""
    import bench
    import numerics
    threads = torch.get_num_threads()
    try:
        bench.precision(quick=True)
        numerics.main(["--state", first_run, "--batches", "2", "--updates", "20", "--threads", "1"])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    rows = re.findall(r"^\| 64-64 \| (\d+) \| (\d+) \| (\d+) \| ([\d.]+)x \|$", out, re.M)
    assert [int(r[0]) for r in rows] == sorted({1, min(2, os.cpu_count()), os.cpu_count()}), out
    errors = dict(re.findall(r"^\| (Q|actions|y|critic loss|actor loss) \| ([\d.e+-]+) \|", out, re.M))
    cosines = re.findall(r"^\| (?:actor|critic) layer \d (?:weight|bias) \| ([\d.]+) \|", out, re.M)
    assert set(errors) == {"Q", "actions", "y", "critic loss", "actor loss"} and len(cosines) == 12
    drift = {label: [float(v) for v in values.split(" | ")] for label, values in
             re.findall(r"^\| (fp32 / \w+, [\w ]+) \| (.+) \|$", out, re.M)}
    assert drift["fp32 / fp32, same random stream"] == [0.0, 0.0]
    assert all(v > 0 for v in drift["fp32 / fp32, another random stream"])
    # Q, the actions and y within 5%; the losses, small differences of such values, only move
    assert all(0 < float(errors[k]) < 0.05 for k in ("Q", "actions", "y")), out
    assert all(0 < float(e) < math.inf for e in errors.values()), out
    assert all(0.5 < float(c) <= 1 for c in cosines), out
    assert all(v > 0 for v in drift["fp32 / bf16, same random stream"])


def test_numerics_drift_is_eq_7_after_k_updates_on_one_stream(first_run, capsys):
    """numerics.py's item b, fp32 against bf16 on one minibatch stream: at k = 10 and 20 updates, eq. 7 by hand
    (the root mean square of the action difference on the 2000 buffer states, averaged over members) between an
    fp32 and a bf16 learner each trained k updates in one go from the checkpoint on the stream of seed 10."""
    import numerics
    cfg = json.load(open(os.path.join(first_run, "config.json")))
    ckpt = torch.load(os.path.join(first_run, "checkpoint.pt"), weights_only=False)
    numerics.drift(cfg, ckpt, 20)
    row = re.search(r"^\| fp32 / bf16, same random stream \| (.+) \|$", capsys.readouterr().out, re.M).group(1)
    buffer = numerics.replay_buffer(cfg, ckpt)
    on = buffer.sample(2000, torch.Generator().manual_seed(1))[0]
    by_hand = []
    for k in (10, 20):
        actions = []
        for matmul in ("fp32", "bf16"):
            learner, actor_loss = numerics.rebuild(cfg, ckpt, matmul)
            learner.train(buffer, k, actor_loss, torch.Generator().manual_seed(10))
            with torch.no_grad():
                actions.append(learner.pi(learner.actor, on.expand(learner.n, -1, -1)).double())
        by_hand.append(((actions[0] - actions[1]) ** 2).mean(dim=(1, 2)).sqrt().mean().item())
    assert row.split(" | ") == [f"{d:.2e}" for d in by_hand] and by_hand[0] > 0


def test_numerics_one_update_is_the_relative_error_on_each_minibatch(first_run, capsys):
    """numerics.py's item a over 3 minibatches: Q's row is the median and the largest of the three
    |Q_bf16 - Q_fp32| / |Q_fp32| (Frobenius norms over members and batch) computed here from the
    checkpoint's critic on the minibatches of the stream of seed 0; each gradient's worst cosine is at
    most its median. A BEL state's actor loss is eq. 8 against its center (spied)."""
    import statistics
    import numerics
    from td3 import matmul_precision
    cfg = json.load(open(os.path.join(first_run, "config.json")))
    ckpt = torch.load(os.path.join(first_run, "checkpoint.pt"), weights_only=False)
    numerics.single_update(cfg, ckpt, 3)
    out = capsys.readouterr().out
    buffer, gen, errors = numerics.replay_buffer(cfg, ckpt), torch.Generator().manual_seed(0), []
    for _ in range(3):
        obs, action = buffer.sample((cfg["n_offspring"], cfg["batch_size"]), gen)[:2]
        torch.randn(action.shape, generator=gen)  # the target-policy noise the update draws next
        q = {}
        for matmul in ("fp32", "bf16"):
            learner = numerics.rebuild(cfg, ckpt, matmul)[0]
            with matmul_precision(matmul), torch.no_grad():
                q[matmul] = learner.q(learner.critic, obs, action).double()
        errors.append(((q["bf16"] - q["fp32"]).norm() / q["fp32"].norm()).item())
    assert len(set(errors)) == 3
    assert re.search(r"^\| Q \| ([\d.e+-]+) \| ([\d.e+-]+) \|$", out, re.M).groups() == (
        f"{statistics.median(errors):.2e}", f"{max(errors):.2e}")
    cosines = re.findall(r"^\| (?:actor|critic) layer \d (?:weight|bias) \| ([\d.]+) \| ([\d.]+) \|$", out, re.M)
    assert len(cosines) == 12 and all(float(worst) <= float(median) for median, worst in cosines), out
    given = []  # the actor loss of a BEL state is eq. 8 against its center, with the run's targets, sigma and alpha
    spy = lambda center, targets, sigma, alpha: given.append((center.state_dict(), targets, sigma, alpha)) or "eq. 8"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(numerics, "btt_loss", spy)
        assert numerics.rebuild(cfg, ckpt, "fp32")[1] == "eq. 8"
    (center, targets, sigma, alpha), = given
    assert targets is ckpt["generation"]["btt_targets"] and targets[0] is not None
    assert (sigma, alpha) == (cfg["sigma"], cfg["alpha"]) and all(torch.equal(center[k], v) for k, v in ckpt["center"].items())


def test_numerics_runs_on_a_td3_state(td3_run, tmp_path, capsys, monkeypatch):
    """numerics.py on td3_baseline.py's checkpoint (policy delay 2, eq. 4's actor loss) on the --threads
    given: its one update steps the actor too, so every loss has its row and each actor layer's gradient
    its cosine. --make-state makes such a state: a TD3 run at the paper's sizes to 100k env steps."""
    import numerics
    import td3_baseline
    assert json.load(open(os.path.join(td3_run, "config.json")))["policy_delay"] == 2
    threads, used = torch.get_num_threads(), []
    monkeypatch.setattr(plumbing, "set_threads", lambda n, set_threads=plumbing.set_threads: used.append(n) or set_threads(n))
    try:
        numerics.main(["--state", td3_run, "--batches", "1", "--updates", "2", "--threads", "1"])
    finally:
        torch.set_num_threads(threads)
    assert used == [1]
    out = capsys.readouterr().out
    errors = dict(re.findall(r"^\| (Q|actions|y|critic loss|actor loss) \| ([\d.e+-]+) \|", out, re.M))
    cosines = re.findall(r"^\| actor layer \d (?:weight|bias) \| ([\d.]+) \|", out, re.M)
    assert set(errors) == {"Q", "actions", "y", "critic loss", "actor loss"} and len(cosines) == 6, out
    assert all(0.5 < float(c) <= 1 for c in cosines), out
    made = []
    monkeypatch.setattr(td3_baseline, "main", made.append)
    for extra, want in (([], None), (["--threads", "3"], 3)):
        numerics.main(["--make-state", str(tmp_path / "state"), *extra])
        args = td3_baseline.parse_args(made.pop())
        assert (args.total_steps, list(args.hidden), args.batch_size, args.threads, args.run_dir) == (
            100_000, [256, 256], 256, want, str(tmp_path / "state"))


@pytest.mark.parametrize("script, argv, message", [
    ("bench", ["--brp-states", "1024"], "--brp-states does nothing for the table"),
    ("bench", ["--precision", "--matmul", "bf16"], "--matmul does nothing with --precision"),
    ("bench", ["--precision", "--scaling"], "--precision and --scaling: give one mode at a time"),
    ("bench", ["--matmul", "fp16"], "argument --matmul: invalid choice"),
    ("bench", ["--brp", "results/a", "results/a/"], "--brp: results/a/ is given twice; each run counts once"),
    ("numerics", ["--threads", "-1"], "--threads must be at least 1, got -1"),
    ("numerics", ["--updates", "0"], "--updates must be at least 1, got 0"),
    ("numerics", ["hand-edited"], "config.json and checkpoint.pt do not make a learner (KeyError 'noise_in_action_units')"),
    ("numerics", ["--make-state"], "exists: give a new folder, or use it with --state"),
    ("numerics", ["--make-state", "--batches", "3"], "--make-state only makes the state; run --state RUN_DIR"),
    ("numerics", ["--make-state", "--state", "x"], "--make-state only makes the state; run --state RUN_DIR"),
    *[("numerics", [change], message) for change, message in [
        ({"batch_size": 0}, "config.json has batch_size 0, where a run writes a whole number >= 1"),
        ({"batch_size": "16"}, 'config.json has batch_size "16", where'),
        ({"policy_delay": 0}, "config.json has policy_delay 0, where a run writes a whole number >= 1"),
        ({"sigma": 0}, "config.json has sigma 0, where a run writes a number > 0"),
        ({"sigma": "0.2"}, 'config.json has sigma "0.2", where'),
        ({"tau": 2}, "config.json has tau 2, where a run writes a number in [0, 1]"),
        ({"gamma": 1.5}, "config.json has gamma 1.5, where a run writes a number in [0, 1]"),
        ({"lr": 0}, "config.json has lr 0, where a run writes a number > 0"),
        ({"alpha": -0.5}, "config.json has alpha -0.5, where a run writes a number >= 0"),
    ]],
])
def test_bench_and_numerics_bad_input_is_one_line_and_exit_2(script, argv, message, first_run, tmp_path, capsys):
    """Bad options, and a config.json that reads but lacks what the learner is built from or holds a
    setting of another kind than a run writes: one line, exit 2 (not a traceback in the first update)."""
    import bench
    import numerics
    if argv == ["hand-edited"] or isinstance(argv[0], dict):
        run_dir = tmp_path / "run"
        shutil.copytree(first_run, run_dir)
        cfg = json.load(open(run_dir / "config.json"))
        if argv == ["hand-edited"]:
            del cfg["noise_in_action_units"]
        else:
            cfg.update(argv[0])
        json.dump(cfg, open(run_dir / "config.json", "w"))
        argv = ["--state", str(run_dir)]
    elif argv[0] == "--make-state":  # an existing folder: the make-state run never starts
        argv = ["--make-state", first_run, *argv[1:]]
    elif script == "numerics":
        argv = argv + ["--state", first_run]
    threads = torch.get_num_threads()
    try:
        code, err = exit_lines(bench.main if script == "bench" else numerics.main, argv, capsys)
    finally:
        torch.set_num_threads(threads)
    assert code == 2 and len(err) == 1 and message in err[0] and err[0].startswith(f"{script}.py: error:"), err


def test_numerics_takes_the_settings_every_algorithm_writes():
    """numerics.py's settings check passes the config of a run of every algorithm sweep.py runs, at
    their edges too (bel-no-btt's alpha 0, gamma 1, tau 0 and 1), and refuses what is just past them."""
    import numerics
    import sweep
    import td3_baseline
    for algo, (script, extra) in sweep.ALGOS.items():
        module = bel if script == "bel" else td3_baseline
        written = "td3" if script == "td3_baseline" else "td3-ensemble" if "--ensemble" in extra else "bel"
        cfg = {**vars(module.parse_args(["--env", "HalfCheetah-v4", *extra])), "algo": written}
        assert numerics.settings_problem(cfg) is None, algo
        for edge in ({"gamma": 1.0}, {"tau": 0.0}, {"tau": 1.0}, {"alpha": 0.0}, {"lr": 1e-9}):
            assert numerics.settings_problem({**cfg, **edge}) is None, (algo, edge)
        for past in ({"gamma": 1.01}, {"tau": -0.01}, {"lr": 0.0}, {"batch_size": 1.0}):
            assert numerics.settings_problem({**cfg, **past}), (algo, past)


@pytest.mark.parametrize("mode, where", [(["--precision"], "precision"), (["--scaling"], "scaling"),
                                         (["--brp"], "brp_steps"), ([], "bench_update")])
def test_bench_stopped_with_ctrl_c_is_one_line_and_exit_130(mode, where, monkeypatch, capsys):
    """Ctrl-C in any of bench.py's modes (three were a traceback): one line, exit code 130."""
    import bench

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, where, interrupted)
    threads = torch.get_num_threads()
    try:
        code, err = exit_lines(bench.main, mode + ["--quick"] * (where != "brp_steps"), capsys)
    finally:
        torch.set_num_threads(threads)
    assert code == 130 and err == ["bench.py: interrupted; every file written so far is complete (the rows printed so "
                                   "far were measured in full)"]


def test_matmul_bf16_rounds_the_hidden_layers_and_keeps_the_output_layer_fp32():
    """Under --matmul bf16 the critic's Q equals, bit for bit, the hand computation: each hidden layer
    b + x W on bf16 copies of x, W and b, then ReLU; the output layer on fp32 copies of all three."""
    torch.manual_seed(0)
    learner = td3.TD3(OBS, ACT, LOW, HIGH, (32, 32), n=3, matmul="bf16")
    obs, action = torch.randn(3, 16, OBS), torch.rand(3, 16, ACT) * 2 - 1
    with td3.matmul_precision("bf16"), torch.no_grad():
        q = learner.q(learner.critic, obs, action)
    x = torch.cat([obs, action], -1).repeat(2, 1, 1)
    *hidden, (w, b) = zip(learner.critic.weights, learner.critic.biases)
    with torch.no_grad():
        for wh, bh in hidden:
            x = torch.relu(torch.baddbmm(bh.bfloat16(), x.bfloat16(), wh.bfloat16()))
        hand = torch.baddbmm(b, x.float(), w).unflatten(0, (2, 3))
    assert q.dtype == torch.float32 and torch.equal(q, hand)
    with torch.no_grad():
        assert not torch.equal(q, learner.q(learner.critic, obs, action))  # fp32 outside the block


def test_matmul_bf16_uses_the_weights_of_each_step():
    """k bf16 updates in one train() call equal k calls of one update each on the same random stream:
    each step's bf16 copies are made from the weights the optimizer has just changed."""
    buf = td3.ReplayBuffer(OBS, ACT, 16)
    buf.extend(td3.transition_rows(*zip(*make_transitions([0, 1, 0, 0, 1, 0], 2))))
    learners = []
    for calls in ([4], [1, 1, 1, 1]):
        torch.manual_seed(0)
        learner, gen = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=2, batch_size=8, matmul="bf16"), torch.Generator().manual_seed(1)
        for k in calls:
            learner.train(buf, k, generator=gen)
        learners.append(learner)
    assert all(torch.equal(p, q) for p, q in zip(learners[0].online, learners[1].online))


# ------------------------------------------------------------------------------------------------
# The GPU path (python -m pytest -m cuda): skipped where torch sees no CUDA device
# ------------------------------------------------------------------------------------------------

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device; torch sees none")


@pytest.mark.cuda
@cuda
def test_cuda_run_resumes_and_plays_on_the_cpu(tmp_path):
    """--device cuda end to end: eq. 8 through several generations, a kill -9 after a checkpoint
    and --resume to the end, then --play of its center.pt on the CPU."""
    run_dir = str(tmp_path / "run")
    kill_at(TINY + ["--device", "cuda", "--total-steps", "2000", "--run-dir", run_dir], "steps 1200/").join()
    assert int(read_eval(run_dir)[-1]["steps"]) < 2000
    bel.main(["--resume", run_dir])
    rows = read_eval(run_dir)
    assert int(rows[-1]["steps"]) >= 2000 and int(rows[-1]["generation"]) >= 3
    assert [r for r in read_rows(run_dir, "population.csv") if r["trained_divergence"]]  # eq. 8 ran
    proc = subprocess.run([sys.executable, "bel.py", "--play", run_dir, "--episodes", "1"], cwd=HERE,
                          capture_output=True, text=True, timeout=300, env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})
    assert proc.returncode == 0 and "over 1 episodes" in proc.stdout, proc.stderr[-2000:]


@pytest.mark.cuda
@cuda
def test_cuda_update_equals_the_cpu_update():
    """One eq. 8 update of a 5-member learner on the GPU equals the same update on the CPU, from the
    same parameters, minibatch and noise, to float tolerance."""
    n = 5
    torch.manual_seed(0)
    learners = {d: td3.TD3(OBS, ACT, LOW, HIGH, (16, 16), n=n, device=d) for d in ("cpu", "cuda")}
    learners["cuda"].load_state_dict(learners["cpu"].state_dict())
    center = td3_actor(3, OBS, ACT, (16, 16), low=LOW, high=HIGH)
    targets = [0.05, 0.2, 0.4, 0.6, 0.8]
    batch, noise = member_batch(n, 32, seed=4)
    for device, learner in learners.items():
        loss = btt.btt_loss(copy.deepcopy(center).to(device), targets, 0.1, 1.0)
        learner.update([x.to(device) for x in batch], noise.to(device), loss)
    for p, q in zip(learners["cpu"].online, learners["cuda"].online):
        torch.testing.assert_close(p, q.cpu(), rtol=1e-4, atol=1e-5)


@pytest.mark.cuda
@cuda
def test_cuda_matmul_bf16_is_tf32_in_the_update_only():
    """On CUDA, --matmul bf16 means TF32 inside TD3.train and leaves the flag as it was after it; the
    losses of 20 updates stay within 5% of fp32's from the same state and minibatch stream."""
    before, seen = torch.backends.cuda.matmul.fp32_precision, []
    buf = td3.ReplayBuffer(OBS, ACT, 16, "cuda")
    buf.extend(td3.transition_rows(*zip(*make_transitions([0, 1, 0, 0, 1, 0], 2))))
    losses = {}
    for matmul in td3.MATMULS:
        torch.manual_seed(0)
        agent = td3.TD3(OBS, ACT, LOW, HIGH, (64, 64), n=3, batch_size=8, matmul=matmul, device="cuda")
        actor_loss = (lambda q1, pi, obs: seen.append(torch.backends.cuda.matmul.fp32_precision) or -q1.mean((1, 2)))
        losses[matmul] = agent.train(buf, 20, actor_loss if matmul == "bf16" else None,
                                     torch.Generator("cuda").manual_seed(0))
    assert seen == ["tf32"] * 20 and torch.backends.cuda.matmul.fp32_precision == before
    for k in ("critic_loss", "actor_loss"):
        torch.testing.assert_close(torch.tensor(losses["bf16"][k]), torch.tensor(losses["fp32"][k]), rtol=5e-2, atol=1e-3)


@pytest.mark.cuda
@cuda
def test_cuda_train_makes_no_host_synchronisation_per_step():
    """TD3.train on the GPU waits for the device only at its end: 30 steps of eq. 8 training make
    as many synchronising calls as 1 step (counted by torch.cuda.set_sync_debug_mode)."""
    import warnings
    torch.manual_seed(0)
    agent = td3.TD3(OBS, ACT, LOW, HIGH, (8, 8), n=3, batch_size=8, device="cuda")
    buf = td3.ReplayBuffer(OBS, ACT, 16, "cuda")
    buf.extend(td3.transition_rows(*zip(*make_transitions([0, 1, 0, 0, 1, 0], 2))))
    loss = btt.btt_loss(td3_actor(1, OBS, ACT, (8, 8), low=LOW, high=HIGH).cuda(), [0.1, 0.2, 0.3], 0.1, 1.0)
    gen = torch.Generator("cuda").manual_seed(0)
    agent.train(buf, 2, loss, gen)  # first allocations
    syncs = {}
    for steps in (1, 30):
        torch.cuda.synchronize()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            try:
                agent.train(buf, steps, loss, gen)
            finally:
                torch.cuda.set_sync_debug_mode("default")
        syncs[steps] = sum("synchroniz" in str(w.message) for w in caught)
    assert syncs[1] >= 1 and syncs[30] == syncs[1], syncs  # >= 1: the final read of the losses is seen


@pytest.mark.cuda
@cuda
def test_cuda_td3_baseline_end_to_end(tmp_path):
    """td3_baseline.py --device cuda: a run with evaluations, a kill -9 and --resume to the end."""
    run_dir = str(tmp_path / "run")
    kill_at(TD3_TINY + ["--device", "cuda", "--total-steps", "1200", "--run-dir", run_dir], "steps 800/",
            "td3_baseline.py").join()
    assert int(read_eval(run_dir)[-1]["steps"]) < 1200
    td3_baseline.main(["--resume", run_dir])
    rows = read_eval(run_dir)
    assert [int(r["steps"]) for r in rows] == [200, 400, 600, 800, 1000, 1200]
    assert load_center(run_dir)[1]["device"] == "cuda"


@pytest.mark.script("-c", "import sys, torch, pytest; torch.cuda.is_available = lambda: False; "
                    "sys.exit(pytest.main(['-m', 'cuda', '-q', '-rs', '-p', 'no:cacheprovider', 'test_bel.py']))")
def test_gpu_tests_are_skipped_cleanly_without_cuda(finished):
    """With torch.cuda.is_available faked to False, `pytest -m cuda` collects the GPU tests and
    skips each with its reason, exit code 0."""
    proc, _ = finished
    gpu_tests = [name for name in globals() if name.startswith("test_cuda_")]
    assert proc.returncode == 0, proc.stdout[-2000:]
    assert f"{len(gpu_tests)} skipped" in proc.stdout and "needs a CUDA device; torch sees none" in proc.stdout
    assert " passed" not in proc.stdout and " failed" not in proc.stdout
