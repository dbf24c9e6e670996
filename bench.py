"""Where BEL's time goes on this machine, measured side by side.

    python bench.py           the table for the README (about eight minutes on 2 cores)
    python bench.py --quick   the same table at small sizes, in seconds (for the tests)
    python bench.py --brp [RUN_DIR ...] [--brp-states 256]   eq. 6's step forms on saved centers, no training
    python bench.py --precision   the population update in fp32 and with --matmul bf16, in turns
    python bench.py --matmul bf16   the table with the learner's matmuls in bf16 (items 3-5)
    python bench.py --scaling [--matmul bf16]   the population update's thread scaling, side by side runs, GPU

1. one TD3 update, ours (td3.py, one member) against a plain Fujimoto-style reference written
   below, one thread
2. BRP for 5 offspring: median time and the share of offspring within eps of their target
3. training throughput of one generation (lambda = 5, eq. 8 against a center) in learner updates
   per second, at the paper's sizes and at 64-64: one learner on one thread, lambda separate
   learners on all threads, and the population as one batched learner on all threads
4. the share of a short full run's wall time spent outside gradient updates
5. from these, the expected wall time of a 1M-step run
With CUDA: item 3's population row and item 5 on the GPU, and the batch-1 actor forward (roll-outs)
on the GPU against a CPU copy.
"""
import contextlib
import copy
import csv
import os
import platform
import signal
import statistics
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import bel
import plumbing
from brp import STEPS, brp, divergence, perturb, sensitivity, step_stats
from btt import btt_loss
from td3 import MATMULS, TD3, Actor, ReplayBuffer, transition_rows

OBS, ACT = 17, 6  # HalfCheetah


class RefActor(nn.Module):
    def __init__(self, state_dim, action_dim, max_action, hidden):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(state_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, action_dim)
        self.max_action = max_action

    def forward(self, state):
        return self.max_action * torch.tanh(self.l3(F.relu(self.l2(F.relu(self.l1(state))))))


class RefCritic(nn.Module):
    def __init__(self, state_dim, action_dim, hidden):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(state_dim + action_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)
        self.l4, self.l5, self.l6 = nn.Linear(state_dim + action_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)

    def forward(self, state, action):  # one concatenation for both heads, as Fujimoto's
        sa = torch.cat([state, action], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa))))), self.l6(F.relu(self.l5(F.relu(self.l4(sa)))))

    def Q1(self, state, action):
        sa = torch.cat([state, action], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))


