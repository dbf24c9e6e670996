"""BEL, Behavior-aware Evolutionary Learning (Chen & He, CoRL 2022): the generational loop.

Section 4.1 and Figure 1, with the loop structure of the authors' code (`train` below):

    warm-up   uniformly random actions into one replay buffer shared by all offspring
    repeat
      train     every offspring's TD3 learner (persistent twin critics), eq. 8 from the first tell on;
                the lambda learners are one batched program (td3.TD3 with n = lambda)
      roll out  one noisy episode per offspring into the buffer; its return is its fitness
      tell      once enough gradient steps are done: recombine by fitness rank -> new center
      ask       BRP (Algorithm 1) -> new offspring actors, and new BTT targets

    python bel.py --env HalfCheetah-v4                 train (writes runs/<env>__bel__seed0__<time>/)
    python bel.py --resume RUN_DIR                     continue a run from its last checkpoint
    python bel.py --play RUN_DIR [--episodes N]        returns of its center policy

The run folder, logs, checkpoints, progress lines and errors are plumbing.py's.
"""
import copy
import math
import os
import sys
import time

import numpy as np
import torch

from brp import STEPS, brp, divergence, rare_units, sensitivity, step_stats, stratified_targets
from btt import btt_loss
from plumbing import (Run, RunError, UsageError, add_matmul_arg, add_noise_args, add_run_dir_args, check_args, cli,
                      env_rng, folder, load_center, make_env, parser, positive_ints, quiet_known_warnings, random_action,
                      resume_args, rollout, set_threads, stream_seeds, warn_if_nothing_trains)
from recombine import distill, recombine
from td3 import TD3, Actor, ReplayBuffer, linears, transition_rows


