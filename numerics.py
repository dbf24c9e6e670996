"""--matmul bf16 against fp32 from one trained state: what rounding the matmul inputs to bf16 does.

    python numerics.py --make-state DIR         a TD3 run at the paper's sizes to 100k env steps (once)
    python numerics.py --state DIR              the tables below, from DIR's checkpoint.pt

a. one update on one minibatch, fp32 and bf16 from the same state: the relative error of Q (both
   heads), of the members' actions, of eq. 3's target y and of each loss, and the cosine between the fp32 and the bf16
   gradient of each layer; median and worst over --batches minibatches. The actor's loss and
   gradients follow each arm's own critic step, so they carry that step's difference too;
b. --updates updates from the state in fp32 and in bf16 on the same random stream: how far the
   two actors' actions drift apart (eq. 7 on 2,000 buffer states), beside two fp32 learners that
   differ only in their random stream (minibatches and target noise: the spread every run lives
   with) and two fp32 learners on the same stream (0: the update is deterministic).
DIR is a td3_baseline.py or bel.py run folder with a checkpoint.pt; its learner is rebuilt from its
config.json (bel.py's with eq. 8 against its center). A CPU without bf16 matrix units rounds the same
way, slower, and may sum in another order.
"""
import copy
import json
import math
import os
import statistics

import torch

import plumbing
import td3_baseline
from brp import divergence
from btt import btt_loss
from td3 import TD3, Actor, ReplayBuffer, matmul_precision


def load_state(run_dir):
    """(config, checkpoint) of a run folder; one line if either cannot be read."""
    cfg = plumbing.load_config(run_dir)
    path = os.path.join(run_dir, "checkpoint.pt")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        ckpt["learner"], ckpt["buffer"], ckpt["counters"]["env_steps"]
    except Exception as e:
        raise plumbing.UsageError(f"cannot read a learner from {path} ({type(e).__name__}: {e}); give a run folder "
                                  "of td3_baseline.py or bel.py with a checkpoint, or make one with --make-state") from None
    problem = settings_problem(cfg)
    if problem:
        raise plumbing.UsageError(f"{run_dir}/config.json has {problem}; give a folder written by td3_baseline.py or "
                                  "bel.py as it left it")
    try:  # a config.json and checkpoint that read but do not fit together (a hand-edited or older folder)
        rebuild(cfg, ckpt, "fp32")
    except (AttributeError, IndexError, KeyError, RuntimeError, TypeError, ValueError) as e:
        detail = (str(e).splitlines() or [""])[0][:200]
        raise plumbing.UsageError(f"{run_dir}'s config.json and checkpoint.pt do not make a learner ({type(e).__name__} "
                                  f"{detail}); give a folder written by td3_baseline.py or bel.py as it left it") from None
    return cfg, ckpt


def settings_problem(cfg):
    """The first setting the learner's updates read from config.json that is not of the kind a run
    writes there, or None (the learner's sizes and bounds are checked by building it)."""
    def whole(x):
        return type(x) is int and x >= 1

    def between(low, high, open_low=False):
        return lambda x: type(x) in (int, float) and (low < x if open_low else low <= x) and x <= high

    rules = {"batch_size": (whole, "a whole number >= 1"), "policy_delay": (whole, "a whole number >= 1"),
             "n_offspring": (whole, "a whole number >= 1"), "lr": (between(0, math.inf, True), "a number > 0"),
             "gamma": (between(0, 1), "a number in [0, 1]"), "tau": (between(0, 1), "a number in [0, 1]")}
    if cfg.get("algo") == "bel":
        rules.update({"sigma": (between(0, math.inf, True), "a number > 0"),
                      "alpha": (between(0, math.inf), "a number >= 0")})
    for key, (ok, what) in rules.items():
        if key in cfg and not ok(cfg[key]):
            return f"{key} {json.dumps(cfg[key])}, where a run writes {what}"
    return None


def replay_buffer(cfg, ckpt):
    b = ckpt["buffer"]
    buffer = ReplayBuffer(cfg["obs_dim"], cfg["act_dim"], b["size"])
    buffer.extend(b["data"])
    return buffer


