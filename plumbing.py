"""Run plumbing shared by bel.py and td3_baseline.py. Nothing in this file is part of the algorithm.

errors     UsageError (one line, exit 2), RunError (one line, exit 1), `cli` that turns them into exits
arguments  positive_ints, check_args: every range check of both scripts in one place
process    set_threads (subnormals flushed), quiet_known_warnings, stream_seeds
envs       make_env (one line for an env we cannot use), random_action, noisy_action, rollout, evaluate
files      Run: the run folder (one process at a time), config.json, eval.csv, population.csv, center.pt, checkpoint.pt
           (atomic, refused with one line when it does not fit), resume, a full disk as one line
console    progress lines with an ETA from the recent rate, Ctrl-C as a safe stop
"""
import argparse
import collections
import csv
import errno
import fcntl
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import torch

import delayed_env  # noqa: F401  (registers DelayedHalfCheetah-v4/-v5)
from td3 import MATMULS, Actor, matmul_precision, transition_rows

# ------------------------------------------------------------------------------------------------
# Errors and arguments
# ------------------------------------------------------------------------------------------------


class UsageError(Exception):
    """Bad input: reported as one line, exit code 2."""


class RunError(Exception):
    """The run cannot go on (a NaN, a full disk): one line, exit code 1."""


def cli(script, fn, *args, resume="resume from its last checkpoint, if one was written, with --resume RUN_DIR"):
    """Runs fn(*args); bad input, a failed run, memory run out and a second Ctrl-C end as one line and an exit code
    (`resume`: how to continue after the Ctrl-C)."""
    try:
        return fn(*args)
    except UsageError as e:
        print(f"{script}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except RunError as e:
        print(f"{script}: error: {e}", file=sys.stderr)
        sys.exit(1)
    except (MemoryError, RuntimeError) as e:
        if not out_of_memory(e):
            raise
        gpu = isinstance(e, torch.OutOfMemoryError)
        print(f"{script}: error: out of {'GPU ' if gpu else ''}memory; give smaller sizes (networks, batch, population, "
              "buffer or grid)", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print(f"{script}: interrupted; every file written so far is complete ({resume})", file=sys.stderr)
        sys.exit(130)


def out_of_memory(e):
    """Whether e is a failed allocation: numpy's MemoryError, torch's on the CPU (a RuntimeError) or CUDA's."""
    return (isinstance(e, (MemoryError, torch.OutOfMemoryError))
            or isinstance(e, RuntimeError) and "can't allocate memory" in str(e))


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's, less the "(default: None)" or "(default: False)" of options that are off unless given."""

    def _get_help_string(self, action):
        off = action.default is None or action.default is False  # not 0: --seed's default is shown
        return action.help if off else super()._get_help_string(action)


def parser(script, description):
    """An argparse parser whose errors are UsageErrors (one line, exit 2) and whose --help shows defaults."""
    p = argparse.ArgumentParser(prog=script, description=description, formatter_class=DefaultsHelpFormatter,
                                allow_abbrev=False)  # an option is its whole name: sweep.py passes them on

    def error(message):
        raise UsageError(f"{message} (see python {script} --help)")

    p.error = error
    return p


def add_noise_args(p, units):
    """--expl-noise, --policy-noise, --noise-clip, with the defaults that BEL's authors and Fujimoto
    share (0.1; 0.2 clipped at 0.5), in `units`: BEL's are action units, Fujimoto's times max_action."""
    p.add_argument("--expl-noise", type=float, default=0.1, help=f"exploration noise std, {units}")
    p.add_argument("--policy-noise", type=float, default=0.2, help=f"TD3 target-policy noise std, {units}")
    p.add_argument("--noise-clip", type=float, default=0.5, help=f"its clip, {units}")


# With --resume the run's own config.json decides every setting. --threads may be given, for speed:
# a thread count other than the run's own may change the last bits of its sums (README, Reproducibility).
RESUME_OPTIONS = {"--resume", "--threads"}


def resume_args(build_parser, argv):
    """Parses argv; with --resume RUN_DIR the settings are RUN_DIR/config.json's, and only
    --threads may be given besides (without it, the thread count the run used: the same run)."""
    args, _ = build_parser().parse_known_args(argv)  # a flag of the other script's: its name below, not argparse's
    given = {a.split("=")[0] for a in argv if a.startswith("--")}
    if not args.resume:
        args = build_parser().parse_args(argv)
        if {"--out", "--run-dir"} <= given:
            raise UsageError("give --out (the folder for run folders) or --run-dir (the run folder itself), not both")
        return args
    cfg = load_config(args.resume)
    if "algo" not in cfg:  # every run's config.json names its algo, and so the script that resumes it
        raise UsageError(f"{args.resume}/config.json has no algo, which names the script that resumes the run: "
                         "copy config.json again from the run")
    made_by = "td3_baseline.py" if cfg["algo"] == "td3" else "bel.py"
    if build_parser().prog != made_by:
        raise UsageError(f"{args.resume} is a {cfg['algo']} run of {made_by}: resume it with "
                         f"python {made_by} --resume {args.resume}")
    build_parser().parse_args(argv)  # argparse's own error for anything it does not know
    if "--matmul" in given:
        raise UsageError(f"{args.resume} was made with --matmul {cfg.get('matmul', 'fp32')} and a resume keeps it: "
                         "drop --matmul (a run in the other precision is a new run)")
    if given - RESUME_OPTIONS:
        raise UsageError(f"--resume takes its settings from RUN_DIR/config.json; drop {', '.join(sorted(given - RESUME_OPTIONS))}")
    threads = args.threads if "--threads" in given else cfg.get("threads_used", cfg.get("threads"))
    if threads is not None and type(threads) is not int:
        raise UsageError(f"{args.resume}/config.json records {threads!r} threads; give --threads N")
    cores = os.cpu_count() or 1
    if "--threads" not in given and threads is not None and threads > cores:
        print(f"warning: {args.resume} ran on {threads} threads and this machine has {cores} cores; it resumes on "
              f"{threads}, as the same run (--threads {cores} is faster here and differs in the last bits)",
              file=sys.stderr, flush=True)
    return settings_of(build_parser, cfg, args.resume, threads)


# Options added after runs had been made, and the value those runs took: their config.json lacks them.
BEFORE_OPTION = {"matmul": "fp32", "device": "cpu", "brp_step": "literal"}


def settings_of(build_parser, cfg, run_dir, threads):
    """The script's args from a run's config.json, through the script's own parser, so that a
    hand-edited value meets argparse's checks; a setting config.json lacks is an error, not the
    parser's default (a run made by other code may have meant another)."""
    p, argv = build_parser(), []
    for k, default in vars(p.parse_args([])).items():
        if k in ("resume", "run_dir", "threads"):
            continue
        if k not in cfg and k not in BEFORE_OPTION:
            raise UsageError(f"{run_dir}/config.json has no {k}: the run was made by other code (its commit is "
                             "config.json's git); use that code for it")
        v, flag = cfg.get(k, BEFORE_OPTION.get(k)), "--" + k.replace("_", "-")
        if isinstance(default, bool):  # a switch
            if not isinstance(v, bool):
                raise UsageError(f"{run_dir}/config.json: {k} is {v!r}, not true or false; the run cannot be resumed")
            argv += [flag] * v
        elif v is None and default is not None:
            raise UsageError(f"{run_dir}/config.json: {k} is null; the run cannot be resumed")
        elif v is not None:
            argv.append(f"{flag}={','.join(map(str, v)) if isinstance(v, list) else v}")
    try:
        args = p.parse_args(argv)
    except UsageError as e:
        raise UsageError(f"{run_dir}/config.json holds a setting {p.prog} does not take ({e}); the run cannot be "
                         "resumed") from None
    args.resume, args.run_dir, args.threads = run_dir, None, threads
    return args


def warn_if_nothing_trains(args, random_steps):
    """One line where the random steps before training (`random_steps`: "warmup_steps" or "start_steps")
    take the whole --total-steps: legal, but the run trains no learner."""
    steps = getattr(args, random_steps)
    if not args.resume and steps >= args.total_steps:
        flag = "--" + random_steps.replace("_", "-")
        print(f"warning: {flag} {steps} is not below --total-steps {args.total_steps}: this run takes random actions "
              f"only and trains no learner (give a smaller {flag})", file=sys.stderr, flush=True)


def add_matmul_arg(p):
    p.add_argument("--matmul", choices=MATMULS, default="fp32",
                   help="the learner update's matmuls: exact fp32, or the hidden layers' in bf16 with fp32 sums, faster "
                        "where the CPU has bf16 matrix units (TF32 on CUDA); BRP, recombination, roll-outs and "
                        "evaluation stay fp32")


def add_run_dir_args(p):
    """--out, --run-dir and --resume, as both training scripts take them."""
    p.add_argument("--out", type=folder, default="runs", help="folder for run directories")
    p.add_argument("--run-dir", type=folder, default=None,
                   help="write into exactly this folder instead (as sweep.py does)")
    p.add_argument("--resume", type=folder, metavar="RUN_DIR",
                   help="continue RUN_DIR from its last checkpoint, with its config")


def folder(text):
    """A folder's path; an empty one (an unset shell variable) is refused, not taken for the option left out."""
    if not text:
        raise argparse.ArgumentTypeError("needs a folder, got an empty path")
    return text


def positive_ints(text):
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--hidden takes comma-separated layer sizes such as 256,256, got {text!r}")
    return sizes


def check_args(args, at_least_1=(), non_negative=(), positive=(), optional_at_least_1=(), unit_interval=()):
    """The range checks: each failure names its option, and on --resume the config.json it came from
    (--threads aside, which a resume may be given)."""
    def bad(name, rule):
        if getattr(args, "resume", None) and name != "threads":
            return UsageError(f"{args.resume}/config.json: {name} must be {rule}, got {getattr(args, name)}; the run "
                              "cannot be resumed")
        return UsageError(f"--{name.replace('_', '-')} must be {rule}, got {getattr(args, name)}")

    for name in at_least_1 + tuple(k for k in optional_at_least_1 if getattr(args, k) is not None):
        if getattr(args, name) < 1:
            raise bad(name, "at least 1")
    for name in non_negative:  # NaN fails each comparison; inf is no setting either
        if not 0 <= getattr(args, name) < math.inf:
            raise bad(name, "a finite number >= 0")
    for name in positive:
        if not 0 < getattr(args, name) < math.inf:
            raise bad(name, "a finite number > 0")
    for name in unit_interval:
        if not 0 <= getattr(args, name) <= 1:
            raise bad(name, "in [0, 1]")


# ------------------------------------------------------------------------------------------------
# The process: threads, warnings, seeds
# ------------------------------------------------------------------------------------------------


def set_threads(threads):
    """This process's torch threads, with subnormal floats flushed to zero. Adam's moments of units
    that get no gradient decay through the subnormal range, where each CPU operation on them is
    many times slower: on bench.py's data a TD3 update slowed by 12% over 4k updates without the
    flush. Only threads started after the flush inherit it, so call this before any parallel op."""
    torch.set_flush_denormal(True)
    torch.set_num_threads(threads)


def quiet_known_warnings():
    """Silences exactly two messages that give the user nothing to act on, and nothing else:
    gymnasium's DeprecationWarning that a -v4 env id is out of date (-v4 is our default, the closest
    gymnasium ships to the paper's -v3), and MuJoCo's compiler warning that the 'settotalmass'
    attribute of those envs' XML is deprecated. Every other MuJoCo warning is printed as MuJoCo prints it."""
    import mujoco

    warnings.filterwarnings("ignore", message=r".*The environment \S+-v4 is out of date", category=DeprecationWarning)

    def mujoco_warning(message):
        if not message.startswith("compiler attribute 'settotalmass' is deprecated"):
            print(f"WARNING: {message}\n", file=sys.stderr, flush=True)

    mujoco.set_mju_user_warning(mujoco_warning)


def stream_seeds(seed, n_offspring):
    """Independent 32-bit seeds from one run seed: 2 per offspring (exploration noise, env resets),
    then 6 more (network init, minibatches and target noise, warm-up env, evaluation env, the main
    stream: warm-up actions, BRP, BTT targets, distillation; and the diagnostics' held-out states).
    SeedSequence's words come in a fixed order, so a seed added last leaves the others unchanged."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(2 * n_offspring + 6)]


# ------------------------------------------------------------------------------------------------
# Envs and acting in them
# ------------------------------------------------------------------------------------------------


def latest_version(env_id):
    """For an id without its version ("HalfCheetah") whose env is registered with versions: the latest."""
    try:
        namespace, name, version = gym.envs.registration.parse_env_id(env_id)
    except (gym.error.Error, TypeError):
        return None  # gym.make says what is wrong with it
    versions = [s.version for s in gym.registry.values() if (s.namespace, s.name) == (namespace, name) and s.version]
    return max(versions) if version is None and env_id not in gym.registry and versions else None


def make_env(env_id, max_episode_steps=None, **kwargs):
    """gymnasium.make, with one clear error for an unknown env or an action space we can't use."""
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    latest = latest_version(env_id)
    if latest is not None:  # gymnasium would take the latest version, which a later release may change
        raise UsageError(f"env {env_id!r} names no version: give one, such as {env_id}-v{latest} (the latest here)")
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError) as e:  # ImportError: a "module:Env" id whose module is missing
        raise UsageError(f"cannot make env {env_id!r}: {str(e).rstrip('.')} (an id such as HalfCheetah-v4)") from None
    space, obs_space = env.action_space, env.observation_space
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise UsageError(f"env {env_id!r} has a {describe_space(space)} action space; BEL and TD3 need a bounded Box "
                         "of one dimension")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise UsageError(f"env {env_id!r} has an unbounded Box action space; BEL and TD3 need finite action bounds")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise UsageError(f"env {env_id!r} has a {describe_space(obs_space)} observation space; BEL and TD3 take "
                         "observation vectors: wrap the env in gymnasium.wrappers.FlattenObservation and register that")
    if env.spec is None or env.spec.max_episode_steps is None:
        raise UsageError(f"env {env_id!r} has no time limit; give one with --max-episode-steps")
    return env


def describe_space(space):
    """"Discrete", or "Box of shape (8, 8, 3)" for a Box that is not one vector."""
    name = type(space).__name__
    return f"{name} of shape {space.shape}" if isinstance(space, gym.spaces.Box) and len(space.shape) != 1 else name


def env_rng(env):
    return env.unwrapped.np_random.bit_generator


def random_action(space, generator):
    """Uniform in the action bounds (the warm-up, TD3's random start steps)."""
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    return low + (high - low) * torch.rand(low.shape, generator=generator)


def noisy_action(action, std, space, generator):
    """action + N(0, std^2) per dimension (std in action units), clipped to the bounds."""
    noise = torch.randn(action.shape, generator=generator)
    return torch.clamp(action + std * noise, torch.as_tensor(space.low), torch.as_tensor(space.high))


def rollout(env, actor, noise_std=0.0, generator=None, frames=None, max_frames=None):
    """One episode of `actor` (on the CPU), with exploration noise of std noise_std in action units;
    with `frames`, the rendered frames of its first max_frames steps (all if None) are appended.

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
        if frames is not None and (max_frames is None or len(steps) < max_frames):
            frames.append(env.render())
        steps.append((obs, action, reward, next_obs, terminated))
        episode_return += float(reward)
        obs, done = next_obs, terminated or truncated
    return episode_return, len(steps), transition_rows(*zip(*steps))


def evaluate(env, actor, episodes):
    returns = [rollout(env, actor)[0] for _ in range(episodes)]
    return float(np.mean(returns)), float(np.std(returns))


# ------------------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------------------


def versions():
    import mujoco
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__}


def provenance():
    """The code that runs: the git commit of the checkout holding this file, and whether its tracked
    files have uncommitted changes. None outside a git checkout or without git."""
    here = os.path.dirname(os.path.abspath(__file__))
    git = lambda *cmd: subprocess.run(["git", *cmd], cwd=here, capture_output=True, text=True, timeout=30)  # noqa: E731
    try:
        commit, status = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    if commit.returncode or status.returncode:
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def machine():
    """The CPU model and core count, for the wall times a run records."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count()}


def cpu_bf16():
    """Whether /proc/cpuinfo lists bf16 matrix instructions: amx_bf16 or avx512_bf16 among an x86
    CPU's flags, bf16 among an ARM CPU's features: whether --matmul bf16 can be faster here."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith(("flags", "Features"))), [])
    except OSError:
        return False
    return bool({"amx_bf16", "avx512_bf16", "bf16"} & set(flags))


def bf16_in_effect():
    """Whether --matmul bf16 changes a product here: 1 + 2^-10 is 1 in bf16 (7 stored mantissa bits)."""
    a, b = torch.ones(64, 64), torch.full((64, 64), 1 + 2 ** -10)
    with matmul_precision("bf16"):
        low = a @ b
    return not torch.equal(low.float(), a @ b)


def load_config(run_dir):
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            cfg = json.load(f)
    except (OSError, ValueError) as e:
        raise UsageError(f"{run_dir} is not a run folder with a readable config.json ({e})") from None
    if not isinstance(cfg, dict):
        raise UsageError(f"{run_dir}/config.json is not a run's config (a JSON object)")
    return cfg


def load_center(run_dir):
    """A run folder's config.json and its center.pt as a td3.Actor (CPU), or one line that says which
    of the two cannot be read."""
    cfg = load_config(run_dir)
    limit = cfg.get("max_episode_steps")
    try:
        ok = (isinstance(cfg["env"], str) and (limit is None or type(limit) is int and limit >= 1)
              and all(type(cfg[k]) is int and cfg[k] >= 1 for k in ("obs_dim", "act_dim")))
        actor = Actor(cfg["obs_dim"], cfg["act_dim"], cfg["action_low"], cfg["action_high"], cfg["hidden"]) if ok else None
    except Exception:  # a key missing, or a value of another type or shape
        ok = False
    if ok:
        env = make_env(cfg["env"])
        space = env.action_space
        ok = (env.observation_space.shape == (cfg["obs_dim"],) and space.shape == (cfg["act_dim"],)
              and np.array_equal(np.float32(cfg["action_low"]), space.low)
              and np.array_equal(np.float32(cfg["action_high"]), space.high))
        env.close()
    if not ok:
        raise UsageError(f"{run_dir}/config.json does not describe the center policy and its env (env, max_episode_steps, "
                         "obs_dim, act_dim, action_low, action_high, hidden); copy config.json again from its run")
    path = os.path.join(run_dir, "center.pt")
    try:
        actor.load_state_dict(torch.load(path, map_location="cpu"))
    except Exception as e:  # torch's own message would advise weights_only=False
        raise UsageError(f"cannot load the center policy {path} ({type(e).__name__}); copy center.pt again from its "
                         "run") from None
    return cfg, actor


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


def claim_run_dir(path):
    """--run-dir: this folder, created if need be, for a new run."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the run folder {path!r} ({e.strerror}); give another --run-dir") from None
    if os.path.exists(os.path.join(path, "config.json")):
        if not os.path.exists(os.path.join(path, "checkpoint.pt")):
            raise UsageError(f"{path} holds a run without checkpoint.pt, which cannot be resumed; remove the folder to "
                             "start it again, or give another --run-dir")
        raise UsageError(f"{path} holds a run already; continue it with --resume {path}, or give another --run-dir")
    return path


