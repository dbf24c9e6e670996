"""BEL, Behavior-aware Evolutionary Learning (Chen & He, CoRL 2022): the generational loop.

Section 4.1 and Figure 1, with the loop structure of the authors' code:

    warm-up   uniformly random actions into one replay buffer shared by all offspring
    repeat
      train     every offspring's TD3 learner (persistent twin critics), eq. 8 once a center exists
      roll out  one noisy episode per offspring into the buffer; its return is its fitness
      tell      once enough gradient steps are done: recombine by fitness rank -> new center
      ask       BRP (Algorithm 1) -> new offspring actors, and new BTT targets

    python bel.py --env HalfCheetah-v4
"""
import argparse
import copy
import csv
import json
import os
import platform
import signal
import sys
import time
from multiprocessing import connection as mp_connection

import gymnasium as gym
import numpy as np
import torch
from torch.nn.utils import parameters_to_vector, vector_to_parameters

import delayed_env  # noqa: F401  (registers DelayedHalfCheetah-v4/-v5)
from brp import brp, stratified_targets
from recombine import distill, recombine
from td3 import TD3, Actor, ReplayBuffer, transition_rows


class UsageError(Exception):
    """Bad input: reported as one line, exit code 2."""


def positive_ints(text):
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--hidden takes comma-separated layer sizes such as 256,256, got {text!r}")
    return sizes


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.error = lambda message: _usage_exit(message)
    p.add_argument("--env", default="HalfCheetah-v4", help="gymnasium env id with a bounded Box action space")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--total-steps", type=int, default=1_000_000, help="env steps of all offspring, warm-up included")
    p.add_argument("--n-offspring", type=int, default=5, help="population size lambda")
    p.add_argument("--brp-max-delta", type=float, default=0.1, help="Delta_max of BRP targets (0: no BRP)")
    p.add_argument("--btt-max-delta", type=float, default=1.0, help="Delta_max of BTT targets")
    p.add_argument("--alpha", type=float, default=1.0, help="weight of the BTT term in eq. 8 (0: no BTT)")
    p.add_argument("--sigma", type=float, default=0.1, help="sigma_BTT of eq. 8")
    p.add_argument("--recombine", choices=["linear", "distill"], default="linear")
    p.add_argument("--warmup-steps", type=int, default=10_000, help="uniformly random steps before training")
    p.add_argument("--eval-every", type=int, default=10_000, help="evaluate the center every this many env steps")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", type=positive_ints, default=(256, 256), help="actor and critic layer sizes")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, actor and critics")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005, help="polyak rate of the target networks")
    p.add_argument("--expl-noise", type=float, default=0.1, help="exploration noise std, in half action ranges")
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--brp-states", type=int, default=256, help="buffer states on which BRP measures divergence")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    p.add_argument("--workers", type=int, default=0, help="processes that train the offspring (0: all in this one; at most lambda)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per process (default: cores / workers; 1 is reproducible)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--out", default="runs", help="folder for run directories")
    args = p.parse_args(argv)
    for name in ("n_offspring", "total_steps", "warmup_steps", "eval_every", "eval_episodes", "batch_size",
                 "buffer_size", "brp_states"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    for name in ("brp_max_delta", "btt_max_delta", "alpha", "expl_noise"):
        if not getattr(args, name) >= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("sigma", "lr"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name} must be > 0, got {getattr(args, name)}")
    if args.workers < 0:
        raise UsageError(f"--workers must be >= 0 (0 trains in this process), got {args.workers}")
    if args.workers > 0 and args.device != "cpu":
        raise UsageError("--workers runs on the CPU; use --workers 0 with --device cuda")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        raise UsageError(f"--max-episode-steps must be at least 1, got {args.max_episode_steps}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    return args


def _usage_exit(message):
    raise UsageError(f"{message} (see python bel.py --help)")


def make_env(env_id, max_episode_steps=None):
    """gymnasium.make, with one clear error for an unknown env or an action space BEL can't use."""
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise UsageError(f"cannot make env {env_id!r}: {e} (try --env HalfCheetah-v4)") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise UsageError(f"env {env_id!r} has a {type(space).__name__} action space; BEL needs a bounded Box")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise UsageError(f"env {env_id!r} has an unbounded Box action space; BEL needs finite action bounds")
    if env.spec is None or env.spec.max_episode_steps is None:
        raise UsageError(f"env {env_id!r} has no time limit; give one with --max-episode-steps")
    return env


def rollout(env, actor, noise_std=0.0, generator=None):
    """One episode of `actor`, with Gaussian noise of std noise_std * half range clipped to the bounds.

    Returns (episode return, length, transitions as ReplayBuffer rows).
    """
    low, high = actor.offset - actor.scale, actor.offset + actor.scale
    obs, _ = env.reset()
    steps, episode_return, done = [], 0.0, False
    while not done:
        with torch.no_grad():
            action = actor(torch.as_tensor(obs, dtype=torch.float32, device=low.device))
            if noise_std > 0:
                noise = torch.randn(action.shape, generator=generator).to(low.device)
                action = torch.clamp(action + noise_std * actor.scale * noise, low, high)
        action = action.cpu().numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        steps.append((obs, action, reward, next_obs, terminated))
        episode_return += float(reward)
        obs, done = next_obs, terminated or truncated
    return episode_return, len(steps), transition_rows(*zip(*steps))


def evaluate(env, actor, episodes):
    returns = [rollout(env, actor)[0] for _ in range(episodes)]
    return float(np.mean(returns)), float(np.std(returns))


def stream_seeds(seed, n_offspring):
    """Independent 32-bit seeds from one run seed: 4 per offspring (init, minibatches and target
    noise, exploration noise, env resets), then 4 for the main process (center init, warm-up env,
    evaluation env, warm-up actions / BRP / BTT targets)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(4 * n_offspring + 4)]


def make_learner(args, obs_dim, act_dim, space):
    return TD3(obs_dim, act_dim, space.low, space.high, args.hidden, lr=args.lr, gamma=args.gamma,
               tau=args.tau, batch_size=args.batch_size, alpha=args.alpha, sigma=args.sigma, device=args.device)


class Offspring:
    """What offspring i keeps for the whole run, wherever it runs: its TD3 learner (critics
    included), its env and its own random streams, all made from the run seed alone."""

    def __init__(self, args, i):
        init_seed, train_seed, noise_seed, env_seed = stream_seeds(args.seed, args.n_offspring)[4 * i:4 * i + 4]
        self.index = i
        self.env = make_env(args.env, args.max_episode_steps)
        self.env.reset(seed=env_seed)
        space = self.env.action_space
        torch.manual_seed(init_seed)
        self.learner = make_learner(args, self.env.observation_space.shape[0], space.shape[0], space)
        self.train_gen = torch.Generator(args.device).manual_seed(train_seed)
        self.noise_gen = torch.Generator().manual_seed(noise_seed)
        self.expl_noise = args.expl_noise

    def step(self, buffer, job):
        """One iteration of this offspring: take its new actor if any, train, roll out one episode.

        job: {"actor": flat parameters of a new actor or None, "center": the center's or None,
        "btt_target": float or None, "n_updates": int}. Returns its fitness, episode length,
        transitions, trained actor parameters and loss statistics.
        """
        learner = self.learner
        if job["actor"] is not None:
            learner.set_actor(vector_to_module(job["actor"], learner.actor))
        center = None if job["center"] is None else vector_to_module(job["center"], learner.actor)
        t = time.perf_counter()
        stats = learner.train(buffer, job["n_updates"], center, job["btt_target"], self.train_gen)
        stats["train_seconds"] = time.perf_counter() - t
        ret, length, rows = rollout(self.env, learner.actor, self.expl_noise, self.noise_gen)
        actor = parameters_to_vector(learner.actor.parameters()).detach().clone()
        return {"return": ret, "length": length, "rows": rows, "actor": actor, "stats": stats}


def vector_to_module(vector, like):
    module = copy.deepcopy(like)
    vector_to_parameters(vector.to(next(like.parameters()).device), module.parameters())
    return module


def make_run_dir(out, env_id, seed):
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for k in range(100):
        path = os.path.join(out, f"{env_id}__bel__seed{seed}__{stamp}" + (f"-{k}" if k else ""))
        try:
            os.makedirs(path)
            return path
        except FileExistsError:
            continue
    raise UsageError(f"could not create a new run folder in {out!r}")


def save_atomic(obj, path):
    """torch.save to a temporary file, then rename: a reader never sees half a file."""
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def versions():
    import mujoco
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__}


def format_time(seconds):
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


class WorkerError(Exception):
    """A worker process failed; the message names the offspring and the cause."""


def worker_main(args, indices, buffer, conn, threads):
    """A worker process: keeps offspring `indices` for the whole run and steps them on request."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    torch.set_num_threads(threads)
    offspring = {i: Offspring(args, i) for i in indices}
    while True:
        try:
            message = conn.recv()
        except (EOFError, KeyboardInterrupt):
            return  # the main process is gone
        if message is None:
            return
        buffer.size, jobs = message
        results = {}
        for i, job in jobs.items():
            try:
                results[i] = offspring[i].step(buffer, job)
            except Exception as e:
                conn.send(("error", f"offspring {i} failed in its worker: {type(e).__name__}: {e}"))
                return
        conn.send(("ok", results))


class WorkerPool:
    """--workers N: offspring i lives in worker i % N for the whole run. The replay buffer is in
    shared memory, so workers sample it in place; the main process alone writes to it."""

    def __init__(self, args, n_workers, buffer, threads):
        ctx = torch.multiprocessing.get_context("spawn")
        buffer.data.share_memory_()
        self.buffer, self.workers = buffer, []
        for w in range(n_workers):
            indices = list(range(w, args.n_offspring, n_workers))
            conn, child_conn = ctx.Pipe()
            proc = ctx.Process(target=worker_main, args=(args, indices, buffer, child_conn, threads), daemon=True)
            proc.start()
            child_conn.close()
            self.workers.append((proc, conn, indices))

    def step(self, jobs):
        """Offspring.step for every job, in the workers; results in offspring order."""
        for proc, conn, indices in self.workers:
            conn.send((self.buffer.size, {i: jobs[i] for i in indices}))
        results, waiting = {}, {conn: (proc, indices) for proc, conn, indices in self.workers}
        while waiting:
            ready = mp_connection.wait(list(waiting) + [proc.sentinel for proc, _ in waiting.values()])
            for conn, (proc, indices) in list(waiting.items()):
                if conn in ready:
                    try:
                        status, payload = conn.recv()
                    except (EOFError, OSError):
                        status, payload = "error", None
                    if status == "ok":
                        results.update(payload)
                        del waiting[conn]
                        continue
                    raise WorkerError(payload or self.death(proc, indices))
                if proc.sentinel in ready:
                    raise WorkerError(self.death(proc, indices))
        return [results[i] for i in range(len(jobs))]

    @staticmethod
    def death(proc, indices):
        proc.join(1)
        code = proc.exitcode
        cause = f"killed by {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
        return f"the worker of offspring {', '.join(map(str, indices))} died ({cause})"

    def close(self):
        for proc, conn, _ in self.workers:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc, _, _ in self.workers:
            proc.join(2)
            if proc.is_alive():
                proc.kill()
                proc.join()


def run(args):
    """Runs BEL as `args` say; returns the run folder."""
    n = args.n_offspring
    n_workers = min(args.workers, n)
    threads = args.threads or max(1, (os.cpu_count() or 1) // max(n_workers, 1))
    torch.set_num_threads(threads)
    seeds = stream_seeds(args.seed, n)[4 * n:]
    warmup_env, eval_env = make_env(args.env, args.max_episode_steps), make_env(args.env, args.max_episode_steps)
    warmup_env.reset(seed=seeds[1])
    eval_env.reset(seed=seeds[2])
    main_gen = torch.Generator().manual_seed(seeds[3])  # warm-up actions, BRP, BTT targets, distillation
    space = eval_env.action_space
    obs_dim, act_dim = eval_env.observation_space.shape[0], space.shape[0]
    episode_limit = eval_env.spec.max_episode_steps
    buffer = ReplayBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_steps), args.device)
    # Generation 0: independent random actors and no BTT; until the first tell the center is a random actor.
    torch.manual_seed(seeds[0])
    center = Actor(obs_dim, act_dim, space.low, space.high, args.hidden).to(args.device)
    offspring, btt_targets = [None] * n, [None] * n

    run_dir = make_run_dir(args.out, args.env, args.seed)
    config = dict(vars(args), obs_dim=obs_dim, act_dim=act_dim, action_low=space.low.tolist(),
                  action_high=space.high.tolist(), episode_limit=episode_limit, threads=threads,
                  versions=versions())
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    eval_file = open(os.path.join(run_dir, "eval.csv"), "w", newline="")
    eval_csv = csv.writer(eval_file)
    eval_csv.writerow(["steps", "generation", "updates", "wall_time", "update_time", "return_mean", "return_std"])
    eval_file.flush()
    where = f"{n_workers} worker processes x {threads} threads" if n_workers else f"one process, {threads} threads"
    print(f"BEL on {args.env}, lambda={n}, {args.total_steps} env steps, {where} -> {run_dir}", flush=True)

    start = time.time()
    env_steps, generation, updates, next_eval, last_eval = 0, 0, 0, args.eval_every, float("nan")
    update_time = 0.0  # wall seconds of gradient updates: per iteration, the busiest process's

    def maybe_evaluate(force=False):
        nonlocal next_eval, last_eval
        if env_steps < next_eval and not force:
            return
        mean, std = evaluate(eval_env, center, args.eval_episodes)
        last_eval = mean
        eval_csv.writerow([env_steps, generation, updates, f"{time.time() - start:.2f}", f"{update_time:.2f}",
                           f"{mean:.6f}", f"{std:.6f}"])
        eval_file.flush()
        save_atomic(center.state_dict(), os.path.join(run_dir, "center.pt"))
        next_eval = (env_steps // args.eval_every + 1) * args.eval_every

    # Warm-up: uniformly random actions into the shared buffer.
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    lengths, obs, steps = [], warmup_env.reset()[0], []
    while env_steps < min(args.warmup_steps, args.total_steps):
        action = (low + (high - low) * torch.rand(act_dim, generator=main_gen)).numpy()
        next_obs, reward, terminated, truncated, _ = warmup_env.step(action)
        steps.append((obs, action, reward, next_obs, terminated))
        env_steps += 1
        obs = next_obs
        if terminated or truncated:
            lengths.append(len(steps) - sum(lengths))
            obs = warmup_env.reset()[0]
    buffer.extend(transition_rows(*zip(*steps)))
    lengths = lengths or [len(steps)]
    maybe_evaluate(force=env_steps >= args.total_steps)

    # The offspring live here (--workers 0) or in worker processes; either way each one runs Offspring.step.
    pool = WorkerPool(args, n_workers, buffer, threads) if n_workers else None
    local = None if pool else [Offspring(args, i) for i in range(n)]
    train_start, train_start_steps, since_tell = time.time(), env_steps, 0
    try:
        while env_steps < args.total_steps:
            # Train, then roll out: every learner takes one gradient step per env step of the whole
            # population (as the authors do), then runs one noisy episode whose return is its fitness.
            n_updates = round(np.mean(lengths) * n)
            center_vec = parameters_to_vector(center.parameters()).detach() if generation > 0 else None
            jobs = [{"actor": offspring[i], "center": center_vec, "btt_target": btt_targets[i],
                     "n_updates": n_updates} for i in range(n)]
            results = pool.step(jobs) if pool else [o.step(buffer, job) for o, job in zip(local, jobs)]
            for r in results:
                buffer.extend(r["rows"])
            procs = max(n_workers, 1)
            update_time += max(sum(r["stats"]["train_seconds"] for r in results[w::procs]) for w in range(procs))
            returns, lengths = [r["return"] for r in results], [r["length"] for r in results]
            env_steps += sum(lengths)
            updates += n_updates
            since_tell += n_updates
            offspring = [None] * n

            # Tell, then ask: a new generation once lambda full episodes' worth of updates is done.
            if since_tell >= n * episode_limit:
                actors = [vector_to_module(r["actor"], center) for r in results]
                if args.recombine == "linear":
                    center = recombine(actors, returns)
                else:
                    center = distill(center, actors, returns, buffer.sample(10_000, main_gen)[0], generator=main_gen)
                states = buffer.sample(args.brp_states, main_gen)[0]
                children, _ = brp(center, states, n, args.brp_max_delta, generator=main_gen)
                offspring = [parameters_to_vector(c.parameters()).detach() for c in children]
                btt_targets = stratified_targets(n, args.btt_max_delta, main_gen)
                generation += 1
                since_tell = 0

            maybe_evaluate(force=env_steps >= args.total_steps)
            rate = (env_steps - train_start_steps) / max(time.time() - train_start, 1e-9)
            print(f"steps {env_steps}/{args.total_steps} ({min(100, 100 * env_steps / args.total_steps):5.1f}%) | "
                  f"gen {generation} | best fitness {max(returns):.1f} | eval {last_eval:.1f} | "
                  f"{rate:.1f} steps/s | ETA {format_time(max(args.total_steps - env_steps, 0) / rate)}", flush=True)
    finally:
        if pool:
            pool.close()
        eval_file.close()
    print(f"done in {format_time(time.time() - start)}: {run_dir}", flush=True)
    return run_dir


def main(argv=None):
    try:
        run(parse_args(argv))
    except UsageError as e:
        print(f"bel.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    except WorkerError as e:
        print(f"bel.py: error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("bel.py: interrupted; every file written so far is complete", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
