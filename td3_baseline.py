"""The TD3 baseline of section 5.3: plain TD3 with Fujimoto's published defaults.

    python td3_baseline.py --env HalfCheetah-v4        writes runs/<env>__td3__seed0__<time>/

lr 3e-4, policy delay 2, 25k random start steps, exploration noise 0.1 and target-policy noise 0.2
clipped at 0.5, all three times max_action (half the action range), batch 256, an evaluation every
5k steps over 10 episodes. The same run folder as bel.py: config.json, eval.csv, center.pt (the
evaluated actor), and checkpoint.pt at the end of each episode in which an evaluation happened
(and on Ctrl-C), from which --resume RUN_DIR continues exactly. The learner is td3.TD3 with one
member.
"""
import sys
import time

import torch

from plumbing import (Run, RunError, UsageError, add_matmul_arg, add_noise_args, add_run_dir_args, check_args, cli, env_rng,
                      make_env, noisy_action, parser, positive_ints, quiet_known_warnings, random_action, resume_args,
                      set_threads, stream_seeds, warn_if_nothing_trains)
from td3 import TD3, ReplayBuffer


def build_parser():
    p = parser("td3_baseline.py", "TD3 baseline (Fujimoto et al. 2018, published defaults)")
    p.add_argument("--env", default="HalfCheetah-v4", help="gymnasium env id with vector observations and a bounded Box action space")
    p.add_argument("--seed", type=int, default=0, help="every random stream (torch generators, env resets) derives from it")
    p.add_argument("--total-steps", type=int, default=1_000_000, help="env steps, random start steps included")
    p.add_argument("--start-steps", type=int, default=25_000, help="uniformly random steps before training")
    p.add_argument("--eval-every", type=int, default=5_000, help="evaluate every this many env steps (Fujimoto's eval_freq)")
    p.add_argument("--eval-episodes", type=int, default=10, help="noise-free episodes per evaluation")
    add_noise_args(p, "times max_action (half the action range), as Fujimoto's")
    p.add_argument("--batch-size", type=int, default=256, help="minibatch per update")
    p.add_argument("--hidden", type=positive_ints, default="256,256", help="actor and critic layer sizes")
    p.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate, actor and critics")
    p.add_argument("--policy-delay", type=int, default=2, help="critic updates per actor and target update")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    p.add_argument("--threads", type=int, default=None, help="torch threads; torch's default if not given")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the learner and its buffer live")
    add_matmul_arg(p)
    add_run_dir_args(p)
    return p


def parse_args(argv=None):
    args = resume_args(build_parser, sys.argv[1:] if argv is None else list(argv))
    check_args(args, at_least_1=("total_steps", "start_steps", "eval_every", "eval_episodes", "batch_size",
                                 "policy_delay"),
               non_negative=("seed", "expl_noise", "policy_noise", "noise_clip"), positive=("lr",),
               optional_at_least_1=("threads", "max_episode_steps"))
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"{args.resume} was made with --device cuda and torch sees no CUDA device here; resume it "
                         "where CUDA is" if args.resume else
                         "--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    warn_if_nothing_trains(args, "start_steps")
    return args


