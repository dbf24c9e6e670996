#!/usr/bin/env bash
# The runs under way, as one resumable campaign through sweep.py. Calling it again skips the
# finished runs and resumes the others from their checkpoints.
#
#     mkdir -p ~/bel-campaign && nohup bash campaign.sh ~/bel-campaign >> ~/bel-campaign/campaign.log 2>&1 &
#
# It runs from clones of a commit (CAMPAIGN/code-<commit>), so that every run's config.json names a
# commit without uncommitted changes. Two cores: two lanes of 1-thread runs at 64-64 side by side
# (bench.py --scaling: the faster way there), each lane one sweep after another. Items a-d
# (results/, made with eq. 6's literal step) are complete; their sweep commands are in the README.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
out=${1:?usage: bash campaign.sh CAMPAIGN_FOLDER}
mkdir -p "$out"
out=$(cd "$out" && pwd)
clone() {  # clone COMMIT: CAMPAIGN/code-COMMIT, checked out at COMMIT (made whole, or not at all)
    local dir="$out/code-$1"
    if [ ! -d "$dir" ]; then  # set -e does not reach into $(clone ...): each step says if it failed
        rm -rf "$dir.part"
        git clone -q "$here" "$dir.part" && git -C "$dir.part" checkout -q "$1" && mv "$dir.part" "$dir" || return 1
    fi
    echo "$dir"
}
# On a new machine the campaign folder is gone: the finished runs committed in results/ count as done there.
for name in screens-64-300k control-50k figure3a-bounded figure3bc-bounded bounded-64-1m precision-bf16-200k \
        halfcheetah-256-1m-bf16; do
    for run in "$here/results/$name"/*__*; do
        if [ -d "$run" ] && [ ! -e "$out/$name/$(basename "$run")" ]; then
            part="$out/$name/.part-$(basename "$run")"  # a copy cut short is never taken for a run
            mkdir -p "$out/$name" && rm -rf "$part" && cp -r "$run" "$part" && mv "$part" "$out/$name/$(basename "$run")" \
                || { echo "$(date -u '+%F %T') cannot copy $run into $out/$name: free some space, then start again"; exit 1; }
            echo "$(date -u '+%F %T') $name/$(basename "$run") from results/"
        fi
    done
done
code=$(clone 0caf38e)  # the commit the bounded-BRP campaign (g, f, e) started at: its runs name it
screens=$(clone 764bcf7)  # the commit the screens started at: all six runs name it
echo "$(date -u '+%F %T') campaign from $code (screens from $screens)"
every="--eval-every 10000 --eval-episodes 10"
# Screens of BRP's bounded step: 64-64, 300k env steps, seeds 0-2, BEL on Walker2d-v4 (against the
# committed bel-no-brp) and HalfCheetah-v4 (against the committed td3-ensemble); and the first 50k of
# a control, whose rows the bounded step must not change.
screen="--seeds 0-2 --algos bel --out $out/screens-64-300k --threads 1 --total-steps 300000 --hidden 64,64 $every"
# Then the bounded-BRP campaign at 64-64: Figure 3's arms that use BRP again at 100k (g), then BEL at
# 1M (f). Their controls (bel-no-brp, td3-ensemble, td3) are committed and unchanged.
fig3="--seeds 0-2 --total-steps 100000 --hidden 64,64 --eval-every 5000 --eval-episodes 5 --threads 1"
f="--seeds 0-2 --algos bel --out $out/bounded-64-1m --threads 1 --total-steps 1000000 --hidden 64,64 $every"
lane1() {
    (cd "$screens" && python sweep.py --envs Walker2d-v4 $screen \
        && python sweep.py --envs Walker2d-v4 --seeds 0 --algos bel-no-brp --out "$out/control-50k" --threads 1 \
            --total-steps 50000 --hidden 64,64 $every)
    cd "$code"
    python sweep.py --envs Walker2d-v4 --algos bel --out "$out/figure3a-bounded" $fig3
    python sweep.py --envs DelayedHalfCheetah-v4 --algos bel --out "$out/figure3bc-bounded" $fig3
    python sweep.py --envs Walker2d-v4 $f
}
lane2() {
    (cd "$screens" && python sweep.py --envs HalfCheetah-v4 $screen)
    cd "$code"
    python sweep.py --envs DelayedHalfCheetah-v4 --algos bel-no-btt,bel-distill --out "$out/figure3bc-bounded" $fig3
    python sweep.py --envs HalfCheetah-v4 $f
}
lane1 & one=$!
lane2 & two=$!
failed=0
wait "$one" || failed=1
wait "$two" || failed=1
[ "$failed" = 0 ] || { echo "$(date -u '+%F %T') a sweep failed: see its run folder's error and submitit logs"; exit 1; }
# Then the paper's sizes (e): HalfCheetah-v4, every default (256-256, batch 256), bel, td3-ensemble and td3, in
# bf16 (--matmul bf16, from the commit that made it). Its precision control (results/README.md, "bf16 matmuls") is
# BEL seed 0 to 200k in both precisions, committed, and e's own TD3 seed 0, which runs first, beside item c's fp32
# run. Then seed by seed, so that a stopped campaign holds whole seeds: BEL and TD3-Ensemble as two 1-thread runs
# side by side (bench.py --scaling --matmul bf16: 294 updates/s in all against 229 for one 2-thread run), then TD3
# alone on both threads (its lone learner 1.29x faster on 2).
bf16=$(clone 000f3fb)
e="--envs HalfCheetah-v4 --matmul bf16 --out $out/halfcheetah-256-1m-bf16 $every"
# Without bf16 matrix units autocast's bf16 update is the slower one (0.05-0.13x fp32's at 256-256 on AVX2 EPYCs,
# bench.py --precision): a 1M run would take weeks there, so e waits for a CPU that has them.
(cd "$bf16" && python -c "import plumbing, sys; sys.exit(not plumbing.cpu_bf16())") \
    || { echo "$(date -u '+%F %T') no bf16 matrix units on this CPU (no amx_bf16 or avx512_bf16): e's bf16 runs would go at" \
              "a tenth of fp32's speed or less here, so they wait for a CPU with them; run this command again there"; exit 1; }
td3() { (cd "$bf16" && python sweep.py --seeds "$1" --algos td3 --threads 2 $e); }
e_seed() {  # e_seed SEED: bel beside td3-ensemble (1 thread each), then td3 on both threads
    (cd "$bf16" && python sweep.py --seeds "$1" --algos bel --threads 1 $e) & one=$!
    (cd "$bf16" && python sweep.py --seeds "$1" --algos td3-ensemble --threads 1 $e) & two=$!
    wait "$one" || failed=1
    wait "$two" || failed=1
    [ "$failed" = 0 ] || { echo "$(date -u '+%F %T') a sweep of e failed: see its run folder's error"; exit 1; }
    td3 "$1"
}
td3 0
e_seed 0
e_seed 1
e_seed 2
echo "$(date -u '+%F %T') campaign done"
