#!/usr/bin/env bash
# The runs under way, as one resumable campaign through sweep.py. Calling it again skips the
# finished runs and resumes the others from their checkpoints.
#
#     mkdir -p ~/bel-campaign && nohup bash campaign.sh ~/bel-campaign >> ~/bel-campaign/campaign.log 2>&1 &
#
# It runs from a clone of this checkout's commit (CAMPAIGN/code-<commit>), so that every run's
# config.json names a commit without uncommitted changes. Two cores: 1-thread runs at 64-64, two
# side by side (bench.py --scaling: the faster way there), a short third one beside them at first. Items a-d (results/, made with eq. 6's literal
# step) are complete; their sweep commands are in the README.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
out=${1:?usage: bash campaign.sh CAMPAIGN_FOLDER}
mkdir -p "$out"
out=$(cd "$out" && pwd)
code="$out/code-$(git -C "$here" rev-parse --short HEAD)"
[ -d "$code" ] || git clone -q "$here" "$code"
cd "$code"
every="--eval-every 10000 --eval-episodes 10"
echo "$(date -u '+%F %T') campaign from $code"
# Screens of BRP's bounded step: 64-64, 300k env steps, seeds 0-2, BEL on Walker2d-v4 (against the
# committed bel-no-brp) and on HalfCheetah-v4 (against the committed td3-ensemble), one seed of each
# env at a time; beside them, the first 50k of a control, whose rows the bounded step must not change.
screen="--seeds 0-2 --algos bel --out $out/screens-64-300k --threads 1 --total-steps 300000 --hidden 64,64 $every"
python sweep.py --envs Walker2d-v4 $screen & walker=$!
python sweep.py --envs HalfCheetah-v4 $screen & cheetah=$!
python sweep.py --envs Walker2d-v4 --seeds 0 --algos bel-no-brp --out "$out/control-50k" --threads 1 \
    --total-steps 50000 --hidden 64,64 $every
failed=0
wait "$walker" || failed=1
wait "$cheetah" || failed=1
[ "$failed" = 0 ] || { echo "$(date -u '+%F %T') a screen failed: see its run folder's error and submitit logs"; exit 1; }
echo "$(date -u '+%F %T') campaign done"