class RefTD3:
    """Fujimoto's TD3 update as published, with BEL's settings: lr 1e-3, the actor every step."""

    def __init__(self, state_dim, action_dim, hidden, lr=1e-3, discount=0.99, tau=0.005,
                 policy_noise=0.2, noise_clip=0.5):
        self.actor = RefActor(state_dim, action_dim, 1.0, hidden)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic = RefCritic(state_dim, action_dim, hidden)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.discount, self.tau, self.policy_noise, self.noise_clip = discount, tau, policy_noise, noise_clip

    def train(self, buf, batch_size):
        ind = np.random.randint(0, buf["size"], size=batch_size)
        state, action, next_state = (torch.FloatTensor(buf[k][ind]) for k in ("state", "action", "next_state"))
        reward, not_done = torch.FloatTensor(buf["reward"][ind]), torch.FloatTensor(buf["not_done"][ind])
        with torch.no_grad():
            noise = (torch.randn_like(action) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
            next_action = (self.actor_target(next_state) + noise).clamp(-1.0, 1.0)
            target_q1, target_q2 = self.critic_target(next_state, next_action)
            target_q = reward + not_done * self.discount * torch.min(target_q1, target_q2)
        current_q1, current_q2 = self.critic(state, action)
        critic_loss = F.mse_loss(current_q1, target_q) + F.mse_loss(current_q2, target_q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        actor_loss = -self.critic.Q1(state, self.actor(state)).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        for net, target in ((self.critic, self.critic_target), (self.actor, self.actor_target)):
            for param, target_param in zip(net.parameters(), target.parameters()):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)


def random_transitions(n, seed=0):
    """n HalfCheetah transitions under uniformly random actions, as ReplayBuffer rows."""
    env = gym.make("HalfCheetah-v4")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    steps = []
    for _ in range(n):
        action = rng.uniform(-1, 1, ACT).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        steps.append((obs, action, reward, next_obs, terminated))
        obs = env.reset()[0] if terminated or truncated else next_obs
    return transition_rows(*zip(*steps))


def bench_update(rows, hidden, batch, block, repeats):
    """Seconds per update, ours and the reference, alternating blocks in one process, one thread."""
    plumbing.set_threads(1)
    buffer = ReplayBuffer(OBS, ACT, len(rows))
    buffer.extend(rows)
    obs, action, reward, next_obs, terminated = (x.numpy() for x in torch.split(rows, buffer.columns, dim=1))
    ref_buf = {"state": obs, "action": action, "reward": reward, "next_state": next_obs,
               "not_done": 1 - terminated, "size": len(rows)}
    ours, ref = TD3(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden, batch_size=batch), RefTD3(OBS, ACT, hidden[0])
    gen = torch.Generator().manual_seed(0)
    ours.train(buffer, block, generator=gen)
    for _ in range(block):
        ref.train(ref_buf, batch)
    times = {"ours": [], "ref": []}
    for _ in range(repeats):
        t = time.perf_counter()
        ours.train(buffer, block, generator=gen)
        times["ours"].append((time.perf_counter() - t) / block)
        t = time.perf_counter()
        for _ in range(block):
            ref.train(ref_buf, batch)
        times["ref"].append((time.perf_counter() - t) / block)
    return statistics.median(times["ours"]), statistics.median(times["ref"])


def bench_brp(rows, hidden, repeats, n=5, max_delta=0.1, eps=5e-3):
    """Median seconds for Algorithm 1 with n offspring, and the share within eps (checked here)."""
    plumbing.set_threads(1)
    times, hits, total = [], 0, 0
    for rep in range(repeats):
        torch.manual_seed(rep)
        center = Actor(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden)
        gen = torch.Generator().manual_seed(rep)
        states = rows[torch.randint(0, len(rows), (256,), generator=gen), :OBS]
        t = time.perf_counter()
        children, targets = brp(center, states, n, max_delta, eps=eps, generator=gen)
        times.append(time.perf_counter() - t)
        with torch.no_grad():
            a = center(states)
            hits += sum(abs(divergence(c(states), a).item() - d) <= eps for c, d in zip(children, targets))
        total += n
    return statistics.median(times), hits / total


def bench_throughput(rows, hidden, batch, n_updates, repeats, n=5, matmul="fp32"):
    """Learner updates per second of one generation's training: n learners, n_updates each, with
    eq. 8 against a center. Three configurations take turns, generation by generation, so a slow
    spell of the machine hits all alike. Returns {label: (median rate, median ratio to the first
    row in the same turn, median ratio to the row before it in the same turn, None for the first)}."""
    cores = os.cpu_count()
    buffer = ReplayBuffer(OBS, ACT, len(rows))
    buffer.extend(rows)

    def learners(k, members):
        torch.manual_seed(0)
        return [TD3(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden, n=members, batch_size=batch, matmul=matmul)
                for _ in range(k)]

    center = Actor(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden)
    targets = [(i + 0.5) / n for i in range(n)]
    configs = {"one learner, 1 thread": (1, [(learners(1, 1)[0], targets[:1])]),
               f"{n} separate learners, {cores} threads": (cores, list(zip(learners(n, 1), [[t] for t in targets]))),
               f"population of {n}, one batched learner, {cores} threads": (cores, [(learners(1, n)[0], targets)])}
    gen = torch.Generator().manual_seed(0)

    def generation(threads, jobs, k):
        plumbing.set_threads(threads)
        t = time.perf_counter()
        for learner, tg in jobs:
            learner.train(buffer, k, btt_loss(center, tg, 0.1, 1.0), gen)
        return sum(learner.n for learner, _ in jobs) * k / (time.perf_counter() - t)

    for threads, jobs in configs.values():
        generation(threads, jobs, 5)  # first allocations
    rates = {label: [] for label in configs}
    for _ in range(repeats):
        for label, (threads, jobs) in configs.items():
            rates[label].append(generation(threads, jobs, n_updates))
    def ratio(r, base):
        return statistics.median(x / y for x, y in zip(r, base))

    turns = list(rates.values())
    return {c: (statistics.median(r), ratio(r, turns[0]), ratio(r, turns[i - 1]) if i else None)
            for i, (c, r) in enumerate(rates.items())}


def bench_cuda(rows, hidden, batch, n_updates, repeats, n=5, matmul="fp32"):
    """On the GPU: the population's learner updates per second (as item 3), and microseconds per
    batch-1 actor forward (a roll-out step) on the GPU and on a CPU copy."""
    buffer = ReplayBuffer(OBS, ACT, len(rows), "cuda")
    buffer.extend(rows)
    torch.manual_seed(0)
    learner = TD3(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden, n=n, batch_size=batch, matmul=matmul, device="cuda")
    center = Actor(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden)
    loss = btt_loss(copy.deepcopy(center).cuda(), [(i + 0.5) / n for i in range(n)], 0.1, 1.0)
    gen = torch.Generator("cuda").manual_seed(0)
    learner.train(buffer, 20, loss, gen)  # train() ends by reading its losses: the GPU is done
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        learner.train(buffer, n_updates, loss, gen)
        rates.append(n * n_updates / (time.perf_counter() - t))
    forward = {}
    for device in ("cuda", "cpu"):
        actor, obs = copy.deepcopy(center).to(device), torch.zeros(OBS)
        with torch.no_grad():
            for k in range(1100):
                if k == 100:
                    t = time.perf_counter()
                actor(obs.to(device)).cpu()  # a roll-out needs the action on the host
        forward[device] = (time.perf_counter() - t) / 1000 * 1e6
    return statistics.median(rates), forward


def thread_counts(cores):
    """1, 2, 4, ... up to the core count, which is always the last."""
    counts = [2 ** k for k in range(cores.bit_length()) if 2 ** k < cores]
    return counts + [cores]


def population_learner(rows, hidden, batch, n, device="cpu", matmul="fp32"):
    """The generation's training of bench item 3: n members, eq. 8 against a center."""
    buffer = ReplayBuffer(OBS, ACT, len(rows), device)
    buffer.extend(rows)
    torch.manual_seed(0)
    learner = TD3(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden, n=n, batch_size=batch, matmul=matmul, device=device)
    center = Actor(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden).to(device)
    loss = btt_loss(center, [(i + 0.5) / n for i in range(n)], 0.1, 1.0)
    gen = torch.Generator(device).manual_seed(0)
    return lambda k: learner.train(buffer, k, loss, gen)  # train() ends by reading its losses


def lone_learner(rows, hidden, batch, matmul="fp32"):
    """td3_baseline.py's learner: one member, TD3's own actor loss, lr 3e-4, policy delay 2, one
    update per call as its loop makes them."""
    buffer = ReplayBuffer(OBS, ACT, len(rows))
    buffer.extend(rows)
    torch.manual_seed(0)
    learner = TD3(OBS, ACT, -np.ones(ACT), np.ones(ACT), hidden, lr=3e-4, policy_delay=2, batch_size=batch,
                  matmul=matmul)
    gen = torch.Generator().manual_seed(0)

    def train(k):
        for _ in range(k):
            learner.train(buffer, 1, generator=gen)
    return train


def bench_threads(train, n, n_updates, repeats):
    """--scaling: train(k)'s learner updates per second (n members each) at each thread count, the
    counts taking turns; {threads: (median rate, median ratio to 1 thread in the same turn)}."""
    counts = thread_counts(os.cpu_count())
    rates = {t: [] for t in counts}
    for threads in counts:
        plumbing.set_threads(threads)
        train(3)  # first allocations at this thread count
    for _ in range(repeats):
        for threads in counts:
            plumbing.set_threads(threads)
            t = time.perf_counter()
            train(n_updates)
            rates[threads].append(n * n_updates / (time.perf_counter() - t))
    return {t: (statistics.median(r), statistics.median(x / b for x, b in zip(r, rates[1]))) for t, r in rates.items()}


def side_by_side_worker(rows, hidden, batch, n_updates, n, matmul, barrier, results):
    plumbing.set_threads(1)
    train = population_learner(rows, hidden, batch, n, matmul=matmul)
    train(3)
    barrier.wait()
    t = time.perf_counter()
    train(n_updates)
    results.put(n * n_updates / (time.perf_counter() - t))


def bench_side_by_side(rows, hidden, batch, n_updates, n=5, matmul="fp32"):
    """--scaling: one 1-thread process per core, all training at once (runs side by side, as
    `sweep.py --parallel CORES --threads 1` does): their summed learner updates per second."""
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    cores = os.cpu_count()
    barrier, results = ctx.Barrier(cores), ctx.Queue()
    procs = [ctx.Process(target=side_by_side_worker, args=(rows, hidden, batch, n_updates, n, matmul, barrier, results))
             for _ in range(cores)]
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited: a Ctrl-C stops this process, which ends them
    try:
        for proc in procs:
            proc.start()
    finally:
        signal.signal(signal.SIGINT, handler)
    try:
        total = sum(results.get() for _ in procs)
    except BaseException:
        for proc in procs:
            proc.terminate()
        raise
    finally:
        for proc in procs:
            proc.join()
    return total


BRP_CENTERS = [os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", d) for d in (
    "halfcheetah-64-1m/HalfCheetah-v4__td3-ensemble__seed0", "walker2d-64-1m/Walker2d-v4__bel-no-brp__seed0",
    "halfcheetah-256-1m/HalfCheetah-v4__td3__seed0")]


