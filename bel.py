"""BEL, Behavior-aware Evolutionary Learning (Chen & He, CoRL 2022): the generational loop.

Section 4.1 and Figure 1, with the loop structure of the authors' code:

    warm-up   uniformly random actions into one replay buffer shared by all offspring
    repeat
      train     every offspring's TD3 learner (persistent twin critics), eq. 8 once a center exists;
                the lambda learners are one batched program (td3.TD3 with n = lambda)
      roll out  one noisy episode per offspring into the buffer; its return is its fitness
      tell      once enough gradient steps are done: recombine by fitness rank -> new center
      ask       BRP (Algorithm 1) -> new offspring actors, and new BTT targets

    python bel.py --env HalfCheetah-v4                 train (writes runs/<env>__bel__seed0__<time>/)
    python bel.py --resume RUN_DIR                     continue a run from its last checkpoint
    python bel.py --play RUN_DIR [--episodes N]        returns of its center policy
"""
import argparse
import copy
import csv
import json
import math
import collections
import os
import platform
import shutil
import signal
import sys
import time
import warnings
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch

import delayed_env  # noqa: F401  (registers DelayedHalfCheetah-v4/-v5)
from brp import brp, divergence, stratified_targets
from btt import btt_loss
from recombine import distill, recombine
from td3 import TD3, Actor, ReplayBuffer, transition_rows


class UsageError(Exception):
    """Bad input: reported as one line, exit code 2."""


class RunError(Exception):
    """The run cannot go on (a worker died, a value became NaN): one line, exit code 1."""


def positive_ints(text):
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--hidden takes comma-separated layer sizes such as 256,256, got {text!r}")
    return sizes


def build_parser():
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
    p.add_argument("--ensemble", action="store_true",
                   help="TD3-Ensemble baseline: the same learners and buffer, no BRP, BTT or recombination")
    p.add_argument("--warmup-steps", type=int, default=10_000, help="uniformly random steps before training")
    p.add_argument("--eval-every", type=int, default=10_000, help="evaluate the center every this many env steps")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", type=positive_ints, default=(256, 256), help="actor and critic layer sizes")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, actor and critics")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005, help="polyak rate of the target networks")
    p.add_argument("--expl-noise", type=float, default=0.1,
                   help="exploration noise std in action units, as the authors' (not scaled by the action range)")
    p.add_argument("--policy-noise", type=float, default=0.2, help="TD3 target-policy noise std, in action units")
    p.add_argument("--noise-clip", type=float, default=0.5, help="its clip, in action units")
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--brp-states", type=int, default=256, help="buffer states on which BRP measures divergence")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--out", default="runs", help="folder for run directories")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue RUN_DIR from its last checkpoint, with its config")
    p.add_argument("--play", metavar="RUN_DIR", help="run RUN_DIR's center policy without noise and print its returns")
    p.add_argument("--episodes", type=int, default=10, help="episodes for --play")
    p.add_argument("--video", metavar="FILE", help="with --play: write a video of the first episode (.gif, or .mp4 with imageio-ffmpeg)")
    return p


