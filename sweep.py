"""A grid of runs through submitit: every (env, seed, algo) is one job with one run folder.

    python sweep.py --envs HalfCheetah-v4,Walker2d-v4 --seeds 0-9 --algos bel,td3-ensemble,td3 \\
        --out sweeps/NAME [--cluster local|slurm] [--parallel N] [run options]

Algos: bel, td3-ensemble (bel.py --ensemble), td3 (td3_baseline.py), and Figure 3's ablations
bel-no-brp (--brp-max-delta 0), bel-no-btt (--alpha 0), bel-distill (--recombine distill).
Run options (--total-steps, --hidden, ...) go to every run whose script takes them (td3-ensemble's
none of BEL's own, --alpha, --brp-step, ...); an ablation's own flag wins over the same run option
(bel-no-btt keeps --alpha 0 beside --alpha 0.5 for bel).

Each job's folder is OUT/<env>__<algo>__seed<seed> (no timestamp). Calling the same command again
skips the finished runs, resumes the others from their checkpoints and starts afresh those killed
before their first checkpoint (with a line where it had evaluations); a folder that holds a run of
other settings stops it, with one line, before any job starts. A SLURM job that is preempted or
reaches its time limit requeues itself and resumes (submitit's checkpointing). With the local
executor the sweep waits for its jobs, then runs plot.py: OUT/results.md and the PNGs, and exits 1
if a job failed; Ctrl-C there stops each running job after its iteration with a checkpoint, as for
one run, and a second Ctrl-C quits at once. With SLURM it submits and returns; call it again once
the jobs are done for the table. A run folder is used by one process at a time: a second sweep
over the same folders stops each job it starts with one line.
"""
import contextlib
import importlib
import io
import os
import shutil
import signal
import sys
import time

import bel
from plumbing import (RunError, UsageError, check_args, cli, folder, load_config, lock_run_dir, make_env, parser,
                      quiet_known_warnings, settings_of)

ALGOS = {"bel": ("bel", []), "td3-ensemble": ("bel", ["--ensemble"]), "td3": ("td3_baseline", []),
         "bel-no-brp": ("bel", ["--brp-max-delta", "0"]), "bel-no-btt": ("bel", ["--alpha", "0"]),
         "bel-distill": ("bel", ["--recombine", "distill"])}
LOCAL_TIMEOUT_MIN = 30 * 24 * 60  # a local job runs until it is done
GRID_OPTIONS = {"--env", "--seed", "--run-dir", "--resume", "--play", "--ensemble"}


def build_parser():
    p = parser("sweep.py", __doc__.split("\n")[0])
    p.epilog = ("Any other option (--total-steps, --hidden, ...) goes to every run whose script takes it: "
                "python bel.py --help, python td3_baseline.py --help.")
    p.add_argument("--envs", required=True, help="comma-separated gymnasium env ids")
    p.add_argument("--seeds", required=True, help="a range such as 0-9, or a list such as 0,3,7")
    p.add_argument("--algos", required=True, help=f"comma-separated, of {', '.join(ALGOS)}")
    p.add_argument("--out", type=folder, required=True, help="the sweep's folder: one run folder per job, results.md")
    p.add_argument("--cluster", choices=["local", "slurm"], default="local",
                   help="run the jobs here, or submit them to SLURM")
    p.add_argument("--parallel", type=int, default=1, help="jobs at a time (local), array parallelism (slurm)")
    p.add_argument("--partition", default=None, help="SLURM partition")
    p.add_argument("--time-min", type=int, default=24 * 60, help="SLURM time limit per job, minutes")
    p.add_argument("--cpus", type=int, default=2, help="SLURM CPUs per job")
    p.add_argument("--gpus", type=int, default=0, help="SLURM GPUs per job")
    return p


def parse_seeds(text):
    try:
        if "-" in text:
            lo, hi = (int(x) for x in text.split("-"))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(f"--seeds takes a range such as 0-9 or a list such as 0,3,7, got {text!r}") from None
    if not seeds:
        raise UsageError(f"--seeds {text!r} is an empty range")
    return seeds


