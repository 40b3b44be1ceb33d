#!/usr/bin/env bash
# The seed paper's Table 2, reproduced in process on seeded synthetic data:
#   train a base policy -> search critical scenarios on training windows -> replay them with the
#   DRF ego (assertive-when-followed) -> fine-tune on original + augmented data (and, as a
#   control, on original data alone for the same iterations) -> search critical scenarios on
#   held-out scenes (never used for training or augmentation) -> Table 2 with pairwise tests.
#
# usage: experiments/table2.sh [OUT_DIR]     (about 30 minutes on 2 cores; every step is seeded)
# Knobs (environment): BASE_ITERS (2500), FT_ITERS (1000), FRACTION (0.4), AGENTS (4),
# TRAIN_SCENES (60), HELDOUT_SCENES (120), BEHAVIOUR (assertive-when-followed),
# REQUIRE_RULE (1: keep only demonstrations in which the behaviour's rule applied; 0: all).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/table2}
BASE_ITERS=${BASE_ITERS:-2500}
FT_ITERS=${FT_ITERS:-1000}
FRACTION=${FRACTION:-0.4}
AGENTS=${AGENTS:-4}
TRAIN_SCENES=${TRAIN_SCENES:-60}
HELDOUT_SCENES=${HELDOUT_SCENES:-120}
BEHAVIOUR=${BEHAVIOUR:-assertive-when-followed}
REQUIRE_RULE=${REQUIRE_RULE:-1}

cargo build --release --quiet
bin=${CARGO_TARGET_DIR:-target}/release/drfsearch
mkdir -p "$out"
# Each step says where the experiment is and how long it has run; the commands themselves show
# a bar on a terminal and, in a log (stderr not a terminal), a line every ~10 s with
# done/total, rate and time left.
steps=7 done_steps=0 started=$SECONDS
step() {
    done_steps=$((done_steps + 1))
    local t=$((SECONDS - started))
    printf '== [%d/%d, %dm%02ds] %s\n' "$done_steps" "$steps" $((t / 60)) $((t % 60)) "$*" >&2
}

step "datasets: $TRAIN_SCENES training scenes (seed 101), $HELDOUT_SCENES held-out scenes (seed 202)"
$bin synth --scenes "$TRAIN_SCENES" --seed 101 --out "$out/train.zarr" --overwrite
$bin synth --scenes "$HELDOUT_SCENES" --seed 202 --out "$out/heldout.zarr" --overwrite

step "base policy: small preset, $BASE_ITERS iterations"
$bin train --data "$out/train.zarr" --out "$out/base" --preset small --iterations "$BASE_ITERS" \
    --checkpoint-every 0 --stride 5 --lr 3e-4 --lr-min 3e-5 --batch-size 8 --seed 1

# A window every 20 frames from frame 10 (the demonstrations keep 10 history frames).
search=(--agents "$AGENTS" --radius 60 --allow-fewer --history 10 --start-every 20)

step "critical scenarios of the training windows against the base policy"
$bin critical --data "$out/train.zarr" --policy "$out/base/final" "${search[@]}" \
    --out "$out/train-picks.json" --report "$out/train-report.json"

step "augmented demonstrations: $BEHAVIOUR"
rule=()
if [ "$REQUIRE_RULE" = 1 ]; then rule=(--require-rule); fi
$bin augment --data "$out/train.zarr" --picks "$out/train-picks.json" --behaviour "$BEHAVIOUR" \
    "${rule[@]}" --out "$out/aug.zarr" --overwrite

step "fine-tuning, $FT_ITERS iterations: with $FRACTION of every batch augmented, and a control without"
ft=(--fine-tune "$out/base/final" --data "$out/train.zarr" --iterations "$FT_ITERS" --checkpoint-every 0
    --stride 5 --lr 1e-4 --lr-min 1e-5 --batch-size 8 --seed 2)
$bin train "${ft[@]}" --augmented "$out/aug.zarr" --augmented-fraction "$FRACTION" --out "$out/retrained"
$bin train "${ft[@]}" --out "$out/control"

step "critical scenarios of the held-out windows against the base policy"
$bin critical --data "$out/heldout.zarr" --policy "$out/base/final" "${search[@]}" \
    --out "$out/heldout-picks.json" --report "$out/heldout-report.json"

step "Table 2 on the held-out windows: base vs retrained, control vs retrained"
# Aggressive driving twice: risk > 1e5 in more than half of the frames (the follow-up's rule,
# the default) and in any frame (the seed paper's wording).
for a in base control; do
    for fraction in 0.5 0; do
        $bin eval --data "$out/heldout.zarr" --critical "$out/heldout-picks.json" \
            --policy "$out/$a/final" --compare "$out/retrained/final" --aggressive-fraction "$fraction" \
            | tee "$out/table2-$a-vs-retrained-aggressive-$fraction.txt"
    done
done
t=$((SECONDS - started))
printf '== done in %dm%02ds: %s\n' $((t / 60)) $((t % 60)) "$out" >&2