def authors_divergence(actions_a, actions_b):
    """The authors' code's divergence: the mean over states of the per-state norm, over sqrt(N)."""
    return (actions_a - actions_b).norm(dim=-1).mean(-1) / actions_a.shape[-1] ** 0.5


def top_share(actions_a, actions_b, share=0.01):
    """The share of the squared action change carried by the `share` of states that change most."""
    per_state = ((actions_a - actions_b) ** 2).sum(-1).sort(descending=True).values
    return (per_state[:max(1, round(share * len(per_state)))].sum() / per_state.sum()).item()


def own_states(run_dir, actor, n, seed=0):
    """n states of the actor's own roll-outs with the runs' exploration noise (0.1), shuffled."""
    cfg = plumbing.load_config(run_dir)
    env, gen = plumbing.make_env(cfg["env"]), torch.Generator().manual_seed(seed)
    env.reset(seed=seed)
    rows = []
    while sum(len(r) for r in rows) < n:
        rows.append(plumbing.rollout(env, actor, 0.1, gen)[2])
    states = torch.cat(rows)[:, :cfg["obs_dim"]]
    return states[torch.randperm(len(states), generator=gen)[:n]]


def brp_steps(run_dirs, targets=(0.05, 0.1), draws=5, search=256, heldout=2000):
    """--brp: one perturbation of saved centers per step form, target and draw, with BRP's search
    on `search` states of the actor's own noisy roll-outs and the outcome measured on `heldout`
    others. Rows: the largest step, the share of ||step||^2 on the 1% least sensitive parameters,
    the divergence (eq. 7) on the search and the held-out states, and the share of the squared
    action change on the 1% of held-out states that change most; then eq. 7 against the authors'
    divergence as the search's metric, with the default step."""
    if search < 1:
        raise plumbing.UsageError(f"--brp-states must be at least 1, got {search}")
    plumbing.set_threads(1)
    centers = [(run_dir, *plumbing.load_center(run_dir)) for run_dir in run_dirs]  # bad folders fail before any output
    print(f"\nmachine: {plumbing.machine()['cpu']}; {search} search states and {heldout} held-out states of each actor's own "
          f"noisy roll-outs; mean (max) over {draws} draws per row\n")
    print("| actor | step | target | largest step | share on least sensitive 1% | d search | d held-out | "
          "top 1% held-out states |\n|---|---|---|---|---|---|---|---|")
    concentration = []
    for run_dir, cfg, actor in centers:
        states = own_states(run_dir, actor, search + heldout)
        s, h = states[:search], states[search:]
        sens = sensitivity(actor, s)
        with torch.no_grad():
            on_s, on_h = actor(s), actor(h)
        name = f"{os.path.basename(run_dir)} ({'-'.join(map(str, cfg['hidden']))}, max abs w " \
               f"{max(p.abs().max().item() for p in actor.parameters()):.3g})"
        for step in STEPS:
            for target in targets:
                rows, failed = [], 0
                for k in range(draws):
                    gen = torch.Generator().manual_seed(k)
                    try:
                        child = perturb(actor, s, target, sens, generator=gen, step=step)
                    except RuntimeError:
                        failed += 1
                        continue
                    with torch.no_grad():
                        c_s, c_h = child(s), child(h)
                    rows.append([*step_stats(actor, child, sens).values(), divergence(c_s, on_s).item(),
                                 divergence(c_h, on_h).item(), top_share(c_h, on_h)])
                if not rows:
                    print(f"| {name} | {step} | {target} | no draw reached the target | | | | |")
                    continue
                m, top = np.mean(rows, 0), np.max(rows, 0)
                cells = " | ".join(f"{a:.3g} ({b:.3g})" for a, b in zip(m, top))
                note = f" ({failed} of {draws} draws did not reach it)" if failed else ""
                print(f"| {name} | {step} | {target}{note} | {cells} |", flush=True)
        for metric in (divergence, authors_divergence):
            for target in targets:
                tops = []
                for k in range(draws):
                    try:
                        child = perturb(actor, s, target, sens, generator=torch.Generator().manual_seed(k), metric=metric)
                    except RuntimeError:
                        continue
                    with torch.no_grad():
                        c_s, c_h = child(s), child(h)
                    tops.append([top_share(c_s, on_s), top_share(c_h, on_h), divergence(c_h, on_h).item()])
                if tops:
                    concentration.append((name, metric, target, np.mean(tops, 0)))
    print("\nThe search's metric, default step: the share of the squared action change on the 1% of states that "
          "change most\n\n| actor | metric | target | top 1% search states | top 1% held-out states | "
          "d held-out (eq. 7) |\n|---|---|---|---|---|---|")
    for name, metric, target, (top_s, top_h, d_h) in concentration:
        label = "eq. 7" if metric is divergence else "authors' (mean of per-state norms)"
        print(f"| {name} | {label} | {target} | {top_s:.3f} | {top_h:.3f} | {d_h:.3g} |")