def train(args):
    """Fujimoto's loop: random actions for the start steps, then one noisy step and one update per env step."""
    env, eval_env = make_env(args.env, args.max_episode_steps), make_env(args.env, args.max_episode_steps)
    space = env.action_space
    max_action = (space.high - space.low) / 2  # Fujimoto's max_action, per dimension
    noise = {"exploration": args.expl_noise * max_action, "policy": args.policy_noise * max_action,
             "clip": args.noise_clip * max_action}
    threads = args.threads or torch.get_num_threads()
    set_threads(threads)  # before Run, whose bf16 probe (a new run's) is the first matmul
    run = Run(args, "td3", env, "td3_baseline.py", threads_used=threads,
              noise_in_action_units={k: v.tolist() for k, v in noise.items()})
    init_seed, train_seed, env_seed, eval_seed = stream_seeds(args.seed, 0)[:4]
    torch.manual_seed(init_seed)
    gen = torch.Generator().manual_seed(train_seed)  # random start actions and exploration
    # minibatches and target noise: the same stream on the CPU, one on the GPU with --device cuda
    train_gen = gen if args.device == "cpu" else torch.Generator(args.device).manual_seed(train_seed)
    agent = TD3(env.observation_space.shape[0], space.shape[0], space.low, space.high, args.hidden, lr=args.lr,
                policy_delay=args.policy_delay, policy_noise=noise["policy"], noise_clip=noise["clip"],
                batch_size=args.batch_size, matmul=args.matmul, device=args.device)
    buffer = ReplayBuffer(env.observation_space.shape[0], space.shape[0], min(args.total_steps, 1_000_000), args.device)
    expl_std = torch.as_tensor(noise["exploration"], dtype=torch.float32)
    obs = env.reset(seed=env_seed)[0]
    eval_env.reset(seed=eval_seed)
    if run.state is not None:  # each checkpoint is taken at an episode's end, before its reset
        run.restore(load, agent, buffer, gen, train_gen, env, eval_env)
        obs = env.reset()[0]
    print(f"td3 on {args.env}, {args.total_steps} env steps -> {run.dir}", flush=True)
    checkpoint_due = False
    with run.ctrl_c():
        for t in range(run.env_steps, args.total_steps):
            if t < args.start_steps:
                action = random_action(space, gen)
            else:
                action = noisy_action(agent.act(obs)[0].cpu(), expl_std, space, gen)
            next_obs, reward, terminated, truncated, _ = env.step(action.numpy())
            buffer.add(obs, action, reward, next_obs, terminated)
            obs = next_obs
            run.env_steps = t + 1
            if t == args.start_steps:
                run.rate.restart(t)  # the training phase runs at its own pace
            if t >= args.start_steps:
                t0 = time.perf_counter()
                agent.train(buffer, 1, generator=train_gen)
                run.update_time += time.perf_counter() - t0
                run.updates = agent.n_updates
            if run.eval_due():
                # A NaN stops the run here, before it reaches eval.csv or a checkpoint.
                bad = [name for name, net in (("actor", agent.actor), ("critic", agent.critic))
                       if not all(torch.isfinite(p).all() for p in net.parameters())]
                if bad:
                    raise RunError(f"at {run.env_steps} env steps the {' and '.join(bad)} parameters are not finite; "
                                   "stopped, its last checkpoint (if one was written) stays; try a smaller --lr")
                run.evaluate(eval_env, agent.get_actor(0))
                run.line(f"eval {run.last_eval:.1f} | ")
                checkpoint_due = True
            if terminated or truncated:
                if checkpoint_due or run.stopping:
                    save(run, agent, buffer, gen, train_gen, env, eval_env)
                    checkpoint_due = False
                if run.stopping:
                    break
                obs, _ = env.reset()
    run.close()
    return run.dir


def save(run, agent, buffer, gen, train_gen, env, eval_env):
    run.save_checkpoint({"learner": agent.state_dict(), "generator": gen.get_state(),
                         "train_generator": train_gen.get_state(),
                         "buffer": {"data": buffer.data[:buffer.size].clone(), "size": buffer.size, "ptr": buffer.ptr},
                         "env_rngs": [env_rng(e).state for e in (env, eval_env)]})


def load(state, agent, buffer, gen, train_gen, env, eval_env):
    agent.load_state_dict(state["learner"])
    gen.set_state(state["generator"])
    train_gen.set_state(state.get("train_generator", state["generator"]))  # one and the same on the CPU
    b = state["buffer"]
    buffer.data[:b["size"]] = b["data"]
    buffer.size, buffer.ptr = b["size"], b["ptr"]
    for e, s in zip((env, eval_env), state["env_rngs"], strict=True):
        env_rng(e).state = s


def main(argv=None):
    quiet_known_warnings()
    return cli("td3_baseline.py", train, cli("td3_baseline.py", parse_args, argv))


if __name__ == "__main__":
    main()
