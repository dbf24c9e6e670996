"""End-to-end tests of bel.py: the loop, its files, reproducibility, workers, bad input."""
import csv
import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import bel
from td3 import Actor

HERE = os.path.dirname(os.path.abspath(__file__))
# A tiny run: lambda = 2, 200-step episodes, so every iteration (2 x 200 updates) ends a generation.
TINY = ["--env", "HalfCheetah-v4", "--n-offspring", "2", "--hidden", "16,16", "--batch-size", "16",
        "--warmup-steps", "400", "--total-steps", "1400", "--eval-every", "400", "--eval-episodes", "2",
        "--max-episode-steps", "200", "--brp-states", "64", "--threads", "1"]


class CrashInWorker(gym.Wrapper):
    """HalfCheetah whose simulator raises, but only inside a worker process."""

    def step(self, action):
        if multiprocessing.parent_process() is not None:
            raise RuntimeError("simulated simulator crash")
        return self.env.step(action)


gym.register("CrashInWorker-v0", entry_point=lambda **kw: CrashInWorker(gym.make("HalfCheetah-v4", **kw)),
             max_episode_steps=200)


def tiny_run(tmp_path, *extra):
    return bel.run(bel.parse_args(TINY + ["--out", str(tmp_path), *extra]))


def read_eval(run_dir):
    with open(os.path.join(run_dir, "eval.csv")) as f:
        return list(csv.DictReader(f))


def load_center(run_dir):
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)
    actor = Actor(cfg["obs_dim"], cfg["act_dim"], cfg["action_low"], cfg["action_high"], cfg["hidden"])
    actor.load_state_dict(torch.load(os.path.join(run_dir, "center.pt")))
    return actor, cfg


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    return tiny_run(tmp_path_factory.mktemp("first"))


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
    env = gym.make("HalfCheetah-v4", max_episode_steps=50)
    obs, _ = env.reset(seed=1)
    ret = 0.0
    for _ in range(50):
        with torch.no_grad():
            a = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        assert np.all(a >= env.action_space.low) and np.all(a <= env.action_space.high)
        obs, r, *_ = env.step(a)
        ret += r
    assert np.isfinite(ret)


def test_same_seed_same_run(first_run, tmp_path):
    """Same seed, same CPU, one thread: the second run's evaluation returns are identical."""
    again = tiny_run(tmp_path)
    assert [r["return_mean"] for r in read_eval(again)] == [r["return_mean"] for r in read_eval(first_run)]
    other = tiny_run(tmp_path, "--seed", "1")
    assert [r["return_mean"] for r in read_eval(other)] != [r["return_mean"] for r in read_eval(first_run)]


def test_workers_give_the_sequential_run(tmp_path):
    """--workers 2 gives the --workers 0 run: same returns, same center (to 1e-6). lambda = 3, so one
    worker holds two offspring and runs its surplus one on both threads."""
    sequential = tiny_run(tmp_path, "--n-offspring", "3")
    parallel = tiny_run(tmp_path, "--n-offspring", "3", "--workers", "2")
    assert [r["return_mean"] for r in read_eval(parallel)] == [r["return_mean"] for r in read_eval(sequential)]
    a, _ = load_center(sequential)
    b, _ = load_center(parallel)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.allclose(p, q, atol=1e-6, rtol=0)