def build_parser():
    p = parser("bel.py", __doc__.split("\n")[0])
    p.add_argument("--env", default="HalfCheetah-v4", help="gymnasium env id with vector observations and a bounded Box action space")
    p.add_argument("--seed", type=int, default=0, help="every random stream (torch generators, env resets) derives from it")
    p.add_argument("--total-steps", type=int, default=1_000_000,
                   help="env steps of all offspring, warm-up included; the last iteration ends past it by up to lambda episodes")
    p.add_argument("--n-offspring", type=int, default=5, help="population size lambda")
    p.add_argument("--brp-max-delta", type=float, default=0.1, help="Delta_max of BRP targets; 0: no BRP")
    p.add_argument("--brp-step", choices=STEPS, default="authors",
                   help="eq. 6's step: delta / (0.1 N Sens + 1) on N --brp-states as the authors' code, SM-G-SUM's floor max(Sens, 0.01), "
                        "or delta / Sens as printed (unbounded; brp.py)")
    p.add_argument("--btt-max-delta", type=float, default=1.0, help="Delta_max of BTT targets")
    p.add_argument("--alpha", type=float, default=1.0, help="weight of the BTT term in eq. 8; 0: no BTT")
    p.add_argument("--sigma", type=float, default=0.1, help="sigma_BTT of eq. 8")
    p.add_argument("--recombine", choices=["linear", "distill"], default="linear",
                   help="the new center: rank-weighted mean of the offspring (section 4.1) or eq. 9")
    p.add_argument("--ensemble", action="store_true",
                   help="TD3-Ensemble baseline: the same learners and buffer, no BRP, BTT or recombination")
    p.add_argument("--warmup-steps", type=int, default=10_000, help="uniformly random steps before training")
    p.add_argument("--eval-every", type=int, default=10_000,
                   help="evaluate the center after the warm-up, at the first iteration's end past each multiple of "
                        "this many env steps, and at the end")
    p.add_argument("--eval-episodes", type=int, default=10, help="noise-free episodes per evaluation")
    p.add_argument("--batch-size", type=int, default=256, help="minibatch of each learner per update")
    p.add_argument("--hidden", type=positive_ints, default="256,256", help="actor and critic layer sizes")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, actor and critics")
    p.add_argument("--gamma", type=float, default=0.99, help="discount")
    p.add_argument("--tau", type=float, default=0.005, help="polyak rate of the target networks")
    add_noise_args(p, "in action units, as the authors' (not scaled by the action range)")
    p.add_argument("--buffer-size", type=int, default=1_000_000, help="replay buffer of all offspring together")
    p.add_argument("--brp-states", type=int, default=256, help="buffer states on which BRP measures divergence "
                   "(the authors' code draws one minibatch: --batch-size states)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    p.add_argument("--threads", type=int, default=None, help="torch threads; all cores if not given")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                   help="where the buffer and the updates run (roll-outs, BRP, recombination and evaluation stay on the CPU)")
    add_matmul_arg(p)
    add_run_dir_args(p)
    p.add_argument("--play", type=folder, metavar="RUN_DIR", help="run RUN_DIR's center policy without noise and print its returns")
    p.add_argument("--episodes", type=int, default=10, help="episodes for --play")
    p.add_argument("--video", metavar="FILE", help="with --play: write a video of the first episode (.gif, or .mp4 with imageio-ffmpeg)")
    p.add_argument("--video-steps", type=int, default=200, help="with --video: the episode's first this many steps")
    return p


PLAY_OPTIONS = {"--play", "--episodes", "--video", "--video-steps", "--seed"}  # --seed: the episodes' starts
# What TD3-Ensemble (--ensemble) has none of: BRP, BTT, recombination.
BEL_ONLY = ("--brp-max-delta", "--brp-step", "--btt-max-delta", "--alpha", "--sigma", "--recombine", "--brp-states")


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = resume_args(build_parser, argv)
    given = {a.split("=")[0] for a in argv if a.startswith("--")}
    extra = sorted(given - PLAY_OPTIONS) if args.play else []
    if extra:
        raise UsageError(f"--play takes its settings from RUN_DIR/config.json; drop {', '.join(extra)}")
    unused = sorted(given & set(BEL_ONLY)) if args.ensemble else []
    if unused:
        raise UsageError(f"--ensemble (TD3-Ensemble) has no BRP, BTT or recombination; drop {', '.join(unused)}")
    alone = sorted(given & PLAY_OPTIONS - {"--play", "--seed"}) if not args.play else []
    if alone:
        raise UsageError(f"{alone[0]} goes with --play RUN_DIR")
    if "--video-steps" in given and not args.video:
        raise UsageError("--video-steps goes with --video FILE")
    if args.video is not None and not os.path.splitext(args.video)[1]:
        raise UsageError(f"--video needs a file name whose extension names its format, such as out.gif or out.mp4, "
                         f"got {args.video!r}")
    check_args(args, at_least_1=("n_offspring", "total_steps", "warmup_steps", "eval_every", "eval_episodes",
                                 "batch_size", "buffer_size", "brp_states", "episodes", "video_steps"),
               non_negative=("seed", "brp_max_delta", "btt_max_delta", "alpha", "expl_noise", "policy_noise", "noise_clip"),
               positive=("sigma", "lr"), optional_at_least_1=("threads", "max_episode_steps"),
               unit_interval=("gamma", "tau"))
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"{args.resume} was made with --device cuda and torch sees no CUDA device here; resume it "
                         "where CUDA is" if args.resume else
                         "--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    if not args.play:
        warn_if_nothing_trains(args, "warmup_steps")
    return args


class Population:
    """What BEL keeps from one iteration to the next (section 4.1): the lambda TD3 learners as one
    (td3.TD3 with n = lambda; their twin critics live for the whole run), the center, the replay
    buffer they share, each offspring's env and exploration stream, and the current generation's
    BRP and BTT targets. Built from the run seed, or from the checkpoint with --resume. `run` is
    its plumbing.Run: the folder, the counters, the logs and the console."""

    def __init__(self, args):
        self.args, n = args, args.n_offspring
        threads = args.threads or os.cpu_count() or 1
        set_threads(threads)
        seeds = stream_seeds(args.seed, n)
        init_seed, train_seed, warmup_seed, eval_seed, main_seed, heldout_seed = seeds[2 * n:]
        self.warmup_env, self.eval_env = make_env(args.env, args.max_episode_steps), make_env(args.env, args.max_episode_steps)
        self.warmup_env.reset(seed=warmup_seed)
        self.eval_env.reset(seed=eval_seed)
        space = self.eval_env.action_space
        noise = {"exploration": args.expl_noise, "policy": args.policy_noise, "clip": args.noise_clip}
        self.run = Run(args, "td3-ensemble" if args.ensemble else "bel", self.eval_env, "bel.py", population=True,
                       meta={"n_offspring": n}, threads_used=threads,
                       noise_in_action_units={k: [v] * space.shape[0] for k, v in noise.items()})
        self.envs = [make_env(args.env, args.max_episode_steps) for _ in range(n)]
        for i, env in enumerate(self.envs):
            env.reset(seed=seeds[2 * i + 1])
        self.noise_gens = [torch.Generator().manual_seed(seeds[2 * i]) for i in range(n)]  # exploration
        self.train_gen = torch.Generator(args.device).manual_seed(train_seed)  # minibatches, target noise
        self.main_gen = torch.Generator().manual_seed(main_seed)  # warm-up actions, BRP, BTT targets, distillation
        # The diagnostics' held-out states have their own stream, so that logging them changes no run.
        self.heldout_gen = torch.Generator().manual_seed(heldout_seed)
        obs_dim, act_dim = self.eval_env.observation_space.shape[0], space.shape[0]
        self.episode_limit = self.eval_env.spec.max_episode_steps
        self.buffer = ReplayBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_steps), args.device)
        # Generation 0: n independent random actors and no BTT; until the first tell the center is a random actor.
        torch.manual_seed(init_seed)
        self.center = Actor(obs_dim, act_dim, space.low, space.high, args.hidden)
        self.learner = TD3(obs_dim, act_dim, space.low, space.high, args.hidden, n=n, lr=args.lr, gamma=args.gamma,
                           tau=args.tau, policy_noise=args.policy_noise, noise_clip=args.noise_clip,
                           batch_size=args.batch_size, matmul=args.matmul, device=args.device)
        self.lengths, self.since_tell = [], 0
        self.btt_targets, self.brp_targets, self.brp_stats = [None] * n, [None] * n, [{} for _ in range(n)]
        if self.run.state is not None:
            self.run.restore(self.load)
        verb = f"resuming at {self.run.env_steps} env steps" if args.resume else "starting"
        print(f"{self.run.algo} on {args.env}, lambda={n}, {args.total_steps} env steps, one batched learner on "
              f"{args.device} ({threads} thread{'s' * (threads != 1)}): {verb} -> {self.run.dir}", flush=True)

    def warm_up(self):
        """Uniformly random actions into the shared buffer; then the (random) center's evaluation, if one
        is due by then."""
        obs, steps = self.warmup_env.reset()[0], []
        while self.run.env_steps < min(self.args.warmup_steps, self.args.total_steps):
            action = random_action(self.warmup_env.action_space, self.main_gen).numpy()
            next_obs, reward, terminated, truncated, _ = self.warmup_env.step(action)
            steps.append((obs, action, reward, next_obs, terminated))
            self.run.env_steps += 1
            obs = next_obs
            if terminated or truncated:
                self.lengths.append(len(steps) - sum(self.lengths))
                obs = self.warmup_env.reset()[0]
        self.buffer.extend(transition_rows(*zip(*steps)))
        self.lengths = self.lengths or [len(steps)]
        if self.run.eval_due():
            self.run.evaluate(self.eval_env, self.center)
            self.checkpoint()
        self.run.rate.restart(self.run.env_steps)  # training runs at another pace than the warm-up

    def train(self, n_updates, actor_loss):
        """Every learner takes n_updates TD3 steps on its own minibatches, with progress lines."""
        t = time.perf_counter()
        stats = self.learner.train(self.buffer, n_updates, actor_loss, self.train_gen,
                                   self.run.progress(n_updates, self.args.n_offspring))
        self.run.update_time += time.perf_counter() - t
        self.run.updates += n_updates
        self.since_tell += n_updates
        return stats

    def roll_out(self, offspring, stats):
        """One noisy episode per offspring into the shared buffer; returns their fitnesses (the
        episode returns). Stops the run first if a loss or a parameter is not finite."""
        check_finite(self.run.generation, stats, offspring)
        episodes = [rollout(env, actor, self.args.expl_noise, gen)
                    for env, actor, gen in zip(self.envs, offspring, self.noise_gens)]
        returns, self.lengths = [e[0] for e in episodes], [e[1] for e in episodes]
        check_finite(self.run.generation, stats, offspring, returns)
        for _, _, rows in episodes:
            self.buffer.extend(rows)
        self.run.env_steps += sum(self.lengths)
        return returns

    def states(self, k, generator=None):
        """k buffer states, uniformly, on the CPU (for BRP, the divergences and distillation)."""
        return self.buffer.sample(k, generator or self.main_gen)[0].cpu()

    def log_generation(self, offspring, returns, states):
        """population.csv: each offspring's targets, divergences (eq. 7), BRP's step and fitness."""
        with torch.no_grad():
            trained = [divergence(a(states), self.center(states)).item() for a in offspring]
        for i in range(len(offspring)):
            self.run.pop_log.write(generation=self.run.generation, offspring=i, brp_target=self.brp_targets[i],
                                   btt_target=self.btt_targets[i], **self.brp_stats[i],
                                   trained_divergence=trained[i] if self.run.generation > 0 else None,
                                   **{"return": returns[i]})

    def next_generation(self, children, brp_targets, btt_targets, states, sens):
        """BRP's children become the learners' actors (each with a fresh Adam), with their targets.
        generations.csv gets the new center's largest |w| per layer and its share of rare units, and
        each child's step is measured: its divergence on the search states and on held-out ones, its
        largest entry and its share on the least sensitive parameters (brp.step_stats)."""
        if not all(torch.isfinite(p).all() for c in children for p in c.parameters()):
            raise RunError(f"generation {self.run.generation}: the new center or its BRP offspring have "
                           "non-finite parameters; stopped, the last good checkpoint stays")
        heldout = self.states(HELDOUT_STATES, self.heldout_gen)
        with torch.no_grad():
            on_states, on_heldout = self.center(states), self.center(heldout)
            self.brp_stats = [{"brp_divergence": divergence(c(states), on_states).item(),
                               "brp_divergence_heldout": divergence(c(heldout), on_heldout).item(),
                               **({"brp_" + k: v for k, v in step_stats(self.center, c, sens).items()}
                                  if sens is not None else {})} for c in children]
        max_w = {f"center_max_w{k}": layer.weight.abs().max().item()
                 for k, layer in enumerate(linears(self.center), 1)}
        self.run.gen_log.write(generation=self.run.generation + 1, env_steps=self.run.env_steps, **max_w,
                               center_rare_units=rare_units(self.center, states))
        self.learner.set_actors(children)
        self.brp_targets, self.btt_targets = brp_targets, btt_targets
        self.run.generation += 1
        self.since_tell = 0

    def end_iteration(self, returns):
        """The evaluation and checkpoint when due (a checkpoint on Ctrl-C too), and the iteration's line."""
        run = self.run
        due = run.eval_due()
        if due:
            run.evaluate(self.eval_env, self.center)
        if due or run.stopping:
            self.checkpoint()
        last = "none yet" if math.isnan(run.last_eval) else f"{run.last_eval:.1f}"  # before the first evaluation
        run.line(f"gen {run.generation} | best fitness {max(returns):.1f} | eval {last} | ")

    def generators(self):
        return [self.train_gen, self.main_gen, *self.noise_gens, self.heldout_gen]

    def checkpoint(self):
        b = self.buffer
        self.run.save_checkpoint({
            "center": self.center.state_dict(), "learner": self.learner.state_dict(),
            "buffer": {"data": b.data[:b.size].clone(), "size": b.size, "ptr": b.ptr},
            "generators": [g.get_state() for g in self.generators()],
            "env_rngs": [env_rng(env).state for env in [self.eval_env, *self.envs]],
            "generation": {k: getattr(self, k) for k in GENERATION_STATE}})

    def load(self, state):
        if "brp_stats" not in state["generation"]:
            raise UsageError(f"the checkpoint of {self.run.dir} was written before BRP's step was bounded; this "
                             "bel.py cannot resume it: start a new run, or resume it with the commit in its config.json")
        self.center.load_state_dict(state["center"])
        self.learner.load_state_dict(state["learner"])
        b = state["buffer"]
        self.buffer.data[:b["size"]] = b["data"]
        self.buffer.size, self.buffer.ptr = b["size"], b["ptr"]
        for gen, s in zip(self.generators(), state["generators"], strict=True):
            gen.set_state(s)
        for env, s in zip([self.eval_env, *self.envs], state["env_rngs"], strict=True):
            env_rng(env).state = s
        for k, v in state["generation"].items():
            setattr(self, k, v)


