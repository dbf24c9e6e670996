"""Plots and tables from run folders: learning curves (like Figure 4), final and best returns
(like Appendix Table 1), BTT's diversity picture (Appendix Figure 1(b)) and the center's largest
weight against env steps (what BRP's step does to it).

    python plot.py runs/* [--out results] [--until ENV_STEPS | --until-updates N] [--weights-also OLDER_RUNS...]
    python plot.py runs/* --compare bel td3-ensemble [--thresholds 3000,5000] [--until ENV_STEPS | --until-updates N]
    python plot.py runs/* --mechanisms [--until ENV_STEPS | --until-updates N]

Runs are grouped by env and algorithm (config.json), a group per network size where one algorithm
ran at several, and the seeds of a group must share their settings (lambda, lr, ...); curves are
mean +- std over seeds. The markdown table needs nothing beyond numpy; the PNGs need matplotlib
(pip install matplotlib).
"""
import argparse
import csv
import json
import math
import os
import re
import sys
from collections import defaultdict

import numpy as np


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def finite(text):
    """A float that the scripts can write: they stop a run at its first NaN or infinite value."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def finite_or_empty(text):
    """A number the scripts wrote, or nothing where there was none to write (no BRP step, say)."""
    return text if text == "" else finite(text)


# What BRP's step measured and each offspring's return (population.csv; not in older runs, and no step
# where there is no BRP): read by --mechanisms where they are there.
MEASURED = ("brp_divergence_heldout", "brp_max_step", "brp_low_sens_share", "return")
# The columns plot.py reads from each of a run's CSVs, and the type each holds (population.csv's are
# all empty in generation 0, which has no targets).
COLUMNS = {"eval.csv": {"steps": int, "generation": int, "updates": int, "wall_time": finite, "return_mean": finite},
           "population.csv": {"generation": int, "brp_target": finite, "brp_divergence": finite, "btt_target": finite,
                              "trained_divergence": finite},
           "generations.csv": {"generation": int, "env_steps": int}}


def read_run_csv(path):
    """A run's CSV, each column plot.py reads there checked: present, and a number."""
    name, rows = os.path.basename(path), read_csv(path)
    for i, row in enumerate(rows, start=2):
        if None in row or None in row.values():
            raise ValueError(f"{name} line {i} has {'more' if None in row else 'fewer'} fields than its header")
        measured = {k: finite_or_empty for k in row if name == "population.csv" and k in MEASURED}
        checks = {**COLUMNS[name], **measured,
                  **{k: finite for k in row if k.startswith("center_max_w") or k == "center_rare_units"}}
        if name == "population.csv" and all(row.get(c) == "" for c in COLUMNS[name] if c != "generation"):
            checks = {"generation": int, **measured}
        for column, kind in checks.items():
            value = row.get(column)
            try:
                kind(value)
            except (TypeError, ValueError):
                raise ValueError(f"{name} line {i}: {column} is {value!r}") from None
    return rows


def label(cfg):
    """The algorithm, with the Figure 3 ablation it runs, if any, BRP's step where it is not the
    default, and bf16 for --matmul bf16: 'bel', 'bel (no BRP)', 'bel (literal eq. 6)', 'td3 (bf16)', ...
    Runs from before --brp-step took eq. 6 literally, so a config.json without it names the literal step."""
    algo, tags = cfg.get("algo", "bel"), []
    if algo == "bel":
        brp = cfg["brp_max_delta"] > 0
        step = cfg.get("brp_step", "literal")
        tags = [t for t, on in (("no BRP", not brp), ("no BTT", cfg["alpha"] == 0), ("distill", cfg["recombine"] == "distill"),
                                ("literal eq. 6", brp and step == "literal"), ("Sens floor", brp and step == "floor")) if on]
    if cfg.get("matmul") == "bf16":
        tags.append("bf16")
    return f"{algo} ({', '.join(tags)})" if tags else algo


def code(cfg):
    """The commits that wrote a run (config.json's "git", then any "resumed_with"), short, with
    "+dirty" for a tree with uncommitted changes."""
    return [c["commit"][:7] + ("+dirty" if c["dirty"] else "")
            for c in ([cfg["git"]] if "git" in cfg else []) + cfg.get("resumed_with", []) if "commit" in c]


