#!/usr/bin/env bash
# The checks that need a GPU or many cores, in one command that fits a short window on such a
# machine (under 8 minutes on 16 cores with a GPU): the GPU tests (pytest -m cuda), then
# bench.py --scaling, then one summary line per item. Without a GPU it runs all the same and
# says which items need one. Exits non-zero if the tests or bench.py did.
#     bash gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")"
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
timeout 200 python -m pytest -m cuda -q -rs -p no:cacheprovider > "$out/tests.txt" 2>&1
echo $? > "$out/tests.rc"
cat "$out/tests.txt"
timeout 270 python bench.py --scaling > "$out/scaling.txt" 2>&1
echo $? > "$out/scaling.rc"
cat "$out/scaling.txt"
python - "$out" <<'PY'
import re, sys
out = sys.argv[1]
read = lambda name: open(f"{out}/{name}").read()
tests, tests_rc, scaling, scaling_rc = read("tests.txt"), int(read("tests.rc")), read("scaling.txt"), int(read("scaling.rc"))
print("\n== summary")
counts = re.findall(r"(\d+) (passed|failed|skipped|error)", tests.strip().splitlines()[-1] if tests.strip() else "")
counts = ", ".join(f"{n} {what}" for n, what in counts) or "no result"
if tests_rc == 0 and "skipped" in counts and "passed" not in counts:
    print(f"1. GPU tests (pytest -m cuda): {counts}: they need a CUDA device, torch sees none here")
else:
    print(f"1. GPU tests (pytest -m cuda): {counts}" + ("" if tests_rc == 0 else f"; exit code {tests_rc}, see above"))
rows = re.findall(r"^\| (\d+-\d+) \| (.+?) \| (\d+) \| ([\d.]+)x \|$", scaling, re.M)
if scaling_rc or not rows:
    print(f"2. bench.py --scaling: exit code {scaling_rc} ({'124: past its time limit' if scaling_rc == 124 else 'see above'}), "
          f"{len(rows)} rows read")
for size in dict.fromkeys(r[0] for r in rows):
    mine = [r for r in rows if r[0] == size]
    threads = [(int(re.search(r"(\d+) thread", c).group(1)), int(rate), ratio) for _, c, rate, ratio in mine
               if c.startswith("one run, ")]
    best = max(threads, key=lambda t: t[1])
    side = next((f"; {c.split(' runs')[0]} 1-thread runs side by side {ratio}x" for _, c, _, ratio in mine
                 if "side by side" in c), "")
    verdict = ("the default --threads (all cores) is the fastest" if best[0] == threads[-1][0] else
               f"the default --threads (all {threads[-1][0]} cores) is slower than {best[0]}")
    print(f"2. scaling {size}: best one run at {best[0]} thread{'s' * (best[0] > 1)}, {best[1]} updates/s = {best[2]}x 1 thread; "
          f"{verdict}{side}")
gpu = re.findall(r"^\| (\d+-\d+) \| one run on (.+?), fp32 \| (\d+) \| ([\d.]+)x \|$", scaling, re.M)
hours = dict(re.findall(r"^\| (\d+-\d+) \| expected 1M-step BEL run on .+? \| ([\d.]+ h) \|", scaling, re.M))
for size, name, rate, ratio in gpu:
    print(f"2. GPU {size}: one run on {name} {rate} updates/s = {ratio}x 1 CPU thread; 1M-step run ~{hours.get(size, '?')}")
if not gpu and rows:
    print("2. GPU rows (population throughput, roll-out forward, 1M-step time): not measured, they need a CUDA device")
sys.exit(1 if tests_rc or scaling_rc else 0)
PY