GENERATION_STATE = ("lengths", "since_tell", "btt_targets", "brp_targets", "brp_stats")
HELDOUT_STATES = 2000  # buffer states drawn independently of BRP's search states to check its divergence on


def check_finite(generation, stats, actors, returns=None):
    """Stops the run at the first NaN or infinite loss, parameter or return, naming its offspring."""
    for i, actor in enumerate(actors):
        bad = [k for k, v in stats.items() if not math.isfinite(v[i])]
        bad += ["actor parameters"] if not all(torch.isfinite(p).all() for p in actor.parameters()) else []
        bad += ["episode return"] if returns is not None and not math.isfinite(returns[i]) else []
        if bad:
            raise RunError(f"generation {generation}, offspring {i}: {', '.join(bad)} not finite; "
                           f"stopped, the last good checkpoint stays")


def train(args):
    """BEL as Figure 1 draws it, with the authors' loop structure (section 4.1). Returns the run folder."""
    pop = Population(args)  # lambda TD3 learners as one, the center, one replay buffer, the run folder
    run, n = pop.run, args.n_offspring
    with run.ctrl_c():
        if not args.resume:
            pop.warm_up()  # uniformly random actions into the shared buffer
        while run.env_steps < args.total_steps and not run.stopping:
            # Train: every learner takes one gradient step per env step of the whole population (the
            # authors' count), its actor loss eq. 8 toward its own BTT target from the first tell on.
            n_updates = round(np.mean(pop.lengths) * n)
            btt = None if pop.btt_targets[0] is None else btt_loss(
                copy.deepcopy(pop.center).to(args.device), pop.btt_targets, args.sigma, args.alpha)
            stats = pop.train(n_updates, btt)
            # Roll out: one noisy episode per offspring into the buffer; its return is its fitness.
            offspring = [pop.learner.get_actor(i) for i in range(n)]
            returns = pop.roll_out(offspring, stats)
            if args.ensemble:  # TD3-Ensemble: no selection; the offspring with the best fitness is evaluated
                pop.center = offspring[int(np.argmax(returns))]
            elif pop.since_tell >= n * pop.episode_limit:  # lambda full episodes' worth of updates
                states = pop.states(args.brp_states)
                pop.log_generation(offspring, returns, states)
                # Tell: the new center is the offspring's recombination by fitness rank (or eq. 9).
                if args.recombine == "linear":
                    pop.center = recombine(offspring, returns)
                else:
                    pop.center = distill(pop.center, offspring, returns, pop.states(10_000), generator=pop.main_gen)
                # Ask: BRP (Algorithm 1) perturbs the center into lambda actors at target divergences,
                # and BTT draws the divergence that each is then trained toward.
                sens = sensitivity(pop.center, states) if args.brp_max_delta > 0 else None  # eq. 5
                try:
                    children, brp_targets = brp(pop.center, states, n, args.brp_max_delta, generator=pop.main_gen,
                                                step=args.brp_step, sens=sens)
                except RuntimeError as e:  # a non-finite center or step, or a band BRP cannot resolve: the run cannot go on
                    raise RunError(f"generation {run.generation}: {e}") from None
                btt_targets = stratified_targets(n, args.btt_max_delta, pop.main_gen)
                pop.next_generation(children, brp_targets, btt_targets, states, sens)
            pop.end_iteration(returns)  # evaluation, checkpoint and the iteration's line
        if run.stopping and run.checkpointed != run.env_steps:  # Ctrl-C came between two iterations
            pop.checkpoint()
    run.close()
    return run.dir