def split_options(tokens):
    """Run options as [option, value...] groups: each starts at a --flag."""
    groups = []
    for token in tokens:
        if token.startswith("--"):
            groups.append([token])
        elif groups:
            groups[-1].append(token)
        else:
            raise UsageError(f"{token!r} is not a run option (they start with --)")
    return groups


def uses(algo, group):
    """Whether `algo`'s script has this option and the algo uses it (td3-ensemble has none of BEL's own);
    a value the script refuses is that parser's one-line error."""
    script, extra = ALGOS[algo]
    if "--ensemble" in extra and group[0].split("=")[0] in bel.BEL_ONLY:
        return False
    _, unknown = importlib.import_module(script).build_parser().parse_known_args(group)
    return not unknown


SLURM_OPTIONS = ("--partition", "--time-min", "--cpus", "--gpus")


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args, rest = build_parser().parse_known_args(argv)
    # each once: two jobs of one grid must never share a run folder
    envs, args.envs = args.envs, list(dict.fromkeys(e for e in args.envs.split(",") if e))
    args.algos = list(dict.fromkeys(a for a in args.algos.split(",") if a))
    args.seeds = list(dict.fromkeys(parse_seeds(args.seeds)))
    unknown = [a for a in args.algos if a not in ALGOS]
    if unknown or not args.algos:
        raise UsageError(f"unknown algo {', '.join(unknown) or '(none)'}; choose from {', '.join(ALGOS)}")
    check_args(args, at_least_1=("parallel", "time_min", "cpus"), non_negative=("gpus",))
    slurm_only = [a.split("=")[0] for a in argv if a.split("=")[0] in SLURM_OPTIONS]
    if slurm_only and args.cluster != "slurm":
        raise UsageError(f"{slurm_only[0]} goes with --cluster slurm")
    if not args.envs:
        raise UsageError(f"--envs {envs!r} names no env; give ids such as HalfCheetah-v4,Walker2d-v4")
    for env in args.envs:
        make_env(env).close()  # one line for an unknown env, before any job starts
    scripts = sorted({ALGOS[a][0] for a in args.algos})
    args.options = {a: [] for a in args.algos}
    for group in split_options(rest):
        if group[0].split("=")[0] in GRID_OPTIONS:
            raise UsageError(f"{group[0]} is set by the grid; drop it")
        takers = [a for a in args.algos if uses(a, group)]
        if not takers:
            bel_only = "td3-ensemble" in args.algos and group[0].split("=")[0] in bel.BEL_ONLY
            raise UsageError(f"no run of this grid takes {' '.join(group)} ({', '.join(s + '.py' for s in scripts)}"
                             f"{'; td3-ensemble has no BRP, BTT or recombination' if bel_only else ''})")
        for a in takers:
            args.options[a] += group
    restarts = []
    for job in jobs(args):
        if status(job.run_dir) != "new":
            check_settings(job)
        if status(job.run_dir) == "restart":
            restarts.append(job.run_dir)
    # Each new run's own checks (ranges, --device) before any job starts; with SLURM each job makes them where
    # it runs. Their warnings are printed once, not once per run.
    if args.cluster == "local":
        warnings = io.StringIO()
        with contextlib.redirect_stderr(warnings):
            for job in (j for j in jobs(args) if status(j.run_dir) in ("new", "restart")):
                try:
                    importlib.import_module(job.script).parse_args(job.argv + ["--run-dir", job.run_dir])
                except UsageError as e:
                    raise UsageError(f"{os.path.basename(job.run_dir)}: {e}") from None
        for line in dict.fromkeys(warnings.getvalue().splitlines()):
            print(line, file=sys.stderr, flush=True)
    for run_dir in restarts:  # once no check can refuse the grid
        print(f"{run_dir} holds evaluations but no checkpoint.pt: it starts over", file=sys.stderr, flush=True)
    return args


RUN_NEUTRAL = ("out", "run_dir", "resume", "threads", "play", "episodes", "video", "video_steps")  # same run either way