def lock_run_dir(path):
    """An exclusive lock on the run folder until Run.release() or the process's exit (the OS drops it,
    kill -9 too): a second run, resume or sweep job on the same folder stops with one line instead of
    writing into it. Returns the descriptor that holds it, or None, with a warning, on a filesystem
    that has no such locks (some NFS and Lustre mounts)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UsageError(f"{path} is in use by another process (a run or resume of it is going on); "
                         "wait for it to end, or give another folder") from None
    except OSError as e:
        os.close(fd)
        print(f"warning: cannot lock {path} on this filesystem ({e.strerror}); make sure no other process "
              "runs or resumes it", file=sys.stderr, flush=True)
        return None
    return fd


def write_error(path, e):
    """A failed write as one line: the file, the cause, and the free space there (a full disk) or
    that the folder refuses writes (a read-only filesystem, no permission)."""
    refused = isinstance(e, OSError) and e.errno in (errno.EROFS, errno.EACCES, errno.EPERM)
    try:
        free = f"{shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free / 2**20:.0f} MiB free there"
    except OSError:
        free = "free space unknown"
    cause = e.strerror if isinstance(e, OSError) and e.strerror else f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    run_dir = os.path.dirname(path)
    fix = "make the folder writable (or copy the run to one that is)" if refused else "free some space"
    then = (f"the last good checkpoint stays: {fix}, then resume with --resume {run_dir}"
            if os.path.exists(os.path.join(run_dir, "checkpoint.pt")) else "the files written before it are complete")
    return RunError(f"cannot write {path} ({cause}{'' if refused else '; ' + free}); {then}")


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


class CsvLog:
    """A CSV file with one flushed row per call. On resume, rows that `keep` rejects (written after
    the checkpoint) are dropped, so the finished file equals that of a run done in one go."""

    def __init__(self, path, header, keep=None):
        self.path = path
        rows = [] if keep is None else kept_rows(path, header, keep)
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


def kept_rows(path, header, keep):
    """On resume, the rows of the CSV at `path` that `keep` takes (those up to the checkpoint). A file
    that is missing or damaged (another header, a kept row short or long, a cell `keep` cannot read)
    stops the resume with one line: rewriting it would lose its rows for good."""
    reader, rows, why = None, [], None
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or not set(reader.fieldnames) <= set(header):
                why = f"is damaged (its header is not {','.join(header)})"
            for r in reader if why is None else ():
                if not keep(r):
                    continue  # written after the checkpoint: dropped, damaged or not
                if None in r or None in r.values():
                    more = "more" if None in r else "fewer"
                    why = f"is damaged (line {reader.line_num} has {more} cells than its header)"
                    break
                rows.append(r)
    except FileNotFoundError:
        why = "is missing"
    except (OSError, ValueError, KeyError, TypeError) as e:  # a cell keep cannot read, or bytes that are not text
        at = f"line {reader.line_num}: " if reader is not None and reader.line_num else ""
        why = f"is damaged ({at}{type(e).__name__} {e})"
    if why is not None:
        raise UsageError(f"cannot resume: {path} {why}; copy it again from the run, or start a new run")
    return rows


EVAL_HEADER = ["steps", "generation", "updates", "wall_time", "update_time", "return_mean", "return_std"]
POPULATION_HEADER = ["generation", "offspring", "brp_target", "brp_divergence", "brp_divergence_heldout",
                     "brp_max_step", "brp_low_sens_share", "btt_target", "trained_divergence", "return"]


def generations_header(n_layers):
    """generations.csv: the center made at each generation, its largest |w| per layer and its rare units."""
    return ["generation", "env_steps", *[f"center_max_w{k}" for k in range(1, n_layers + 1)], "center_rare_units"]
CHECKPOINT_FORMAT = 2  # 2: one batched learner for the population (1: one learner per offspring)
PROGRESS_SECONDS = 30  # a progress line at least this often while an iteration trains


def format_time(seconds):
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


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


class Run:
    """One training run's folder and bookkeeping, for bel.py and td3_baseline.py alike.

    Files: config.json, eval.csv, population.csv and generations.csv (with `population=True`),
    center.pt (the evaluated actor) and checkpoint.pt. Counters: env steps, generation, updates, time in updates,
    the last evaluation. Console: a line per iteration and, while one trains, a progress line at
    least every PROGRESS_SECONDS. Ctrl-C: `stopping` turns true, a second Ctrl-C quits at once.
    With args.resume the folder, counters and logs continue from the checkpoint (`self.state`).
    """

    COUNTERS = ("env_steps", "generation", "updates", "update_time", "wall_time", "last_eval", "next_eval")

    def __init__(self, args, algo, env, script, population=False, meta=None, **config):
        self.args, self.algo, self.script, self.stopping = args, algo, script, False
        self.meta = {"format": CHECKPOINT_FORMAT, "env": args.env, "obs_dim": env.observation_space.shape[0],
                     "act_dim": env.action_space.shape[0], "hidden": list(args.hidden), "algo": algo, **(meta or {})}
        self.env_steps = self.generation = self.updates = 0
        self.update_time = self.wall_time = 0.0
        self.last_eval, self.next_eval = float("nan"), args.eval_every
        self.state, self.checkpointed = None, None  # checkpointed: env steps of the last checkpoint written
        # first, so that an --out that cannot be written stops the run before anything runs
        self.dir = args.resume or (claim_run_dir(args.run_dir) if args.run_dir else
                                   make_run_dir(args.out, args.env, algo, args.seed))
        self.lock = lock_run_dir(self.dir)
        try:
            self.open_files(env, config, population)
        except BaseException:
            self.release()
            raise

    def open_files(self, env, config, population):
        """A new run's config.json, or the checkpoint and counters of the run resumed; the logs."""
        args = self.args
        if args.resume:
            self.state = self.load_checkpoint()
            for k, v in self.state.pop("counters").items():
                setattr(self, k, v)
            self.note_resume()
        else:
            self.write_config(env, config)
        steps, gen = self.env_steps, self.generation
        self.eval_log = CsvLog(os.path.join(self.dir, "eval.csv"), EVAL_HEADER,
                               keep=(lambda r: int(r["steps"]) <= steps) if args.resume else None)
        self.pop_log = CsvLog(os.path.join(self.dir, "population.csv"), POPULATION_HEADER,
                              keep=(lambda r: int(r["generation"]) < gen) if args.resume else None) if population else None
        self.gen_log = CsvLog(os.path.join(self.dir, "generations.csv"), generations_header(len(args.hidden) + 1),
                              keep=(lambda r: int(r["generation"]) <= gen) if args.resume else None) if population else None
        if args.matmul == "bf16" and args.device == "cpu" and not cpu_bf16():
            print("--matmul bf16: this CPU has no bf16 matrix units (it lacks amx_bf16 and avx512_bf16), so the "
                  "learner's matmuls round to bf16 as elsewhere but run slower than fp32 here (a tenth of its speed "
                  "or less at 256-256 on AVX2 EPYCs)", file=sys.stderr, flush=True)
        self.start = time.time() - self.wall_time
        self.rate, self.last_line = RecentRate(steps), time.monotonic()

    def release(self):
        """Frees the run folder for another process now, not at this one's exit: for a caller that
        goes on in this process (a test) after the run ends or fails."""
        if self.lock is not None:
            os.close(self.lock)
            self.lock = None

    def write_config(self, env, extra):
        space = env.action_space
        config = dict(vars(self.args), algo=self.algo, obs_dim=self.meta["obs_dim"], act_dim=self.meta["act_dim"],
                      action_low=space.low.tolist(), action_high=space.high.tolist(),
                      episode_limit=env.spec.max_episode_steps, versions=versions(), machine=machine(),
                      cpu_bf16=cpu_bf16(), bf16_in_effect=bf16_in_effect(), **extra)
        for k in ("resume", "run_dir"):
            config.pop(k, None)
        code = provenance()
        if code is not None:
            config["git"] = code
        self.save_config(config)

    def note_resume(self):
        """A resume by other code or on another machine than the run's start is added to
        config.json's "resumed_with": the commit and whether its tree was dirty (where known), the
        machine, whether it has bf16 matrix units, and the env steps it took over at."""
        code, here = provenance(), machine()
        config = load_config(self.dir)
        if code == config.get("git") and here == config.get("machine"):
            return
        config.setdefault("resumed_with", []).append({**(code or {}), "machine": here, "cpu_bf16": cpu_bf16(),
                                                      "env_steps": self.env_steps})
        self.save_config(config)

    def save_config(self, config):
        path = os.path.join(self.dir, "config.json")
        try:
            with open(path + ".tmp", "w") as f:
                json.dump(config, f, indent=2)
            os.replace(path + ".tmp", path)
        except OSError as e:
            raise write_error(path, e) from None

    # checkpoints

    def save_checkpoint(self, state):
        """state: everything the algorithm needs to continue exactly; the counters are added here."""
        self.wall_time = time.time() - self.start
        counters = {k: getattr(self, k) for k in self.COUNTERS}
        save_atomic({"meta": self.meta, "counters": counters, **state}, os.path.join(self.dir, "checkpoint.pt"))
        self.checkpointed = self.env_steps

    def load_checkpoint(self):
        path = os.path.join(self.dir, "checkpoint.pt")
        try:
            ckpt = torch.load(path, weights_only=False)
            meta = ckpt.pop("meta")
            ckpt["counters"]
        except FileNotFoundError:
            raise UsageError(f"{self.dir} has no checkpoint.pt (a run killed before its first checkpoint, or a copy "
                             "without it), so it cannot be resumed: start it again in a new folder") from None
        except Exception as e:
            if out_of_memory(e):  # not the checkpoint's fault
                raise
            raise UsageError(f"cannot read the checkpoint {path} ({type(e).__name__}); the run cannot be resumed") from None
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise UsageError(f"the checkpoint {path} was written by an older {self.script} (one learner per "
                             "offspring); it cannot be resumed by this one, start a new run")
        if meta != self.meta:
            diff = ", ".join(f"{k} {meta.get(k)!r} != {v!r}" for k, v in self.meta.items() if meta.get(k) != v)
            raise UsageError(f"the checkpoint {path} does not match {self.dir}/config.json ({diff})")
        return ckpt

    def restore(self, load, *args):
        """load(self.state, *args); a checkpoint that reads and matches but lacks a key or holds a tensor of
        another shape (a hand-edited file) ends as one line, not a traceback."""
        try:
            load(self.state, *args)
        except (KeyError, IndexError, RuntimeError, TypeError, ValueError) as e:
            self.release()
            if out_of_memory(e):  # a RuntimeError, but not the checkpoint's fault
                raise
            detail = (str(e).splitlines() or [""])[0][:200]
            raise UsageError(f"the checkpoint {self.dir}/checkpoint.pt is incomplete ({type(e).__name__} {detail}); "
                             "the run cannot be resumed") from None
        except BaseException:  # its own one-line errors (a checkpoint from before the bounded step)
            self.release()
            raise

    # evaluation and the console

    def eval_due(self):
        return self.env_steps >= self.next_eval or self.env_steps >= self.args.total_steps

    def evaluate(self, env, actor):
        """The evaluation row (noise-free episodes of `actor`) and center.pt."""
        mean, std = evaluate(env, actor, self.args.eval_episodes)
        self.last_eval = mean
        self.eval_log.write(steps=self.env_steps, generation=self.generation, updates=self.updates,
                            wall_time=f"{time.time() - self.start:.2f}", update_time=f"{self.update_time:.2f}",
                            return_mean=f"{mean:.6f}", return_std=f"{std:.6f}")
        save_atomic(actor.state_dict(), os.path.join(self.dir, "center.pt"))
        self.next_eval = (self.env_steps // self.args.eval_every + 1) * self.args.eval_every

    def line(self, extra=""):
        """The line after each iteration (or evaluation): steps, extra, the rate and the ETA."""
        steps, total = self.env_steps, self.args.total_steps
        rate = self.rate.mark(steps)
        self.last_line = time.monotonic()
        print(f"steps {steps}/{total} ({min(100, 100 * steps / total):5.1f}%) | {extra}{rate:.1f} steps/s | "
              f"ETA {format_time(max(total - steps, 0) / rate)}", flush=True)

    def progress(self, n_updates, members):
        """A callback for TD3.train: at most every PROGRESS_SECONDS, updates done of this
        iteration's n_updates and the ETA at this iteration's rate (one update per env step)."""
        start = time.monotonic()

        def report(done):
            now = time.monotonic()
            if now - self.last_line >= PROGRESS_SECONDS:
                self.last_line = now
                rate = done / (now - start)
                eta = format_time(max(self.args.total_steps - self.env_steps - done, 0) / rate)
                print(f"  gen {self.generation}: {done}/{n_updates} updates of this iteration | steps {self.env_steps}/"
                      f"{self.args.total_steps} | {members * rate:.0f} updates/s | ETA {eta}", flush=True)

        return report

    def ctrl_c(self):
        """A context in which the first Ctrl-C asks for a safe stop (`stopping`) and a second quits."""
        run = self

        class CtrlC:
            def __enter__(self):
                self.previous = signal.signal(signal.SIGINT, self.handler)

            def handler(self, signum, frame):
                if run.stopping:
                    raise KeyboardInterrupt
                run.stopping = True
                print("\nCtrl-C: stopping after this iteration with a checkpoint (Ctrl-C again quits at once)",
                      flush=True)

            def __exit__(self, kind, *exc):
                signal.signal(signal.SIGINT, self.previous)
                if kind is not None:  # the run failed or was quit: close() will not be called
                    run.release()

        return CtrlC()

    def close(self):
        for log in (self.eval_log, self.pop_log, self.gen_log):
            if log is not None:
                log.close()
        if self.stopping:
            print(f"stopped at {self.env_steps} env steps with a checkpoint; continue with:\n"
                  f"    python {self.script} --resume {self.dir}", flush=True)
        else:
            print(f"done in {format_time(time.time() - self.start)}: {self.dir}", flush=True)
        self.release()