def format_seeds(seeds):
    """The seeds as sweep.py's --seeds takes them: 0-2 for a range, 0,3,7 otherwise."""
    seeds = sorted(seeds)
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


def format_hours(seconds):
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def config_problem(cfg):
    """What plot.py cannot read in a run's config.json, or None: each key it reads must hold what the
    training scripts write there."""
    def text(x):
        return isinstance(x, str)

    def number(x):
        return type(x) in (int, float)

    def count(x, least=0):
        return type(x) is int and x >= least

    def commit(c, known=True):  # a resume's entry names no commit where git was not there
        return isinstance(c, dict) and (not known and "commit" not in c or
                                        text(c.get("commit")) and type(c.get("dirty")) is bool)

    needed = {"env": (text, "a string"), "seed": (count, "a whole number >= 0"),
              "eval_every": (lambda x: count(x, 1), "a whole number >= 1")}
    optional = {"algo": (text, "a string"), "total_steps": (lambda x: count(x, 1), "a whole number >= 1"),
                "matmul": (text, "a string"), "git": (commit, "a commit and whether it was dirty"),
                "n_offspring": (lambda x: count(x, 1), "a whole number >= 1"),
                "hidden": (lambda x: isinstance(x, list) and len(x) > 0 and all(count(v, 1) for v in x),
                           "a list of layer sizes"),
                "resumed_with": (lambda x: isinstance(x, list) and all(commit(c, known=False) for c in x),
                                 "a list of commits")}
    if cfg.get("algo", "bel") != "td3":
        needed["n_offspring"] = (lambda x: count(x, 1), "a whole number >= 1")
    if cfg.get("algo", "bel") == "bel":
        needed.update({"alpha": (number, "a number"), "brp_max_delta": (number, "a number"),
                       "recombine": (text, "a string")})
        optional["brp_step"] = (text, "a string")
    missing = [k for k in needed if k not in cfg]
    if missing:
        return f"has no {', '.join(missing)}"
    for key, (ok, what) in {**needed, **optional}.items():
        if key in cfg and not ok(cfg[key]):
            return f"has {key} {json.dumps(cfg[key])}, where the run wrote {what}"
    return None


def learners(cfg):
    """How many learners share the run's updates: each of eval.csv's updates is one batched step of
    all n_offspring learners (BEL, TD3-Ensemble), or one of TD3's."""
    return 1 if cfg.get("algo", "bel") == "td3" else cfg["n_offspring"]


def load_run(path, until=None, until_updates=None):
    """A run folder as a dict: env, algo, seed, eval grid steps and returns, gradient updates in all
    (of every learner), population rows. With `until`, the run as it stood at that many env steps: its
    evaluations up to that grid step, and the generations finished by then; with `until_updates`, at
    its last evaluation with at most that many updates in all. The final center.pt is then not the
    run's, so it is left out."""
    pop_path, gen_path = os.path.join(path, "population.csv"), os.path.join(path, "generations.csv")
    try:
        with open(os.path.join(path, "config.json")) as f:
            cfg = json.load(f)
        if not isinstance(cfg, dict):
            raise ValueError("config.json is not a JSON object")
        problem = config_problem(cfg)
        if problem:
            raise ValueError(f"config.json {problem}")
        rows = read_run_csv(os.path.join(path, "eval.csv"))
        population = read_run_csv(pop_path) if os.path.exists(pop_path) else []
        generations = read_run_csv(gen_path) if os.path.exists(gen_path) else []
    except (OSError, ValueError) as e:
        raise SystemExit(f"plot.py: error: {path} is not a complete run folder ({e}); copy it again from its run")
    # Evaluations happen when a multiple of eval_every is crossed, and at the end: label each by that
    # multiple, and the last by --total-steps, which need not be one.
    every, total = cfg["eval_every"], cfg.get("total_steps")

    def grid(row):
        steps = int(row["steps"])
        return total if total is not None and steps >= total else steps // every * every

    def kept(row):
        return grid(row) <= until if until_updates is None else int(row["updates"]) * learners(cfg) <= until_updates

    cut = (until is not None or until_updates is not None) and bool(rows) and not kept(rows[-1])
    if cut:
        rows = [r for r in rows if kept(r)]
        if not rows:
            budget = f"--until {until}" if until_updates is None else f"--until-updates {until_updates}"
            raise SystemExit(f"plot.py: error: {path} has no evaluation at or before {budget}")
        last = int(rows[-1]["generation"])  # the generation under way then, kept as a resume keeps it
        population = [r for r in population if int(r["generation"]) < last]
        generations = [g for g in generations if int(g["generation"]) <= last]
    steps = np.array([grid(r) for r in rows])
    return {"path": path, "env": cfg["env"], "algo": label(cfg), "seed": cfg["seed"], "code": code(cfg), "config": cfg,
            "steps": steps, "returns": np.array([float(r["return_mean"]) for r in rows]),
            "updates": np.array([int(r["updates"]) * learners(cfg) for r in rows], dtype=np.int64),
            "wall_time": float(rows[-1]["wall_time"]) if rows else float("nan"),
            "population": population, "generations": generations, "center": None if cut else center_widths(path),
            "cut": cut}