def play(args):
    """--play: the run's center policy, without noise, for --episodes episodes; --video FILE records the first."""
    cfg, actor = load_center(args.play)
    env = make_env(cfg["env"], cfg.get("max_episode_steps"), **({"render_mode": "rgb_array"} if args.video else {}))
    if args.video and has_track_camera(env):  # follow the body, in small frames for a light file
        env = make_env(cfg["env"], cfg.get("max_episode_steps"), render_mode="rgb_array", camera_name="track",
                       width=200, height=200)
    env.reset(seed=args.seed)
    frames = [] if args.video else None
    if args.video:
        try:
            import imageio
            env.render()
        except Exception as e:
            mujoco_env = getattr(env.unwrapped, "model", None) is not None
            raise UsageError(f"{'MuJoCo' if mujoco_env else cfg['env']} cannot render offscreen here ({first_line(e)})"
                             + ("; set MUJOCO_GL=egl or MUJOCO_GL=osmesa where that backend is installed" if mujoco_env
                                else "")) from None
    returns = []
    for k in range(args.episodes):
        ret = rollout(env, actor, frames=frames if k == 0 else None, max_frames=args.video_steps)[0]
        returns.append(ret)
        print(f"episode {k + 1}: return {ret:.1f}", flush=True)
    print(f"{cfg['env']}, center of {args.play}: {np.mean(returns):.1f} +- {np.std(returns):.1f} over {len(returns)} episodes")
    if args.video:
        fps = env.metadata.get("render_fps", 30)
        try:
            imageio.mimsave(args.video, frames, **({"duration": 1000 / fps} if args.video.endswith(".gif") else {"fps": fps}))
        except Exception as e:
            raise UsageError(f"cannot write {args.video} ({first_line(e)}); a .gif needs only pillow, "
                             ".mp4 needs pip install imageio-ffmpeg") from None
        print(f"wrote {args.video} ({len(frames)} frames)")


def first_line(e):
    """An exception as one line: imageio's and gymnasium's messages run over several."""
    return f"{type(e).__name__}: {(str(e).strip().splitlines() or [''])[0]}"


def has_track_camera(env):
    """Whether a MuJoCo env's model has the camera named "track" (HalfCheetah, Walker2d, Hopper, Ant do)."""
    import mujoco
    model = getattr(env.unwrapped, "model", None)
    return model is not None and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0


def main(argv=None):
    args = cli("bel.py", parse_args, argv)
    if args.video and "mujoco" not in sys.modules:  # MuJoCo picks its GL backend when first imported
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; glfw needs a display
    quiet_known_warnings()
    cli("bel.py", play if args.play else train, args)


if __name__ == "__main__":
    main()