# With --resume the run's own config.json decides everything but where and how fast it runs.
RESUME_OPTIONS = {"--resume", "--threads"}


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.resume:
        extra = sorted({a.split("=")[0] for a in argv if a.startswith("--")} - RESUME_OPTIONS)
        if extra:
            raise UsageError(f"--resume takes its settings from RUN_DIR/config.json; drop {', '.join(extra)}")
        cfg = load_config(args.resume)
        given = {a.split("=")[0] for a in argv if a.startswith("--")}
        keep = {"resume": args.resume, **({"threads": args.threads} if "--threads" in given else {})}
        args = build_parser().parse_args([])
        vars(args).update({k: v for k, v in cfg.items() if k in vars(args)})
        vars(args).update(keep)
        args.hidden = tuple(args.hidden)
    for name in ("n_offspring", "total_steps", "warmup_steps", "eval_every", "eval_episodes", "batch_size",
                 "buffer_size", "brp_states", "episodes"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    for name in ("brp_max_delta", "btt_max_delta", "alpha", "expl_noise", "policy_noise", "noise_clip"):
        if not getattr(args, name) >= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("sigma", "lr"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name} must be > 0, got {getattr(args, name)}")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        raise UsageError(f"--max-episode-steps must be at least 1, got {args.max_episode_steps}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    if args.video and not args.play:
        raise UsageError("--video goes with --play RUN_DIR")
    return args


def _usage_exit(message):
    raise UsageError(f"{message} (see python bel.py --help)")


def load_config(run_dir):
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise UsageError(f"{run_dir} is not a run folder with a readable config.json ({e})") from None


def make_env(env_id, max_episode_steps=None, **kwargs):
    """gymnasium.make, with one clear error for an unknown env or an action space BEL can't use."""
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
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


def random_action(space, generator):
    """Uniform in the action bounds (the warm-up, TD3's random start steps)."""
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    return low + (high - low) * torch.rand(low.shape, generator=generator)


def noisy_action(action, std, space, generator):
    """action + N(0, std^2) per dimension (std in action units), clipped to the bounds."""
    noise = torch.randn(action.shape, generator=generator)
    return torch.clamp(action + std * noise, torch.as_tensor(space.low), torch.as_tensor(space.high))


def rollout(env, actor, noise_std=0.0, generator=None, frames=None):
    """One episode of `actor` (on the CPU), with exploration noise of std noise_std in action units.

    Returns (episode return, length, transitions as ReplayBuffer rows).
    """
    obs, _ = env.reset()
    steps, episode_return, done = [], 0.0, False
    while not done:
        with torch.no_grad():
            action = actor(torch.as_tensor(obs, dtype=torch.float32))
        if noise_std > 0:
            action = noisy_action(action, noise_std, env.action_space, generator)
        action = action.numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        if frames is not None:
            frames.append(env.render())
        steps.append((obs, action, reward, next_obs, terminated))
        episode_return += float(reward)
        obs, done = next_obs, terminated or truncated
    return episode_return, len(steps), transition_rows(*zip(*steps))


def evaluate(env, actor, episodes):
    returns = [rollout(env, actor)[0] for _ in range(episodes)]
    return float(np.mean(returns)), float(np.std(returns))


def stream_seeds(seed, n_offspring):
    """Independent 32-bit seeds from one run seed: 2 per offspring (exploration noise, env resets),
    then 5 more (network init, minibatches and target noise, warm-up env, evaluation env, and the
    main stream: warm-up actions, BRP, BTT targets, distillation)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(2 * n_offspring + 5)]


def env_rng(env):
    return env.unwrapped.np_random.bit_generator


def set_threads(threads):
    """This process's torch threads, with subnormal floats flushed to zero. Adam's moments of units
    that get no gradient decay through the subnormal range, where each CPU operation on them is
    many times slower: on bench.py's data a TD3 update slowed by 12% over 4k updates without the
    flush. Only threads started after the flush inherit it, so call this before any parallel op."""
    torch.set_flush_denormal(True)
    torch.set_num_threads(threads)


def make_run_dir(out, env_id, algo, seed):
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for k in range(100):
        path = os.path.join(out, f"{env_id}__{algo}__seed{seed}__{stamp}" + (f"-{k}" if k else ""))
        try:
            os.makedirs(path)
            return path
        except FileExistsError:
            continue
        except OSError as e:
            raise UsageError(f"cannot create a run folder in --out {out!r} ({e.strerror}); give another --out") from None
    raise UsageError(f"could not create a new run folder in {out!r}")


def write_error(path, e):
    """A failed write (a full disk, say) as one line: the file, the cause, the free space there."""
    try:
        free = f"{shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free / 2**20:.0f} MiB free there"
    except OSError:
        free = "free space unknown"
    cause = e.strerror if isinstance(e, OSError) and e.strerror else f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    run_dir = os.path.dirname(path)
    then = (f"the last good checkpoint stays: free some space, then python bel.py --resume {run_dir}"
            if os.path.exists(os.path.join(run_dir, "checkpoint.pt")) else "the files written before it are complete")
    return RunError(f"cannot write {path} ({cause}; {free}); {then}")


def save_atomic(obj, path):
    """torch.save to a temporary file, then rename: a reader never sees half a file. A failed
    write removes its temporary file and leaves the previous file as it was."""
    tmp = path + ".tmp"
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, Exception):
            raise write_error(path, e) from None
        raise


def versions():
    import mujoco
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__}


def write_config(run_dir, args, algo, env, **extra):
    space = env.action_space
    config = dict(vars(args), algo=algo, obs_dim=env.observation_space.shape[0], act_dim=space.shape[0],
                  action_low=space.low.tolist(), action_high=space.high.tolist(),
                  episode_limit=env.spec.max_episode_steps, versions=versions(), **extra)
    config.pop("resume", None)
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path, "w") as f:
            json.dump(config, f, indent=2)
    except OSError as e:
        raise write_error(path, e) from None


class CsvLog:
    """A CSV file with one flushed row per call. On resume, rows that `keep` rejects (written after
    the checkpoint) are dropped, so the finished file equals that of a run done in one go."""

    def __init__(self, path, header, keep=None):
        self.path = path
        rows = []
        if keep is not None and os.path.exists(path):
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if keep(r)]
        try:
            with open(path + ".tmp", "w", newline="") as f:  # then a rename: a kill never leaves half a file
                writer = csv.DictWriter(f, header)
                writer.writeheader()
                writer.writerows(rows)
            os.replace(path + ".tmp", path)
            self.file = open(path, "a", newline="")
        except OSError as e:
            if os.path.exists(path + ".tmp"):
                os.remove(path + ".tmp")
            raise write_error(path, e) from None
        self.writer = csv.DictWriter(self.file, header)

    def write(self, **row):
        try:
            self.writer.writerow(row)
            self.file.flush()
        except OSError as e:
            raise write_error(self.path, e) from None

    def close(self):
        try:
            self.file.close()
        except OSError:
            pass  # its rows were flushed, or their failure already reported


EVAL_HEADER = ["steps", "generation", "updates", "wall_time", "update_time", "return_mean", "return_std"]
POPULATION_HEADER = ["generation", "offspring", "brp_target", "brp_divergence", "btt_target",
                     "trained_divergence", "return"]


def quiet_known_warnings():
    """Silences exactly two messages that give the user nothing to act on, and nothing else:
    gymnasium's DeprecationWarning that a -v4 env id is out of date (the -v4 MuJoCo ids are the
    paper's and our default), and MuJoCo's compiler warning that the 'settotalmass' attribute of
    those envs' XML is deprecated. Every other MuJoCo warning is printed as MuJoCo prints it."""
    import mujoco

    warnings.filterwarnings("ignore", message=r".*The environment \S+-v4 is out of date", category=DeprecationWarning)

    def mujoco_warning(message):
        if not message.startswith("compiler attribute 'settotalmass' is deprecated"):
            print(f"WARNING: {message}\n", file=sys.stderr, flush=True)

    mujoco.set_mju_user_warning(mujoco_warning)


class RecentRate:
    """Units per second over the last `keep` marks: an ETA from the recent pace, not the average
    since the start. `restart` when a phase with another pace begins."""

    def __init__(self, done=0, keep=5):
        self.marks = collections.deque(maxlen=keep + 1)
        self.restart(done)

    def restart(self, done):
        self.marks.clear()
        self.marks.append((time.monotonic(), done))

    def mark(self, done):
        self.marks.append((time.monotonic(), done))
        (t0, d0), (t1, d1) = self.marks[0], self.marks[-1]
        return max(d1 - d0, 1e-9) / max(t1 - t0, 1e-9)


def format_time(seconds):
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def check_finite(generation, stats, actors, returns=None):
    """Stops the run at the first NaN or infinite loss, parameter or return, naming its offspring.
    Called before the roll-outs too, so that no non-finite policy drives the simulator."""
    for i, actor in enumerate(actors):
        bad = [k for k, v in stats.items() if not math.isfinite(v[i])]
        bad += ["actor parameters"] if not all(torch.isfinite(p).all() for p in actor.parameters()) else []
        bad += ["episode return"] if returns is not None and not math.isfinite(returns[i]) else []
        if bad:
            raise RunError(f"generation {generation}, offspring {i}: {', '.join(bad)} not finite; "
                           f"stopped, the last good checkpoint stays")


CHECKPOINT_FORMAT = 2  # 2: one batched learner for the population (1: one learner per offspring)


def load_checkpoint(run_dir, args, obs_dim, act_dim):
    path = os.path.join(run_dir, "checkpoint.pt")
    try:
        ckpt = torch.load(path, weights_only=False)
        loop, meta = ckpt["loop"], ckpt.get("meta", {})
    except Exception as e:
        raise UsageError(f"cannot read the checkpoint {path} ({type(e).__name__}); the run cannot be resumed") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"the checkpoint {path} was written by an older bel.py (one learner per offspring); "
                         "it cannot be resumed by this one, start a new run")
    want = {"env": args.env, "obs_dim": obs_dim, "act_dim": act_dim, "hidden": list(args.hidden),
            "n_offspring": args.n_offspring, "ensemble": args.ensemble}
    got = {k: meta.get(k) for k in want}
    if got != want:
        diff = ", ".join(f"{k} {got[k]!r} != {want[k]!r}" for k in want if got[k] != want[k])
        raise UsageError(f"the checkpoint {path} does not match {run_dir}/config.json ({diff})")
    return ckpt, loop