def center_widths(path):
    """The largest |w| of each weight matrix in the run's center.pt, in its order (None without one or torch)."""
    center = os.path.join(path, "center.pt")
    try:
        import torch
    except ImportError:
        return None
    if not os.path.exists(center):
        return None
    try:
        state = torch.load(center, map_location="cpu")
        return [v.abs().max().item() for k, v in state.items() if k.endswith("weight")]
    except Exception as e:
        raise SystemExit(f"plot.py: error: {center} cannot be read ({type(e).__name__}); copy it again from its run")


# The settings that make an experiment, beyond those its label names (and the network size, which
# group_runs adds to it where it varies): the seeds of one table row must share them.
SETTINGS = ("batch_size", "lr", "n_offspring", "eval_every", "eval_episodes", "max_episode_steps",
            "warmup_steps", "start_steps", "policy_delay", "buffer_size", "brp_states", "brp_max_delta",
            "btt_max_delta", "alpha", "sigma", "gamma", "tau", "expl_noise", "policy_noise", "noise_clip")


def in_order(label):
    """A sort key that reads the numbers in a label as numbers: 'bel (8-8)' before 'bel (16-16)'."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", label)]


def with_size(algo, hidden):
    """The label with the network's layer sizes among its tags: 'bel (64-64)', 'bel (literal eq. 6, 256-256)'."""
    size = "-".join(map(str, hidden))
    return f"{algo[:-1]}, {size})" if algo.endswith(")") else f"{algo} ({size})"


def group_runs(runs):
    """Runs by env and label (seeds of one experiment); where one label on one env ran at several
    network sizes, a row per size, the size in its label (network size is what such runs compare).
    Runs of one row whose other settings differ are refused rather than averaged. --total-steps may
    differ: --until reads runs at one budget."""
    sizes = defaultdict(set)
    for run in runs:
        sizes[(run["env"], run["algo"])].add(json.dumps(run["config"].get("hidden")))
    groups = defaultdict(list)
    for run in runs:
        if len(sizes[(run["env"], run["algo"])]) > 1:
            if "hidden" not in run["config"]:
                raise SystemExit(f"plot.py: error: {run['path']}/config.json has no hidden, and other {run['algo']} runs "
                                 f"on {run['env']} ran at other sizes; give plot.py the runs of one size")
            run = {**run, "algo": with_size(run["algo"], run["config"]["hidden"])}
        groups[(run["env"], run["algo"])].append(run)
    for (env, algo), group in groups.items():
        for key in SETTINGS:
            values = {json.dumps(r["config"][key]) for r in group if key in r["config"]}
            if len(values) > 1:
                raise SystemExit(f"plot.py: error: the {algo} runs on {env} differ in {key} ({', '.join(sorted(values))}); "
                                 "give plot.py one setting at a time")
        seen = {}
        for r in group:  # a run copied twice (into two folders) would count twice
            if r["seed"] in seen:
                raise SystemExit(f"plot.py: error: {seen[r['seed']]} and {r['path']} are both the {algo} run on {env} of "
                                 f"seed {r['seed']}: give one of them")
            seen[r["seed"]] = r["path"]
    return dict(sorted(groups.items(), key=lambda item: (item[0][0], in_order(item[0][1]))))


def returns_at(runs, steps):
    """Each run's return at each of these steps: seeds x steps."""
    return np.array([[r["returns"][r["steps"] == s][-1] for s in steps] for r in runs])