def rebuild(cfg, ckpt, matmul):
    """The run's learner in its checkpointed state, with `matmul`, and its actor loss (eq. 8 against
    its center, or eq. 4)."""
    noise = cfg["noise_in_action_units"]
    learner = TD3(cfg["obs_dim"], cfg["act_dim"], cfg["action_low"], cfg["action_high"], cfg["hidden"],
                  n=cfg.get("n_offspring", 1), lr=cfg["lr"], gamma=cfg.get("gamma", 0.99), tau=cfg.get("tau", 0.005),
                  policy_noise=noise["policy"], noise_clip=noise["clip"], policy_delay=cfg.get("policy_delay", 1),
                  batch_size=cfg["batch_size"], matmul=matmul)
    learner.load_state_dict(copy.deepcopy(ckpt["learner"]))  # Adam's loaded moments would alias the checkpoint's
    learner.n_updates = learner.policy_delay - 1  # so that the next update steps the actor too
    targets = ckpt.get("generation", {}).get("btt_targets", [None])
    actor_loss = None
    if cfg["algo"] == "bel" and targets[0] is not None:
        center = Actor(cfg["obs_dim"], cfg["act_dim"], cfg["action_low"], cfg["action_high"], cfg["hidden"])
        center.load_state_dict(ckpt["center"])
        actor_loss = btt_loss(center, targets, cfg["sigma"], cfg["alpha"])
    return learner, actor_loss


def names(learner):
    return [f"{net} layer {i // 2 + 1} {'weight' if i % 2 == 0 else 'bias'}"
            for net, mlp in (("actor", learner.actor), ("critic", learner.critic))
            for i in range(2 * len(mlp.weights))]


def one_update(cfg, ckpt, matmul, batch, noise):
    """Q, the actions, y, the two losses and every online parameter's gradient of one update in `matmul`."""
    learner, actor_loss = rebuild(cfg, ckpt, matmul)
    obs, action, reward, next_obs, terminated = batch
    with matmul_precision(matmul):
        with torch.no_grad():
            q, pi = learner.q(learner.critic, obs, action), learner.pi(learner.actor, obs)
        y = learner.target(reward, next_obs, terminated, noise)
        critic_loss, loss = learner.update(batch, noise, actor_loss)
    grads = [p.grad for mlp in (learner.actor, learner.critic) for pair in zip(mlp.weights, mlp.biases) for p in pair]
    return {"Q": q, "actions": pi, "y": y, "critic loss": critic_loss, "actor loss": loss}, grads


def relative_error(low, exact):
    return ((low - exact).norm() / exact.norm()).item()


def single_update(cfg, ckpt, batches):
    """Item a: the table of one update's errors, over `batches` minibatches of the run's buffer."""
    learner, buffer = rebuild(cfg, ckpt, "fp32")[0], replay_buffer(cfg, ckpt)
    gen = torch.Generator().manual_seed(0)
    errors, cosines = {}, {}
    for _ in range(batches):
        batch = buffer.sample((learner.n, learner.batch_size), gen)
        noise = torch.randn(batch[1].shape, generator=gen)
        exact, exact_grads = one_update(cfg, ckpt, "fp32", batch, noise)
        low, low_grads = one_update(cfg, ckpt, "bf16", batch, noise)
        for k in exact:
            errors.setdefault(k, []).append(relative_error(low[k], exact[k]))
        for name, g, h in zip(names(learner), exact_grads, low_grads):
            cosines.setdefault(name, []).append(torch.nn.functional.cosine_similarity(g.flatten(), h.flatten(), 0).item())
    print(f"\na. one update from the state, fp32 against bf16 on the same minibatch ({batches} minibatches: median, worst)\n")
    print("| quantity | relative error of bf16: median | worst |\n|---|---|---|")
    for k, v in errors.items():
        print(f"| {k} | {statistics.median(v):.2e} | {max(v):.2e} |")
    print("\n| gradient | cosine fp32 / bf16: median | worst |\n|---|---|---|")
    for k, v in cosines.items():
        print(f"| {k} | {statistics.median(v):.6f} | {min(v):.6f} |", flush=True)