def check_settings(job):
    """A folder that holds a run, finished or to resume, must hold this job's: the same settings (the
    thread count aside), or the grid would count or continue another run as its own."""
    module = importlib.import_module(job.script)
    asked = vars(module.build_parser().parse_args(job.argv))
    held = vars(settings_of(module.build_parser, load_config(job.run_dir), job.run_dir, None))
    unused = ({f[2:].replace("-", "_") for f in bel.BEL_ONLY} if held.get("ensemble")  # no settings of such a run
              else {"brp_step"} if held.get("brp_max_delta") == 0 else set())
    differ = [k for k in asked if k not in RUN_NEUTRAL and k not in unused and asked[k] != held[k]]
    if differ:
        def flag(k, v):
            name = "--" + k.replace("_", "-")
            return (name if v else f"no {name}") if isinstance(v, bool) else \
                f"{name} {','.join(map(str, v)) if isinstance(v, tuple) else v}"
        raise UsageError(f"{job.run_dir} holds a run with {', '.join(flag(k, held[k]) for k in differ)}, where this grid "
                         f"gives {', '.join(flag(k, asked[k]) for k in differ)}: give another --out, or the run's settings")


class Job:
    """One (env, seed, algo) run. Calling it again continues the same folder: done runs return at
    once, runs with a checkpoint resume, others start. On preemption or timeout submitit calls
    `checkpoint`, which requeues this same job."""

    def __init__(self, script, argv, run_dir):
        self.script, self.argv, self.run_dir = script, argv, run_dir

    def __call__(self):
        quiet_known_warnings()
        module = importlib.import_module(self.script)
        state = status(self.run_dir)
        try:
            if state == "resume":
                module.main(["--resume", self.run_dir])
            elif state in ("new", "restart"):
                if os.path.exists(self.run_dir):  # no checkpoint to continue from; the grid checked its settings
                    fd = lock_run_dir(self.run_dir)  # refused if a live run is writing it
                    if fd is not None:
                        os.close(fd)
                    print(f"{self.run_dir} has no checkpoint: starting it afresh", flush=True)
                    shutil.rmtree(self.run_dir)
                module.main(self.argv + ["--run-dir", self.run_dir])
        except SystemExit as e:  # the script has printed its one-line error; submitit records an exception at once
            if e.code:
                raise RuntimeError(f"{self.script}.py exited with code {e.code}") from None
        return self.run_dir

    def checkpoint(self, *args, **kwargs):
        import submitit
        return submitit.helpers.DelayedSubmission(self)


def status(run_dir):
    """'done' (its last evaluation reached --total-steps), 'resume' (a checkpoint), 'restart' (evaluations
    but no checkpoint: a run of these settings starts over) or 'new' (no folder, or one killed before
    its first evaluation)."""
    import csv
    import json
    rows = []
    try:
        with open(os.path.join(run_dir, "eval.csv")) as f:
            rows = list(csv.DictReader(f))
        with open(os.path.join(run_dir, "config.json")) as f:
            total = json.load(f)["total_steps"]
        if rows and int(rows[-1]["steps"]) >= total:
            return "done"
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        return "resume"
    return "restart" if rows else "new"


def jobs(args):
    for env in args.envs:
        for algo in args.algos:
            script, extra = ALGOS[algo]
            for seed in args.seeds:
                run_dir = os.path.join(args.out, f"{env}__{algo}__seed{seed}")
                yield Job(script, ["--env", env, "--seed", str(seed), *args.options[algo], *extra], run_dir)


def executor(args):
    import submitit
    # Each job unpickles a Job and imports the scripts: from this folder, whatever the working directory.
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    here = os.path.dirname(os.path.abspath(__file__))
    if here not in paths:
        os.environ["PYTHONPATH"] = os.pathsep.join([here, *paths])
    folder = os.path.join(args.out, "submitit", "%j")
    if args.cluster == "local":
        ex = submitit.LocalExecutor(folder=folder)
        ex.update_parameters(timeout_min=LOCAL_TIMEOUT_MIN)  # submitit's local default is 2 minutes
        return ex
    try:
        ex = submitit.AutoExecutor(folder=folder, cluster="slurm")
    except RuntimeError as e:  # submitit's check for srun
        raise UsageError(f"--cluster slurm needs SLURM here ({e}); use --cluster local") from None
    ex.update_parameters(timeout_min=args.time_min, cpus_per_task=args.cpus, gpus_per_node=args.gpus or None,
                         slurm_array_parallelism=args.parallel, name="bel-sweep",
                         **({"slurm_partition": args.partition} if args.partition else {}))
    return ex