def curve(runs):
    """Steps evaluated in every seed, with the mean and std of the return over seeds."""
    common = sorted(set.intersection(*(set(r["steps"].tolist()) for r in runs)))
    values = returns_at(runs, common)
    return np.array(common), values.mean(0), values.std(0)


def table(groups):
    """Markdown: each group's seeds, final (last evaluation) and best returns, mean +- std over seeds
    (ddof 0), each seed's final in seed order, the mean wall time per run, and the commits behind it.
    Seeds whose last evaluations lie at different env steps (a run under way) show the range there."""
    lines = ["| env | algorithm | seeds | env steps | final return | best return | final per seed | "
             "wall time per run | code |", "|---|---|---|---|---|---|---|---|---|"]
    for (env, algo), runs in groups.items():
        runs = sorted(runs, key=lambda r: r["seed"])
        final = np.array([r["returns"][-1] for r in runs])
        best = np.array([r["returns"].max() for r in runs])
        last = sorted({int(r["steps"][-1]) for r in runs})
        steps = f"{last[0]}-{last[-1]}" if len(last) > 1 else last[0]
        commits = list(dict.fromkeys(c for r in runs for c in r["code"])) or ["not recorded"]
        seeds = format_seeds(r["seed"] for r in runs)
        lines.append(f"| {env} | {algo} | {seeds} | {steps} | {final.mean():.1f} ± {final.std():.1f} | "
                     f"{best.mean():.1f} ± {best.std():.1f} | {' / '.join(f'{x:.1f}' for x in final)} | "
                     f"{format_hours(np.mean([r['wall_time'] for r in runs]))} | {', '.join(commits)} |")
    return "\n".join(lines)


def compare(groups, a, b, thresholds=()):
    """Label a against label b on each env where both ran, as the README's claims read them: at how
    many evaluations that both have a's seed mean is above b's (strictly), and the same seed for seed;
    Welch's t of the finals (sample variances, where each has two seeds or more); at the shared
    evaluations, how often a's seed mean is above every seed of b or below every one, and every seed of a above
    every seed of b or below, and the means over them; and, per seed, the first evaluation at or
    above each threshold. Lines of text."""
    def wins(steps_a, returns_a, steps_b, returns_b):  # at the steps both evaluated, in order
        both = np.intersect1d(steps_a, steps_b)
        return returns_a[np.isin(steps_a, both)] > returns_b[np.isin(steps_b, both)]

    def above(*curves):
        won = wins(*curves)
        return f"{np.count_nonzero(won)} of {len(won)}"

    def last_above(*curves):  # the evaluations at the end where a has been above throughout
        won = wins(*curves)
        return len(won) - (np.flatnonzero(~won)[-1] + 1 if (~won).any() else 0)

    def firsts(run):
        at = [next((k for k, v in zip(run["steps"].tolist(), run["returns"]) if v >= th), None) for th in thresholds]
        return " / ".join("never" if k is None else f"{k // 1000}k" if k % 1000 == 0 else str(k) for k in at)

    lines = []
    for env in sorted({e for e, _ in groups}):
        if (env, a) not in groups or (env, b) not in groups:
            continue
        ra, rb = groups[(env, a)], groups[(env, b)]
        (steps_a, mean_a, _), (steps_b, mean_b, _) = curve(ra), curve(rb)
        line = (f"{env}: {a} above {b} at {above(steps_a, mean_a, steps_b, mean_b)} evaluations (seed means), at each "
                f"of the last {last_above(steps_a, mean_a, steps_b, mean_b)}")
        seeds = sorted({r["seed"] for r in ra} & {r["seed"] for r in rb})
        pairs = [tuple(next(r for r in runs if r["seed"] == s) for runs in (ra, rb)) for s in seeds]
        if len(seeds) > 1:
            line += f"; seed for seed ({format_seeds(seeds)}): " + " / ".join(
                above(x["steps"], x["returns"], y["steps"], y["returns"]) for x, y in pairs)
        lines.append(line)
        fa, fb = np.array([r["returns"][-1] for r in ra]), np.array([r["returns"][-1] for r in rb])
        line = f"{env}: finals {fa.mean():.1f} ± {fa.std():.1f} against {fb.mean():.1f} ± {fb.std():.1f}"
        se = math.sqrt(fa.var(ddof=1) / len(fa) + fb.var(ddof=1) / len(fb)) if len(fa) > 1 and len(fb) > 1 else 0.0
        lines.append(line + (f", Welch's t {(fa.mean() - fb.mean()) / se:.2f}" if se > 0 else ""))
        both = np.intersect1d(steps_a, steps_b)
        if len(both):
            va, vb = returns_at(ra, both), returns_at(rb, both)
            mean, count = va.mean(0), np.count_nonzero
            lines.append(f"{env}: at the {len(both)} shared evaluations, {a}'s seed mean above every {b} seed at "
                         f"{count(mean > vb.max(0))}, below every one at {count(mean < vb.min(0))}; every {a} seed "
                         f"above every {b} seed at {count(va.min(0) > vb.max(0))}, below at "
                         f"{count(va.max(0) < vb.min(0))}; mean over them {mean.mean():.1f} against {vb.mean():.1f}")
        if thresholds:
            levels = " / ".join(f"{th:g}" for th in thresholds)
            lines += [f"{env}, seed {s}: first at or above {levels}: {a} {firsts(x)}, {b} {firsts(y)}" for s, (x, y) in zip(seeds, pairs)]
    return lines