def scaling(quick, matmul="fp32"):
    """--scaling: how the population update (lambda = 5, batch 256, eq. 8) and TD3's lone learner
    scale with torch's threads at 256-256 and 64-64, against one 1-thread population per core side by
    side, with the learner's matmuls in `matmul`; the GPU rows (fp32) where CUDA exists."""
    plumbing.set_threads(1)
    rows, batch, cores = random_transitions(2000 if quick else 20000), 64 if quick else 256, os.cpu_count()
    sizes = [(64, 64)] if quick else [(256, 256), (64, 64)]
    print(f"\nmachine: {plumbing.machine()['cpu']}, {cores} cores, torch {torch.__version__}; population of 5, batch {batch}, "
          f"eq. 8, --matmul {matmul}; learner updates per second (ratio to 1 thread: in turns for the thread counts, "
          "to the 1-thread median for the side-by-side and GPU rows)\n")
    print("| size | configuration | updates/s | ratio to 1 thread |\n|---|---|---|---|")
    for hidden in sizes:
        k = 10 if quick else (60 if hidden[0] > 64 else 300)
        size = f"{hidden[0]}-{hidden[1]}"
        repeats = 1 if quick else 3
        rates = bench_threads(population_learner(rows, hidden, batch, 5, matmul=matmul), 5, k, repeats)
        for threads, (rate, ratio) in rates.items():
            print(f"| {size} | one run, {threads} thread{'s' * (threads > 1)} | {rate:.0f} | {ratio:.2f}x |", flush=True)
        for threads, (rate, ratio) in bench_threads(lone_learner(rows, hidden, batch, matmul), 1, 2 * k,
                                                    repeats).items():
            print(f"| {size} | TD3 alone (td3_baseline.py's one learner), {threads} thread{'s' * (threads > 1)} | "
                  f"{rate:.0f} | {ratio:.2f}x |", flush=True)
        total = bench_side_by_side(rows, hidden, batch, k, matmul=matmul)
        print(f"| {size} | {cores} runs side by side, 1 thread each (summed) | {total:.0f} | "
              f"{total / rates[1][0]:.2f}x |", flush=True)
        if torch.cuda.is_available():
            rate, forward = bench_cuda(rows, hidden, batch, k, repeats=3)
            gpu = torch.cuda.get_device_name()
            print(f"| {size} | one run on {gpu}, fp32 | {rate:.0f} | {rate / rates[1][0]:.2f}x |")
            print(f"| {size} | roll-out step, batch-1 actor forward: {gpu} / CPU copy | {forward['cuda']:.0f} us / "
                  f"{forward['cpu']:.0f} us | |")
            print(f"| {size} | expected 1M-step BEL run on {gpu} (updates only) | "
                  f"{5 * (1_000_000 - 10_000) / rate / 3600:.1f} h | |", flush=True)
    if not torch.cuda.is_available():
        print("\nno CUDA device: the GPU rows (population throughput, roll-out forward, 1M-step time) need one")