PROGRESS_SECONDS = 30  # a progress line at least this often while an iteration trains


def run(args):
    """Runs (or with args.resume continues) BEL as `args` say; returns the run folder."""
    n = args.n_offspring
    threads = args.threads or os.cpu_count() or 1
    set_threads(threads)
    algo = "td3-ensemble" if args.ensemble else "bel"
    seeds = stream_seeds(args.seed, n)
    init_seed, train_seed, warmup_seed, eval_seed, main_seed = seeds[2 * n:]
    warmup_env, eval_env = make_env(args.env, args.max_episode_steps), make_env(args.env, args.max_episode_steps)
    warmup_env.reset(seed=warmup_seed)
    eval_env.reset(seed=eval_seed)
    if not args.resume:  # first, so that an --out that cannot be written stops the run before anything runs
        run_dir = make_run_dir(args.out, args.env, algo, args.seed)
        act_dims = eval_env.action_space.shape[0]
        write_config(run_dir, args, algo, eval_env, threads_used=threads, noise_in_action_units={
            "exploration": [args.expl_noise] * act_dims, "policy": [args.policy_noise] * act_dims,
            "clip": [args.noise_clip] * act_dims})
    # Offspring i's own env and exploration noise; the learner's minibatches and target noise.
    envs = [make_env(args.env, args.max_episode_steps) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=seeds[2 * i + 1])
    noise_gens = [torch.Generator().manual_seed(seeds[2 * i]) for i in range(n)]
    train_gen = torch.Generator(args.device).manual_seed(train_seed)
    main_gen = torch.Generator().manual_seed(main_seed)  # warm-up actions, BRP, BTT targets, distillation
    space = eval_env.action_space
    obs_dim, act_dim = eval_env.observation_space.shape[0], space.shape[0]
    episode_limit = eval_env.spec.max_episode_steps
    buffer = ReplayBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_steps), args.device)
    # Generation 0: n independent random actors and no BTT; until the first tell the center is a random actor.
    torch.manual_seed(init_seed)
    center = Actor(obs_dim, act_dim, space.low, space.high, args.hidden)
    learner = TD3(obs_dim, act_dim, space.low, space.high, args.hidden, n=n, lr=args.lr, gamma=args.gamma,
                  tau=args.tau, policy_noise=args.policy_noise, noise_clip=args.noise_clip,
                  batch_size=args.batch_size, device=args.device)
    # The loop's state: all that a checkpoint holds besides networks, buffer and random streams.
    loop = SimpleNamespace(env_steps=0, generation=0, updates=0, next_eval=args.eval_every, since_tell=0,
                           lengths=[], update_time=0.0, wall_time=0.0, last_eval=float("nan"),
                           btt_targets=[None] * n, brp_targets=[None] * n, brp_divergences=[None] * n)

    if args.resume:
        run_dir = args.resume
        ckpt, saved = load_checkpoint(run_dir, args, obs_dim, act_dim)
        vars(loop).update(saved)
        center.load_state_dict(ckpt["center"])
        learner.load_state_dict(ckpt["learner"])
        buffer.data[:ckpt["buffer"]["size"]] = ckpt["buffer"]["data"]
        buffer.size, buffer.ptr = ckpt["buffer"]["size"], ckpt["buffer"]["ptr"]
        for gen, state in zip([train_gen, main_gen, *noise_gens], ckpt["generators"]):
            gen.set_state(state)
        for env, state in zip([eval_env, *envs], ckpt["env_rngs"]):
            env_rng(env).state = state
    eval_log = CsvLog(os.path.join(run_dir, "eval.csv"), EVAL_HEADER,
                      keep=(lambda r: int(r["steps"]) <= loop.env_steps) if args.resume else None)
    pop_log = CsvLog(os.path.join(run_dir, "population.csv"), POPULATION_HEADER,
                     keep=(lambda r: int(r["generation"]) < loop.generation) if args.resume else None)
    verb = f"resuming at {loop.env_steps} env steps" if args.resume else "starting"
    print(f"{algo} on {args.env}, lambda={n}, {args.total_steps} env steps, one batched learner on "
          f"{args.device} ({threads} threads): {verb} -> {run_dir}", flush=True)
    start = time.time() - loop.wall_time

    def save_checkpoint():
        loop.wall_time = time.time() - start
        save_atomic({"meta": {"format": CHECKPOINT_FORMAT, "env": args.env, "obs_dim": obs_dim, "act_dim": act_dim,
                              "hidden": list(args.hidden), "n_offspring": n, "ensemble": args.ensemble},
                     "loop": vars(loop), "center": center.state_dict(), "learner": learner.state_dict(),
                     "buffer": {"data": buffer.data[:buffer.size].clone(), "size": buffer.size, "ptr": buffer.ptr},
                     "generators": [g.get_state() for g in [train_gen, main_gen, *noise_gens]],
                     "env_rngs": [env_rng(env).state for env in [eval_env, *envs]]},
                    os.path.join(run_dir, "checkpoint.pt"))

    def evaluate_center():
        mean, std = evaluate(eval_env, center, args.eval_episodes)
        loop.last_eval = mean
        eval_log.write(steps=loop.env_steps, generation=loop.generation, updates=loop.updates,
                       wall_time=f"{time.time() - start:.2f}", update_time=f"{loop.update_time:.2f}",
                       return_mean=f"{mean:.6f}", return_std=f"{std:.6f}")
        save_atomic(center.state_dict(), os.path.join(run_dir, "center.pt"))
        loop.next_eval = (loop.env_steps // args.eval_every + 1) * args.eval_every

    if not args.resume:
        # Warm-up: uniformly random actions into the shared buffer.
        obs, steps = warmup_env.reset()[0], []
        while loop.env_steps < min(args.warmup_steps, args.total_steps):
            action = random_action(space, main_gen).numpy()
            next_obs, reward, terminated, truncated, _ = warmup_env.step(action)
            steps.append((obs, action, reward, next_obs, terminated))
            loop.env_steps += 1
            obs = next_obs
            if terminated or truncated:
                loop.lengths.append(len(steps) - sum(loop.lengths))
                obs = warmup_env.reset()[0]
        buffer.extend(transition_rows(*zip(*steps)))
        loop.lengths = loop.lengths or [len(steps)]

    stop = []  # set by the first Ctrl-C: stop at the next safe point, after the current iteration

    def on_sigint(signum, frame):
        if stop:
            raise KeyboardInterrupt
        stop.append(True)
        print("\nCtrl-C: stopping after this iteration with a checkpoint (Ctrl-C again quits at once)", flush=True)

    last_line = [time.monotonic()]

    def progress(done, n_updates, iteration_start):
        """While an iteration trains: a line at most every PROGRESS_SECONDS, ETA at this iteration's rate."""
        now = time.monotonic()
        if now - last_line[0] >= PROGRESS_SECONDS:
            last_line[0] = now
            rate = done / (now - iteration_start)  # one batched update per env step of the population
            print(f"  gen {loop.generation}: {done}/{n_updates} updates of this iteration | steps {loop.env_steps}/"
                  f"{args.total_steps} | {n * rate:.0f} updates/s | "
                  f"ETA {format_time(max(args.total_steps - loop.env_steps - done, 0) / rate)}", flush=True)

    previous_handler = signal.signal(signal.SIGINT, on_sigint)
    try:
        if not args.resume and (loop.env_steps >= loop.next_eval or loop.env_steps >= args.total_steps):
            evaluate_center()
            save_checkpoint()
        rate = RecentRate(loop.env_steps)  # env steps per second over the last iterations
        while loop.env_steps < args.total_steps and not stop:
            # Train, then roll out: every learner takes one gradient step per env step of the whole
            # population (as the authors do), then runs one noisy episode whose return is its fitness.
            n_updates = round(np.mean(loop.lengths) * n)
            actor_loss = None
            if loop.btt_targets[0] is not None:  # eq. 8 from the first generation with a center on
                actor_loss = btt_loss(copy.deepcopy(center).to(args.device), loop.btt_targets, args.sigma, args.alpha)
            t, t_mono = time.perf_counter(), time.monotonic()
            stats = learner.train(buffer, n_updates, actor_loss, train_gen,
                                  progress=lambda done: progress(done, n_updates, t_mono))
            loop.update_time += time.perf_counter() - t
            actors = [learner.get_actor(i) for i in range(n)]
            check_finite(loop.generation, stats, actors)
            episodes = [rollout(env, actor, args.expl_noise, gen) for env, actor, gen in zip(envs, actors, noise_gens)]
            returns, loop.lengths = [e[0] for e in episodes], [e[1] for e in episodes]
            check_finite(loop.generation, stats, actors, returns)
            for _, _, rows in episodes:
                buffer.extend(rows)
            loop.env_steps += sum(loop.lengths)
            loop.updates += n_updates
            loop.since_tell += n_updates

            if args.ensemble:
                # TD3-Ensemble: no selection; the policy evaluated is the offspring with the best fitness.
                center = actors[int(np.argmax(returns))]
            elif loop.since_tell >= n * episode_limit:
                # Tell, then ask: a new generation once lambda full episodes' worth of updates is done.
                states = buffer.sample(args.brp_states, main_gen)[0].cpu()
                with torch.no_grad():
                    trained = [divergence(a(states), center(states)).item() for a in actors]
                for i in range(n):
                    pop_log.write(generation=loop.generation, offspring=i, brp_target=loop.brp_targets[i],
                                  brp_divergence=loop.brp_divergences[i], btt_target=loop.btt_targets[i],
                                  trained_divergence=trained[i] if loop.generation > 0 else None, **{"return": returns[i]})
                if args.recombine == "linear":
                    center = recombine(actors, returns)
                else:
                    center = distill(center, actors, returns, buffer.sample(10_000, main_gen)[0].cpu(), generator=main_gen)
                try:
                    children, loop.brp_targets = brp(center, states, n, args.brp_max_delta, generator=main_gen)
                except RuntimeError as e:
                    raise RunError(f"generation {loop.generation}: {e}") from None
                if not all(torch.isfinite(p).all() for c in children for p in c.parameters()):
                    raise RunError(f"generation {loop.generation}: the new center or its BRP offspring have "
                                   "non-finite parameters; stopped, the last good checkpoint stays")
                with torch.no_grad():
                    loop.brp_divergences = [divergence(c(states), center(states)).item() for c in children]
                learner.set_actors(children)
                loop.btt_targets = stratified_targets(n, args.btt_max_delta, main_gen)
                loop.generation += 1
                loop.since_tell = 0

            evaluated = loop.env_steps >= loop.next_eval or loop.env_steps >= args.total_steps
            if evaluated:
                evaluate_center()
            if evaluated or stop:
                save_checkpoint()
            steps_per_s = rate.mark(loop.env_steps)
            last_line[0] = time.monotonic()
            print(f"steps {loop.env_steps}/{args.total_steps} ({min(100, 100 * loop.env_steps / args.total_steps):5.1f}%) | "
                  f"gen {loop.generation} | best fitness {max(returns):.1f} | eval {loop.last_eval:.1f} | "
                  f"{steps_per_s:.1f} steps/s | ETA {format_time(max(args.total_steps - loop.env_steps, 0) / steps_per_s)}",
                  flush=True)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        eval_log.close()
        pop_log.close()
    if stop:
        print(f"stopped at {loop.env_steps} env steps with a checkpoint; continue with:\n"
              f"    python bel.py --resume {run_dir}", flush=True)
    else:
        print(f"done in {format_time(time.time() - start)}: {run_dir}", flush=True)
    return run_dir


def play(args):
    """--play: the run's center policy, without noise, for --episodes episodes; --video FILE records the first."""
    cfg = load_config(args.play)
    if args.video and "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; glfw needs a display
    env_kwargs = {"render_mode": "rgb_array"} if args.video else {}
    env = make_env(cfg["env"], cfg.get("max_episode_steps"), **env_kwargs)
    actor = Actor(cfg["obs_dim"], cfg["act_dim"], cfg["action_low"], cfg["action_high"], cfg["hidden"])
    path = os.path.join(args.play, "center.pt")
    try:
        actor.load_state_dict(torch.load(path, map_location="cpu"))
    except Exception as e:
        raise UsageError(f"cannot load the center policy {path} ({type(e).__name__}: {e})") from None
    env.reset(seed=args.seed)
    frames = [] if args.video else None
    if args.video:
        try:
            import imageio
            env.render()
        except Exception as e:
            raise UsageError(f"MuJoCo cannot render offscreen here ({type(e).__name__}: {e}); "
                             "set MUJOCO_GL=egl or MUJOCO_GL=osmesa where that backend is installed") from None
    returns = []
    for k in range(args.episodes):
        ret = rollout(env, actor, frames=frames if k == 0 else None)[0]
        returns.append(ret)
        print(f"episode {k + 1}: return {ret:.1f}", flush=True)
    print(f"{cfg['env']}, center of {args.play}: {np.mean(returns):.1f} +- {np.std(returns):.1f} over {len(returns)} episodes")
    if args.video:
        fps = env.metadata.get("render_fps", 30)
        try:
            imageio.mimsave(args.video, frames, **({"duration": 1000 / fps} if args.video.endswith(".gif") else {"fps": fps}))
        except Exception as e:
            raise UsageError(f"cannot write {args.video} ({type(e).__name__}: {e}); a .gif needs only pillow, "
                             ".mp4 needs pip install imageio-ffmpeg") from None
        print(f"wrote {args.video} ({len(frames)} frames)")


def main(argv=None):
    quiet_known_warnings()
    try:
        args = parse_args(argv)
        play(args) if args.play else run(args)
    except UsageError as e:
        print(f"bel.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    except RunError as e:
        print(f"bel.py: error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("bel.py: interrupted; every file written so far is complete (resume from its last checkpoint, "
              "if one was written, with --resume RUN_DIR)", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