def drift(cfg, ckpt, updates, states=2000):
    """Item b: eq. 7 between the actors of two learners trained from the state, at 10, 100, ... updates."""
    buffer = replay_buffer(cfg, ckpt)
    on = buffer.sample(states, torch.Generator().manual_seed(1))[0]
    pairs = {"fp32 / bf16, same random stream": (("fp32", 10), ("bf16", 10)),
             "fp32 / fp32, another random stream": (("fp32", 10), ("fp32", 11)),
             "fp32 / fp32, same random stream": (("fp32", 10), ("fp32", 10))}
    marks = [k for k in (10, 100, 1000, 10000) if k < updates] + [updates]
    rows = {}
    for label, arms in pairs.items():
        learners = []
        for matmul, seed in arms:
            learner, actor_loss = rebuild(cfg, ckpt, matmul)
            learners.append((learner, actor_loss, torch.Generator().manual_seed(seed)))
        done, rows[label] = 0, []
        for mark in marks:
            for learner, actor_loss, gen in learners:
                learner.train(buffer, mark - done, actor_loss, gen)
            done = mark
            with torch.no_grad():
                a, b = (learner.pi(learner.actor, on.expand(learner.n, -1, -1)) for learner, _, _ in learners)
            rows[label].append(divergence(a, b).mean().item())
    print(f"\nb. eq. 7 between two learners' actions on {states} buffer states after k updates from the state "
          f"(mean over members)\n")
    print("| pair | " + " | ".join(f"k = {k}" for k in marks) + " |\n|---|" + "---|" * len(marks))
    for label, values in rows.items():
        print(f"| {label} | " + " | ".join(f"{v:.2e}" for v in values) + " |", flush=True)


def make_state(run_dir, threads):
    """A TD3 run at the paper's sizes (256-256, batch 256) to 100k env steps, with its checkpoint."""
    if os.path.exists(run_dir):
        raise plumbing.UsageError(f"--make-state {run_dir} exists: give a new folder, or use it with --state {run_dir} "
                                  f"(an unfinished one continues with python td3_baseline.py --resume {run_dir})")
    argv = ["--total-steps", "100000", "--eval-every", "50000", "--eval-episodes", "2", "--run-dir", run_dir]
    td3_baseline.main(argv + (["--threads", str(threads)] if threads else []))


def build_parser():
    p = plumbing.parser("numerics.py", __doc__.split("\n")[0])
    p.add_argument("--state", type=plumbing.folder, metavar="RUN_DIR", help="a run folder with a checkpoint.pt (td3_baseline.py or bel.py)")
    p.add_argument("--make-state", type=plumbing.folder, metavar="RUN_DIR", help="first make the state: a TD3 run to 100k env steps here")
    p.add_argument("--batches", type=int, default=20, help="minibatches for item a")
    p.add_argument("--updates", type=int, default=1000, help="updates for item b")
    p.add_argument("--threads", type=int, default=None, help="torch threads (all cores if not given; --make-state: torch's default)")
    return p


def numerics(args):
    plumbing.check_args(args, at_least_1=("batches", "updates"), optional_at_least_1=("threads",))
    if args.make_state:
        p = build_parser()
        if args.state or (args.batches, args.updates) != (p.get_default("batches"), p.get_default("updates")):
            raise plumbing.UsageError("--make-state only makes the state; run --state RUN_DIR (with --batches, "
                                      "--updates) once it is made")
        return make_state(args.make_state, args.threads)
    if not args.state:
        raise plumbing.UsageError("give --state RUN_DIR, or --make-state RUN_DIR first")
    plumbing.set_threads(args.threads or os.cpu_count() or 1)
    cfg, ckpt = load_state(args.state)
    effect = "bf16 matrix units" if plumbing.cpu_bf16() else "no bf16 matrix units on this CPU (the same rounding, slower)"
    print(f"machine: {plumbing.machine()['cpu']}, torch {torch.__version__}; {effect}; state: {args.state} "
          f"({cfg['algo']}, {'-'.join(map(str, cfg['hidden']))}, {ckpt['counters']['env_steps']} env steps)")
    single_update(cfg, ckpt, args.batches)
    drift(cfg, ckpt, args.updates)


def main(argv=None):
    plumbing.quiet_known_warnings()
    plumbing.cli("numerics.py", numerics, plumbing.cli("numerics.py", build_parser().parse_args, argv))


if __name__ == "__main__":
    main()