EPS = 5e-3  # brp.brp's eps, which bel.py keeps: each BRP offspring's divergence is within it of its target


def ranks(x):
    """Spearman's ranks: each value's position in sorted order, tied values given the mean of theirs."""
    ordered = np.sort(x)
    return np.array([np.flatnonzero(ordered == v).mean() for v in x])


def mechanisms(run):
    """What each mechanism did in a BEL run, from its population.csv and generations.csv: BRP
    (Algorithm 1: divergence on its search states against the target, on held-out states, the step's
    largest entry and its share on the least sensitive 1% of parameters), BTT (eq. 8: divergence after
    training against its target), which offspring the rank weights favour (Spearman's rank correlation of
    return with each target within a generation, mean +- s.e. over generations) and the center at its
    last generation (for TD3 and TD3-Ensemble, center.pt's). Lines of text."""
    rows = [r for r in run["population"] if r["brp_target"] != ""]
    name = f"{run['path']} ({run['env']}, {run['algo']}, seed {run['seed']})"
    center = []
    if run["generations"]:
        last = run["generations"][-1]
        widths = [float(last[k]) for k in sorted((k for k in last if k.startswith("center_max_w")),
                                                 key=lambda k: int(k[len("center_max_w"):]))]
        parts = ([f"largest |w| per layer {' / '.join(f'{w:.3g}' for w in widths)}"] if widths else []) + (
            [f"rare units on BRP's states {float(last['center_rare_units']):.1%}"] if last.get("center_rare_units") else [])
        center = [f"  center at {last['env_steps']} env steps: {'; '.join(parts)}"] if parts else []
    elif run["center"] is not None:
        center = [f"  center.pt: largest |w| per layer {' / '.join(f'{w:.3g}' for w in run['center'])}"]
    if not rows:
        return [f"{name}: no BRP or BTT targets", *center]

    def column(key):  # None where the run did not write it (older runs, or no BRP step to measure)
        values = [r.get(key) or "" for r in rows]
        return np.array([float(v) for v in values]) if all(values) else None

    target, reached, heldout, step, low = map(column, ("brp_target", "brp_divergence", "brp_divergence_heldout",
                                                       "brp_max_step", "brp_low_sens_share"))
    btt, trained, returns = map(column, ("btt_target", "trained_divergence", "return"))
    generation = np.array([int(r["generation"]) for r in rows])
    lines = [f"{name}: {len(set(generation))} generations with targets, {len(rows)} offspring"]
    if target.max() > 0:
        miss = np.abs(reached - target)
        brp = f"  BRP: {np.count_nonzero(miss <= EPS)} of {len(rows)} within {EPS:g} of the target (largest miss {miss.max():.5f})"
        if heldout is not None:
            ratio, wide = heldout[target > 0] / target[target > 0], target > 0.05
            some = f" of the {len(ratio)} with a target above 0" if len(ratio) < len(rows) else ""
            brp += (f"; held-out divergence / target {np.median(ratio):.2f} at the median{some} "
                    f"({ratio.min():.2f}-{ratio.max():.2f})")
            if wide.any():
                wide_ratio = heldout[wide] / target[wide]
                brp += (f", {np.median(wide_ratio):.2f} ({wide_ratio.min():.2f}-{wide_ratio.max():.2f}) over the "
                        f"{np.count_nonzero(wide)} with a target above 0.05")
        if step is not None:
            brp += (f"; largest step {np.median(step):.3g} at the median ({step.max():.3g} at most), share on the least "
                    f"sensitive 1% {np.median(low):.1%} at the median ({low.max():.1%} at most)")
        lines.append(brp)
    else:
        lines.append("  BRP: none (every target 0)")
    corr = f"correlation {np.corrcoef(btt, trained)[0, 1]:.3f}, " if np.ptp(btt) > 0 and np.ptp(trained) > 0 else ""
    lines.append(f"  BTT: divergence after training against its target, {corr}mean |trained - target| "
                 f"{np.abs(trained - btt).mean():.3f}")
    chosen = [m for m in (generation == g for g in sorted(set(generation))) if m.sum() > 1]
    if returns is not None and chosen:
        def spearman(values):  # undefined in a generation where the returns or the targets are all equal
            rho = np.array([np.corrcoef(ranks(returns[m]), ranks(values[m]))[0, 1] for m in chosen
                            if np.ptp(returns[m]) > 0 and np.ptp(values[m]) > 0])
            if not len(rho):
                return "undefined (no generation where both vary)"
            se = f" ± {rho.std(ddof=1) / math.sqrt(len(rho)):.2f}" if len(rho) > 1 else ""
            some = f" (in {len(rho)} of {len(chosen)} generations; in the others one of them is constant)"
            return f"{rho.mean():.2f}{se}" + (some if len(rho) < len(chosen) else "")

        near = sum(returns[m].argmax() == btt[m].argmin() for m in chosen)
        far = sum(returns[m].argmax() == btt[m].argmax() for m in chosen)
        brp_part = f"the BRP target {spearman(target)}, " if target.max() > 0 else ""
        lines.append(f"  returns: rank correlation within a generation with {brp_part}the BTT target {spearman(btt)}; best "
                     f"return at the lowest BTT target in {near} of {len(chosen)} generations, at the highest in {far}")
    elif returns is not None:
        lines.append("  returns: one offspring per generation, none to rank")
    return lines + center