def precision(quick, n=5):
    """--precision: the population update (lambda = 5, batch 256, eq. 8) with --matmul fp32 and bf16
    taking turns, at 256-256 and 64-64, at 1 and 2 threads (and all cores, where there are more)."""
    rows, batch, cores = random_transitions(2000 if quick else 20000), 64 if quick else 256, os.cpu_count()
    sizes = [(64, 64)] if quick else [(256, 256), (64, 64)]
    effect = "bf16 matrix units" if plumbing.cpu_bf16() else \
        "no bf16 matrix units on this CPU: --matmul bf16 rounds as elsewhere, without their speed"
    print(f"\nmachine: {plumbing.machine()['cpu']}, {cores} cores, torch {torch.__version__}; {effect}; population of {n}, batch "
          f"{batch}, eq. 8; learner updates per second, median of {1 if quick else 5} turns\n")
    print("| size | threads | fp32 | bf16 | bf16 / fp32 |\n|---|---|---|---|---|")
    for hidden in sizes:
        trains = {m: population_learner(rows, hidden, batch, n, matmul=m) for m in MATMULS}
        k = 10 if quick else (60 if hidden[0] > 64 else 300)
        for threads in sorted({1, min(2, cores), cores}):
            plumbing.set_threads(threads)
            for train in trains.values():
                train(3)  # first allocations at this thread count and precision
            rates = {m: [] for m in MATMULS}
            for _ in range(1 if quick else 5):
                for m, train in trains.items():
                    t = time.perf_counter()
                    train(k)
                    rates[m].append(n * k / (time.perf_counter() - t))
            ratio = statistics.median(b / f for f, b in zip(rates["fp32"], rates["bf16"]))
            print(f"| {hidden[0]}-{hidden[1]} | {threads} | {statistics.median(rates['fp32']):.0f} | "
                  f"{statistics.median(rates['bf16']):.0f} | {ratio:.2f}x |", flush=True)