@pytest.mark.parametrize("argv, message", [
    (["--env", "NoSuchEnv-v0"], "cannot make env"),
    (["--env", "CartPole-v1"], "Discrete action space"),
    (["--n-offspring", "0"], "--n-offspring"),
    (["--brp-max-delta", "-0.1"], "--brp-max-delta"),
    (["--btt-max-delta", "-1"], "--btt-max-delta"),
    (["--sigma", "-0.1"], "--sigma"),
    (["--hidden", "256,abc"], "--hidden"),
    (["--workers", "-1"], "--workers"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    """Bad input: one line on stderr that names the problem, exit code 2, no run folder."""
    with pytest.raises(SystemExit) as exit_info:
        bel.main(argv + ["--out", str(tmp_path)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("bel.py: error:")
    assert not os.listdir(tmp_path)


def test_bad_input_from_the_shell_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "bel.py", "--env", "CartPole-v1", "--out", str(tmp_path)],
                          cwd=HERE, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "BEL needs a bounded Box" in proc.stderr


def children(pid):
    """Worker processes of `pid` (multiprocessing's spawned children, not its resource tracker)."""
    found = []
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline") as f:
                cmd = f.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and "spawn_main" in cmd:
            found.append(int(entry))
    return found


def start_parallel_run(tmp_path, env="HalfCheetah-v4"):
    argv = [a if a != "HalfCheetah-v4" else env for a in TINY]
    argv += ["--total-steps", "1000000", "--workers", "2", "--out", str(tmp_path)]
    proc = subprocess.Popen([sys.executable, "bel.py", *argv], cwd=HERE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    return proc


def wait_for_workers(proc, n=2, timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        kids = children(proc.pid)
        if len(kids) == n:
            return kids
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    raise AssertionError("workers did not start")


def test_killed_worker_ends_the_run(tmp_path):
    """A worker killed by a signal ends the run within seconds, naming its offspring; no orphans."""
    proc = start_parallel_run(tmp_path)
    kids = wait_for_workers(proc)
    time.sleep(2)
    victim = sorted(kids)[1]  # spawned second: the worker of offspring 1
    os.kill(victim, signal.SIGKILL)
    t = time.time()
    _, err = proc.communicate(timeout=30)
    assert time.time() - t < 15
    assert proc.returncode == 1 and "Traceback" not in err
    assert "offspring 1" in err and "SIGKILL" in err
    time.sleep(0.5)
    assert all(not os.path.exists(f"/proc/{k}") or open(f"/proc/{k}/stat").read().split()[2] == "Z" for k in kids)


def test_failing_worker_ends_the_run(tmp_path):
    """An exception inside a worker ends the run with its offspring and cause, exit code 1."""
    proc = start_parallel_run(tmp_path, env="test_bel:CrashInWorker-v0")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err
    assert re.search(r"offspring [01] failed", err) and "simulated simulator crash" in err


def test_ctrl_c_stops_every_process(tmp_path):
    """Ctrl-C stops the main process and its workers at the next safe point, with a checkpoint and
    the command that resumes, exit code 0."""
    proc = start_parallel_run(tmp_path)
    kids = wait_for_workers(proc)
    time.sleep(1)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "Traceback" not in err
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    assert f"python bel.py --resume {run_dir}" in out
    assert os.path.exists(os.path.join(run_dir, "checkpoint.pt"))
    time.sleep(1)
    assert not any(os.path.exists(f"/proc/{k}") and open(f"/proc/{k}/stat").read().split()[2] != "Z" for k in kids)


# ------------------------------------------------------------------------------------------------
# Checkpoints, resume, NaN stop, baselines, play, plot
# ------------------------------------------------------------------------------------------------

TIMING = {"wall_time", "update_time"}


def read_rows(run_dir, name, drop=TIMING):
    with open(os.path.join(run_dir, name)) as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def test_resume_after_kill_equals_the_run_in_one_go(tmp_path):
    """kill -9 between checkpoints, then --resume: eval.csv, population.csv and the center equal
    those of the uninterrupted run (timing columns aside); rows written after the checkpoint are replaced."""
    whole = tiny_run(tmp_path / "whole", "--total-steps", "2400")
    argv = TINY + ["--total-steps", "2400", "--out", str(tmp_path / "killed")]
    proc = subprocess.Popen([sys.executable, "bel.py", *argv], cwd=HERE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:  # each progress line follows that iteration's checkpoint
        if line.startswith("steps 1200/"):
            proc.kill()
            break
    proc.wait()
    run_dir = str(tmp_path / "killed" / os.listdir(tmp_path / "killed")[0])
    assert int(read_rows(run_dir, "eval.csv")[-1]["steps"]) < 2400
    with open(os.path.join(run_dir, "eval.csv"), "a") as f:  # as if killed between a row and its checkpoint
        f.write("99999,9,9,0,0,123.0,0.0\n")
    with open(os.path.join(run_dir, "population.csv"), "a") as f:
        f.write("99,0,0.1,0.1,0.1,0.1,123.0\n")
    resumed = subprocess.run([sys.executable, "bel.py", "--resume", run_dir], cwd=HERE, capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming at 1200 env steps" in resumed.stdout
    for name in ("eval.csv", "population.csv"):
        assert read_rows(run_dir, name) == read_rows(whole, name)
    a, _ = load_center(whole)
    b, _ = load_center(run_dir)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    """A save that dies half-way leaves the previous complete checkpoint in place."""
    path = str(tmp_path / "checkpoint.pt")
    bel.save_atomic({"step": 1, "x": torch.arange(5)}, path)

    def dies_half_way(obj, f):
        with open(f, "wb") as out:
            out.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        bel.save_atomic({"step": 2}, path)
    monkeypatch.undo()
    loaded = torch.load(path, weights_only=False)
    assert loaded["step"] == 1 and torch.equal(loaded["x"], torch.arange(5))


@pytest.fixture(scope="module")
def checkpointed_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    short = ["--total-steps", "800"]
    return tiny_run(root / "a", *short), tiny_run(root / "b", *short, "--hidden", "8,8")


@pytest.mark.parametrize("damage, message", [
    ("missing", "cannot read the checkpoint"),
    ("truncated", "cannot read the checkpoint"),
    ("other sizes", "does not match"),
])
def test_bad_checkpoint_is_one_line_and_exit_2(checkpointed_runs, damage, message, tmp_path, capsys):
    """A missing, partial or mismatched checkpoint: one clear line, exit code 2."""
    import shutil
    run_dir = str(tmp_path / "run")
    shutil.copytree(checkpointed_runs[0], run_dir)
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    if damage == "missing":
        os.remove(ckpt)
    elif damage == "truncated":
        data = open(ckpt, "rb").read()
        open(ckpt, "wb").write(data[:len(data) // 2])
    else:
        shutil.copy(os.path.join(checkpointed_runs[1], "checkpoint.pt"), ckpt)
    with pytest.raises(SystemExit) as exit_info:
        bel.main(["--resume", run_dir])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and message in err[0]


def test_resume_refuses_other_settings(checkpointed_runs, capsys):
    with pytest.raises(SystemExit) as exit_info:
        bel.main(["--resume", checkpointed_runs[0], "--alpha", "0"])
    assert exit_info.value.code == 2 and "--alpha" in capsys.readouterr().err


def test_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    """An exploding learning rate makes a loss infinite or NaN: the run stops naming generation and
    offspring, exit code 1, and the checkpoint written at the first evaluation is intact."""
    with pytest.raises(SystemExit) as exit_info:
        bel.main(TINY + ["--lr", "1e30", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 1 and len(err) == 1
    assert re.search(r"generation 0, offspring \d: .*not finite", err[0])
    run_dir = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert ckpt["loop"]["env_steps"] == 400
    for state in ckpt["offspring_states"]:
        assert all(torch.isfinite(v).all() for v in state["critic"].values())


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


def test_td3_baseline_end_to_end(tmp_path):
    """python td3.py writes the same eval.csv format, one row per --eval-every steps, and a loadable actor."""
    import td3
    run_dir = td3.main(["--total-steps", "1500", "--start-steps", "500", "--eval-every", "500", "--eval-episodes", "1",
                        "--hidden", "16,16", "--batch-size", "16", "--max-episode-steps", "200", "--threads", "1",
                        "--out", str(tmp_path)])
    assert "__td3__" in run_dir
    rows = read_eval(run_dir)
    assert list(rows[0]) == bel.EVAL_HEADER and [int(r["steps"]) for r in rows] == [500, 1000, 1500]
    # policy delay 2: one actor step per two critic steps, updates counted per critic step from step 500
    assert int(rows[-1]["updates"]) == 1000
    actor, cfg = load_center(run_dir)
    assert cfg["lr"] == 3e-4 and cfg["policy_delay"] == 2 and cfg["algo"] == "td3"


def test_ensemble_end_to_end(tmp_path):
    """--ensemble: the same learners and buffer, no generations, no population rows."""
    run_dir = tiny_run(tmp_path, "--ensemble")
    assert "__td3-ensemble__" in run_dir
    rows = read_eval(run_dir)
    assert {r["generation"] for r in rows} == {"0"} and int(rows[-1]["steps"]) >= 1400
    assert read_rows(run_dir, "population.csv") == []


def test_play_prints_the_center_returns(first_run, capsys):
    bel.main(["--play", first_run, "--episodes", "2"])
    out = capsys.readouterr().out
    assert out.count("episode ") == 2 and "over 2 episodes" in out


def test_plot_groups_runs_and_tables_final_and_best(first_run, tmp_path):
    """plot.py: one table row per (env, algorithm) with final and best returns as mean +- std over
    seeds, computed here by hand from eval.csv; PNGs when matplotlib is there, else a clear message."""
    import plot
    seed1 = tiny_run(tmp_path, "--seed", "1")
    out = tmp_path / "plots"
    try:
        plot.main([first_run, seed1, "--out", str(out)])
        has_mpl = True
    except SystemExit as e:
        assert e.code == 1
        has_mpl = False
    table = (out / "results.md").read_text().splitlines()
    assert len(table) == 3 and "| HalfCheetah-v4 | bel | 2 |" in table[2]
    runs = [[float(r["return_mean"]) for r in read_eval(d)] for d in (first_run, seed1)]
    final, best = np.array([r[-1] for r in runs]), np.array([max(r) for r in runs])
    assert f"{final.mean():.1f} ± {final.std():.1f}" in table[2]
    assert f"{best.mean():.1f} ± {best.std():.1f}" in table[2]
    assert (out / "learning_curves.png").exists() == has_mpl
    assert (out / "diversity.png").exists() == has_mpl