def sweep(args):
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot make the sweep's folder --out {args.out} ({e.strerror}); give another --out") from None
    ex = executor(args)  # first: where SLURM is missing, its one line is all that is printed
    todo = [job for job in jobs(args) if status(job.run_dir) != "done"]
    total = len(args.envs) * len(args.algos) * len(args.seeds)
    print(f"sweep of {total} runs in {args.out}: {total - len(todo)} done, {len(todo)} to run ({args.cluster})",
          flush=True)
    if args.cluster == "slurm":
        submitted = ex.submit_array(todo) if todo else []
        for job, s in zip(todo, submitted):
            print(f"  {os.path.basename(job.run_dir)}: SLURM job {s.job_id}", flush=True)
        print("submitted; run the same command again once they are done for the table", flush=True)
        return
    running, failed, stopping = [], [], []

    def ctrl_c(signum, frame):  # the terminal's Ctrl-C reaches the running jobs too: each stops safely by itself
        if stopping:
            raise KeyboardInterrupt
        stopping.append(True)
        print("\nCtrl-C: each running job stops after its iteration with a checkpoint, and no other starts "
              "(Ctrl-C again quits at once)", flush=True)

    previous = signal.signal(signal.SIGINT, ctrl_c)
    try:
        while (todo and not stopping) or running:
            while todo and not stopping and len(running) < args.parallel:
                job = todo.pop(0)
                running.append((job, submit(ex, job)))
            time.sleep(0.5)
            for job, s in [r for r in running if r[1].done()]:
                running.remove((job, s))
                try:
                    s.result()
                    print(f"  {os.path.basename(job.run_dir)}: {status(job.run_dir)}", flush=True)
                except Exception as e:  # the job's own one-line error is in its log
                    failed.append(os.path.basename(job.run_dir))
                    print(f"  {failed[-1]}: failed ({job_error(s, job, e)}); log in {s.paths.stderr}", flush=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    plot_error = plot(args)
    problems = ([f"{len(failed)} of {total} runs failed ({', '.join(failed)}): each one's error is above and in its "
                 "log; fix it and run the same command again"] if failed else []) + ([plot_error] if plot_error else [])
    if problems:
        raise RunError("; ".join(problems))
    if stopping:
        left = sum(status(job.run_dir) != "done" for job in jobs(args))
        print(f"stopped with {left} of {total} runs to finish; run the same command again to continue them", flush=True)


def submit(ex, job):
    """ex.submit(job), whose submitit controller starts with SIGINT ignored: a Ctrl-C in the terminal then
    reaches the job itself, which stops after its iteration, and not the controller, which would kill it
    (and print its traceback). The job sets its own Ctrl-C handler."""
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return ex.submit(job)
    finally:
        signal.signal(signal.SIGINT, handler)


def job_error(submitted, job, e):
    """A failed job's one-line error: the script's own ("bel.py: error: ..."), else the last line of its log."""
    log = (submitted.stderr() or "").strip().splitlines()
    own = [line for line in log if line.startswith(f"{job.script}.py: error: ")]
    return own[-1] if own else log[-1] if log else str(e).strip().splitlines()[0]


def plot(args):
    """plot.py over the finished runs; what stopped it, if anything did."""
    import plot as plot_py
    runs = [job.run_dir for job in jobs(args) if status(job.run_dir) == "done"]
    if not runs:
        print("no finished runs to tabulate", flush=True)
        return None
    try:
        plot_py.main([*runs, "--out", args.out])
    except SystemExit as e:  # without matplotlib plot.py has said so, and results.md is written
        if isinstance(e.code, str):  # a run folder it cannot read: no table
            return f"plot.py could not tabulate the finished runs: {e.code.removeprefix('plot.py: error: ')}"
    return None


def main(argv=None):
    quiet_known_warnings()
    cli("sweep.py", sweep, cli("sweep.py", parse_args, argv), resume="run the same command again to continue")


if __name__ == "__main__":
    main()