def bench_run(argv):
    """A short BEL run: (wall seconds, seconds in gradient updates) from its last eval.csv row."""
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        run_dir = bel.train(bel.parse_args(argv + ["--out", out]))
        wall = time.perf_counter() - t
        with open(os.path.join(run_dir, "eval.csv")) as f:
            last = list(csv.DictReader(f))[-1]
    return wall, float(last["update_time"])


# What each mode reads besides its own flag (the table: no mode flag); anything else would be ignored.
MODE_OPTIONS = {"--precision": {"--quick"}, "--scaling": {"--quick", "--matmul"}, "--brp": {"--brp-states"},
                None: {"--quick", "--matmul"}}


def parse_args(argv):
    p = plumbing.parser("bench.py", __doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes and few repeats, in seconds")
    p.add_argument("--scaling", action="store_true", help="only the thread scaling of the population update")
    p.add_argument("--brp", nargs="*", metavar="RUN_DIR",
                   help="only eq. 6's step forms on the center.pt of these runs (default: the three of results/README.md)")
    p.add_argument("--brp-states", type=int, default=256, help="with --brp: the states BRP searches on")
    p.add_argument("--precision", action="store_true", help="only the population update in fp32 against --matmul bf16")
    p.add_argument("--matmul", choices=MATMULS, default="fp32",
                   help="the learner's matmuls in items 3-5 and --scaling (item 1 compares fp32 with the fp32 reference)")
    args = p.parse_args(argv)
    given = {a.split("=")[0] for a in argv if a.startswith("--")}
    modes = [m for m in MODE_OPTIONS if m in given]
    if len(modes) > 1:
        raise plumbing.UsageError(f"{' and '.join(modes)}: give one mode at a time")
    mode = modes[0] if modes else None
    ignored = given - MODE_OPTIONS[mode] - {mode}
    if ignored:
        raise plumbing.UsageError(f"{', '.join(sorted(ignored))} does nothing {'with ' + mode if mode else 'for the table'}; "
                                  "drop it (see python bench.py --help)")
    real = [os.path.realpath(path) for path in args.brp or []]
    twice = [path for k, path in enumerate(args.brp or []) if real[k] in real[:k]]
    if twice:
        raise plumbing.UsageError(f"--brp: {twice[0]} is given twice; each run counts once")
    return args


def bench(args):
    """The mode asked for, or the table of items 1-5."""
    quick, matmul = args.quick, args.matmul
    if args.precision:
        plumbing.set_threads(1)
        return precision(quick)
    if args.scaling:
        return scaling(quick, matmul)
    if args.brp is not None:
        return brp_steps(args.brp or BRP_CENTERS, (0.05, 0.1), 5, args.brp_states)
    plumbing.set_threads(1)  # as bel.py does: subnormals flushed to zero before torch starts its threads
    hidden, batch = ((64, 64), 64) if quick else ((256, 256), 256)
    sizes = [(64, 64)] if quick else [(256, 256), (64, 64)]
    run_argv = (["--hidden", "64,64", "--batch-size", "64", "--total-steps", "1500", "--warmup-steps", "1000",
                 "--max-episode-steps", "100", "--eval-every", "1000", "--eval-episodes", "2"] if quick else
                ["--total-steps", "15000", "--warmup-steps", "10000", "--eval-every", "10000"]) + ["--matmul", matmul]
    rows = random_transitions(2000 if quick else 20000)
    cores = os.cpu_count()

    t_ours, t_ref = bench_update(rows, hidden, batch, block=10 if quick else 50, repeats=3 if quick else 10)
    t_brp, within = bench_brp(rows, (256, 256), repeats=3 if quick else 20)
    k, repeats = (20, 1) if quick else (300, 7)
    thr = {size: bench_throughput(rows, size, batch, k, repeats, matmul=matmul) for size in sizes}
    cuda = bench_cuda(rows, hidden, batch, k, repeats, matmul=matmul) if torch.cuda.is_available() else None
    wall, in_updates = quiet(bench_run, run_argv) if quick else bench_run(run_argv)
    outside = 1 - in_updates / wall
    outside_per_step = (wall - in_updates) / int(run_argv[run_argv.index("--total-steps") + 1])
    n_updates_1m = 5 * (1_000_000 - 10_000)

    def hours(rate):  # the updates at this rate, plus the time outside them per env step, measured here
        return (n_updates_1m / rate + outside_per_step * 1_000_000) / 3600

    size = f"{hidden[0]}-{hidden[1]}, batch {batch}"
    print(f"\nmachine: {platform.processor() or platform.machine()}, {plumbing.machine()['cpu']}, {cores} cores, "
          f"torch {torch.__version__}; {'--quick' if quick else 'full'} settings: {size}; --matmul {matmul}\n")
    print("| measure | value | target |\n|---|---|---|")
    print(f"| 1. TD3 update, one thread ({size}): ours / reference | {1e3 * t_ours:.2f} ms / {1e3 * t_ref:.2f} ms"
          f" = **{t_ours / t_ref:.2f}** | <= 0.9 |")
    print(f"| 2. BRP, 5 offspring, 256-256, 256 states: median time; within eps | {t_brp:.3f} s; "
          f"{100 * within:.0f}% | <= 0.2 s; 100% |")
    for (h1, h2), table in thr.items():
        for label, (rate, ratio, to_previous) in table.items():
            value, target = f"{rate:.0f} updates/s ({ratio:.2f}x)", ""
            if label.startswith("population"):
                value = f"{rate:.0f} updates/s ({ratio:.2f}x; {to_previous:.2f}x the separate row)"
                target = ">= 3.0x" if (h1, h2) == (64, 64) else ">= 1.2x the separate row; aim 2.0x"
            print(f"| 3. training throughput, {h1}-{h2}, {label} | {value} | {target} |")
    population = thr[hidden][next(label for label in thr[hidden] if label.startswith("population"))][0]
    if cuda:
        rate, forward = cuda
        gpu = torch.cuda.get_device_name()
        print(f"| 3. training throughput, {size}, population of 5 on {gpu} | {rate:.0f} updates/s | |")
        print(f"| roll-out step: batch-1 actor forward, {gpu} / CPU copy | {forward['cuda']:.0f} us / "
              f"{forward['cpu']:.0f} us | |")
    print(f"| 4. share of wall time outside updates, `bel.py {' '.join(run_argv)}` | {100 * outside:.1f}% "
          f"({wall:.0f} s wall) | <= 10% |")
    print(f"| 5. expected 1M-step run at {size} ({n_updates_1m / 1e6:.2f}M updates at the population row) |"
          f" {hours(population):.1f} h | |")
    if cuda:
        print(f"| 5. expected 1M-step run at {size} on {torch.cuda.get_device_name()} | {60 * hours(cuda[0]):.0f} min | |")


def main(argv=None):
    args = plumbing.cli("bench.py", parse_args, sys.argv[1:] if argv is None else argv)
    plumbing.quiet_known_warnings()
    plumbing.cli("bench.py", bench, args, resume="the rows printed so far were measured in full")


def quiet(fn, *a):
    """Runs fn with stdout silenced (the --quick run's progress lines)."""
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        return fn(*a)


if __name__ == "__main__":
    main()