def plot_curves(plt, groups, path):
    envs = sorted({env for env, _ in groups})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for (e, algo), runs in groups.items():
            if e != env:
                continue
            steps, mean, std = curve(runs)
            seeds = format_seeds(r["seed"] for r in runs)
            ax.plot(steps, mean, label=f"{algo} (seed{'s' if len(runs) > 1 else ''} {seeds})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ax.set(title=env, xlabel="env steps (all offspring and warm-up)", ylabel="evaluation return")
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")  # 50k, not 50000 run into its neighbours
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)  # a sweep or a test draws many: pyplot keeps every open figure


def plot_diversity(plt, runs, path):
    """Achieved against target divergence, per offspring and generation, one colour per env and
    algorithm (alpha = 1 against alpha = 0 is App. Fig. 1(b)): BRP after perturbation, BTT after
    training. Points on the diagonal mean the population is spread as targeted."""
    rows = defaultdict(list)
    for run in runs:
        rows[f"{run['env']}: {run['algo']}"] += [r for r in run["population"] if r["btt_target"] not in ("", "nan")]
    rows = {name: group for name, group in sorted(rows.items(), key=lambda item: in_order(item[0])) if group}
    if not rows:
        return False
    legend_rows = (len(rows) + 2) // 2  # the groups and the diagonal, two to a row, below the panels
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8 + 0.25 * legend_rows))
    for ax, (target, achieved, title) in zip(axes, [("brp_target", "brp_divergence", "BRP (eq. 6, Algorithm 1)"),
                                                    ("btt_target", "trained_divergence", "BTT (eq. 8) after training")]):
        top = 1e-3
        for name, group in rows.items():
            x = np.array([float(r[target]) for r in group])
            y = np.array([float(r[achieved]) for r in group])
            ax.scatter(x, y, s=8, alpha=0.5, label=name)
            top = max(top, x.max(), y.max())
        ax.plot([0, top], [0, top], "k--", lw=1, label="achieved = target")
        ax.set(title=title, xlabel="target divergence", ylabel="achieved divergence (eq. 7)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8)
    fig.tight_layout(rect=(0, 0.25 * legend_rows / fig.get_figheight() + 0.02, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)  # a sweep or a test draws many: pyplot keeps every open figure
    return True


def plot_center_weights(plt, runs, path):
    """The center's largest |w| (over its layers, log scale) against env steps: per generation from
    generations.csv, or one point from center.pt for runs written before it existed. Returns
    whether there was anything to draw."""
    runs = [r for r in runs if r["algo"].startswith("bel") and (r["generations"] or r["center"] is not None)]
    if not runs:
        return False
    envs = sorted({r["env"] for r in runs})
    algos = sorted({r["algo"] for r in runs}, key=in_order)
    colors = dict(zip(algos, plt.rcParams["axes.prop_cycle"].by_key()["color"] * len(algos)))
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs):
        drawn = set()
        for r in sorted((r for r in runs if r["env"] == env), key=lambda r: (in_order(r["algo"]), r["seed"])):
            name = None if r["algo"] in drawn else r["algo"]
            drawn.add(r["algo"])
            if r["generations"]:
                steps = [int(g["env_steps"]) for g in r["generations"]]
                largest = [max(float(v) for k, v in g.items() if k.startswith("center_max_w")) for g in r["generations"]]
                ax.plot(steps, largest, color=colors[r["algo"]], lw=1, label=name)
            else:
                ax.scatter([r["steps"][-1]], [max(r["center"])], color=colors[r["algo"]], marker="x",
                           label=name and f"{name}: final center.pt")
        ax.set(title=env, xlabel="env steps (all offspring and warm-up)", ylabel="center's largest |w|", yscale="log")
        ax.set_xlim(left=0)
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)  # a sweep or a test draws many: pyplot keeps every open figure
    return True


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="run folders written by bel.py or td3_baseline.py")
    p.add_argument("--out", default="results", help="folder for results.md and the PNGs (default: results)")
    p.add_argument("--weights-also", nargs="+", default=[], metavar="RUN_DIR",
                   help="more runs for center_weights.png only (earlier BEL runs to compare), not in the table or curves")
    p.add_argument("--until", type=int, default=None, metavar="ENV_STEPS",
                   help="read the runs as they stood at this many env steps (their evaluations up to that grid "
                        "step): runs of different lengths compared at one budget")
    p.add_argument("--until-updates", type=int, default=None, metavar="N",
                   help="read the runs as they stood at their last evaluation with at most N gradient updates in all "
                        "(each learner's: BEL's and TD3-Ensemble's n_offspring, TD3's one): runs compared per "
                        "gradient step")
    p.add_argument("--compare", nargs=2, metavar=("LABEL", "OTHER"),
                   help="print how the row LABEL (e.g. 'bel') compares with OTHER (e.g. 'td3-ensemble') on each env "
                        "instead of the table: evaluations with the higher seed mean, Welch's t of the finals, "
                        "evaluations above or below every seed, the means over them; writes no file")
    p.add_argument("--thresholds", default=None, metavar="R1,R2,...",
                   help="with --compare: the first evaluation of each seed at or above each of these returns")
    p.add_argument("--mechanisms", action="store_true",
                   help="print what BRP, BTT and the rank weights did in each BEL run (population.csv, "
                        "generations.csv), and each run's center, instead of the table; writes no file")

    def usage_error(message):  # one line, as every script here
        print(f"plot.py: error: {message}", file=sys.stderr)
        sys.exit(2)

    p.error = lambda message: usage_error(f"{message} (see python plot.py --help)")
    args = p.parse_args(argv)
    for paths, where in ((args.runs, ""), (args.weights_also, " to --weights-also")):
        real = [os.path.realpath(path) for path in paths]
        twice = [path for k, path in enumerate(paths) if real[k] in real[:k]]
        if twice:
            usage_error(f"{twice[0]} is given twice{where}: each run counts once")
    if args.until is not None and args.until <= 0:
        usage_error(f"--until must be a positive number of env steps, got {args.until}")
    if args.until_updates is not None and args.until_updates <= 0:
        usage_error(f"--until-updates must be a positive number of gradient updates, got {args.until_updates}")
    if args.until is not None and args.until_updates is not None:
        usage_error("--until and --until-updates each set the budget: give one")
    if args.thresholds is not None and not args.compare:
        usage_error("--thresholds goes with --compare LABEL OTHER")
    try:
        thresholds = [finite(x) for x in args.thresholds.split(",")] if args.thresholds is not None else []
    except ValueError:
        usage_error(f"--thresholds takes returns separated by commas, such as 3000,5000, got {args.thresholds!r}")
    if args.compare and args.weights_also:
        usage_error("--weights-also goes with the plots, not with --compare")
    if args.mechanisms and (args.compare or args.weights_also):
        usage_error(f"--mechanisms goes alone, not with {'--compare' if args.compare else '--weights-also'}")
    if args.compare and args.compare[0] == args.compare[1]:
        usage_error(f"--compare takes two different rows, got {args.compare[0]!r} twice")
    for path in args.runs + args.weights_also:
        if not os.path.isdir(path):
            usage_error(f"{path} is not a folder; give run folders written by bel.py or td3_baseline.py")
    # all read before any file is written
    weights_only = [load_run(path, args.until, args.until_updates) for path in args.weights_also]
    for run in weights_only:
        if not run["algo"].startswith("bel"):
            usage_error(f"{run['path']} is a {run['algo']} run; --weights-also takes BEL runs, whose centers "
                        "center_weights.png draws")
    loaded = [load_run(path, args.until, args.until_updates) for path in args.runs]
    runs = [run for run in loaded if len(run["returns"])]  # not those still before their first evaluation
    if not runs:
        usage_error(f"none of the {len(loaded)} runs has an evaluation yet" if len(loaded) > 1 else
                    f"{loaded[0]['path']} has no evaluation yet")
    for run in loaded:
        if not len(run["returns"]):
            print(f"plot.py: {run['path']} has no evaluation yet; left out", file=sys.stderr)
        elif args.until is not None and not run["cut"] and run["steps"][-1] < args.until:
            print(f"plot.py: {run['path']} ends at {run['steps'][-1]} env steps, before --until {args.until}: read at "
                  "its last evaluation", file=sys.stderr)
        elif args.until_updates is not None and not run["cut"] and run["updates"][-1] < args.until_updates:
            print(f"plot.py: {run['path']} ends at {run['updates'][-1]} updates in all, before --until-updates "
                  f"{args.until_updates}: read at its last evaluation", file=sys.stderr)
    groups = group_runs(runs)
    runs = [run for group in groups.values() for run in group]  # under their rows' labels
    if args.compare:
        lines = compare(groups, *args.compare, thresholds)
        if not lines:
            labels = ", ".join(sorted({f"'{algo}'" for _, algo in groups}))
            usage_error(f"no env has both {args.compare[0]!r} and {args.compare[1]!r} among these runs; their rows: {labels}")
        print("\n".join(lines))
        return
    if args.mechanisms:
        print("\n".join(line for run in runs for line in mechanisms(run)))
        return
    text = table(groups)
    try:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "results.md"), "w") as f:
            f.write(text + "\n")
    except OSError as e:
        raise SystemExit(f"plot.py: error: cannot write {args.out}/results.md ({e.strerror}); give another --out")
    print(text)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plot.py: error: matplotlib is not installed, so no PNGs were drawn (results.md was written); "
              "pip install matplotlib", file=sys.stderr)
        sys.exit(1)
    try:
        plot_curves(plt, groups, os.path.join(args.out, "learning_curves.png"))
        drew = plot_diversity(plt, [r for r in runs if r["algo"].startswith("bel")], os.path.join(args.out, "diversity.png"))
        weights = plot_center_weights(plt, runs + weights_only, os.path.join(args.out, "center_weights.png"))
    except OSError as e:
        raise SystemExit(f"plot.py: error: cannot write {e.filename or 'a PNG in ' + args.out} ({e.strerror}); results.md "
                         "was written; give another --out") from None
    removed = [name for name, drawn in (("diversity.png", drew), ("center_weights.png", weights))
               if not drawn and os.path.exists(os.path.join(args.out, name))]
    for name in removed:  # an earlier plot's, of runs not in this table
        os.remove(os.path.join(args.out, name))
    print(f"wrote {args.out}/results.md, learning_curves.png" + (", diversity.png" if drew else "")
          + (", center_weights.png" if weights else "")
          + (f"; removed the earlier {' and '.join(removed)}, of runs not in this table" if removed else ""))


if __name__ == "__main__":
    main()
