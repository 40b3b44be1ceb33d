#!/usr/bin/env bash
# Does the development cycle make the policy better than a control? Generations of
# fine-tuning in process on seeded synthetic data, two ways and a control, two fine-tuning seeds:
#
#   base policy (the shipped one, or BASE=train to train it here)
#   generation g = 1..GENERATIONS, per fine-tuning seed:
#     dagger:  critical search of the parent on the training windows -> fine-tune in those
#              critical windows, the DRF ego queried from the states the policy reaches (DAgger)
#     demos:   the same picks replayed with the DRF ego -> fine-tune on the demonstrations
#     control: the same fine-tuning without critical data
#     (each arm's parent is its own previous generation: scenarios regenerated against the
#     current policy)
#   held-out: the base policy's critical picks on HELDOUT_SCENES scenes never used for training
#   or augmentation (a window every 40 frames, so windows do not overlap: 5 per scene), fixed
#   before any fine-tuning; every policy is evaluated once on them (critical and log-replay
#   windows), and the DRF ego itself on the same picks (the floor); summarise.py pairs each arm
#   with the control of its seed and generation (exact McNemar tests, paired differences).
#
# usage: experiments/generations.sh [OUT_DIR]      every step is seeded and skipped when its
# output exists (a run resumes); see docs/EXPERIMENTS.md for what it
# measured and how long it takes.
# Knobs (environment; the defaults are the documented run):
#   GENERATIONS (2), LATER_ARMS ("dagger control": the arms of generations 2 and later),
#   FT_ITERS (400 per generation), FRACTION (0.4: share of every batch from the critical data),
#   RAMP (0: iterations over which that share rises from none), SEEDS ("11 12"), AGENTS (4),
#   TRAIN_SCENES (60, seed 101), HELDOUT_SCENES (1000, seed 404), EXPERT (drf-only: the DRF
#   ego's behaviour for both modes), JOBS (2: processes side by side), BASE (shipped | train),
#   ARMS ("dagger demos control"), BIN (a built drfsearch to use instead of building one).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
out=${1:-out/generations}
GENERATIONS=${GENERATIONS:-2}
LATER_ARMS=${LATER_ARMS:-dagger control}
FT_ITERS=${FT_ITERS:-400}
FRACTION=${FRACTION:-0.4}
RAMP=${RAMP:-0}
SEEDS=${SEEDS:-11 12}
AGENTS=${AGENTS:-4}
TRAIN_SCENES=${TRAIN_SCENES:-60}
HELDOUT_SCENES=${HELDOUT_SCENES:-1000}
EXPERT=${EXPERT:-drf-only}
JOBS=${JOBS:-2}
BASE=${BASE:-shipped}
ARMS=${ARMS:-dagger demos control}

if [ -z "${BIN:-}" ]; then
    cargo build --release --quiet
fi
bin=${BIN:-${CARGO_TARGET_DIR:-target}/release/drfsearch}
mkdir -p "$out"
[ -e "$out/commit.txt" ] || git rev-parse HEAD >"$out/commit.txt"   # the first run's: a resumed run keeps it
[ -e "$out/uncommitted.txt" ] || git status --short --untracked-files=no >"$out/uncommitted.txt"
log() { echo "== $(date +%H:%M:%S) $*" >&2; }
# Runs "$@" with its output in $out/logs/<name>.log, timing it.
mkdir -p "$out/logs"
run() {
    local name=$1
    shift
    local t0=$SECONDS
    "$@" >"$out/logs/$name.log" 2>&1 || { echo "failed: $name (see $out/logs/$name.log)" >&2; return 1; }
    echo "$name $((SECONDS - t0)) s" >>"$out/timings.txt"
}
# At most $JOBS background jobs at a time; wait_all fails if any of them failed.
throttle() { while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || true; done; }
wait_all() { local rc=0 p; for p in $(jobs -p); do wait "$p" || rc=1; done; return $rc; }

log "datasets: $TRAIN_SCENES training scenes (seed 101), $HELDOUT_SCENES held-out scenes (seed 404)"
[ -e "$out/train.zarr" ] || $bin synth --scenes "$TRAIN_SCENES" --seed 101 --out "$out/train.zarr"
[ -e "$out/heldout.zarr" ] || $bin synth --scenes "$HELDOUT_SCENES" --seed 404 --out "$out/heldout.zarr"

if [ "$BASE" = train ]; then
    log "base policy: small preset, 2500 iterations"
    [ -e "$out/base/final" ] || run base $bin train --data "$out/train.zarr" --out "$out/base" \
        --preset small --iterations 2500 --checkpoint-every 0 --stride 5 --lr 3e-4 --lr-min 3e-5 \
        --batch-size 8 --seed 1
    base=$out/base/final
else
    base=assets/policies/il-small-synth101
fi

search=(--agents "$AGENTS" --radius 60 --allow-fewer)
ft=(--data "$out/train.zarr" --iterations "$FT_ITERS" --checkpoint-every 0 --stride 5 --lr 1e-4
    --lr-min 1e-5 --batch-size 8)
mix=(--augmented-fraction "$FRACTION" --augmented-ramp "$RAMP")

# One arm's generation: the parent's critical picks on the training windows, then fine-tuning.
generation() {
    local arm=$1 seed=$2 g=$3 parent=$4
    local dir=$out/g$g/$arm-s$seed
    mkdir -p "$out/g$g"
    [ -e "$dir/final" ] && return 0
    local picks=$out/g$g/picks-$arm-s$seed.json
    if [ "$arm" != control ]; then
        if [ "$g" = 1 ]; then
            picks=$out/train-picks.json
        else
            [ -e "$picks" ] || run "g$g-search-$arm-s$seed" $bin critical --data "$out/train.zarr" --threads 1 \
                --policy "$parent" "${search[@]}" --history 10 --start-every 20 --out "$picks"
        fi
    fi
    case $arm in
        dagger)
            run "g$g-train-$arm-s$seed" $bin train --fine-tune "$parent" "${ft[@]}" --seed "$seed" \
                --dagger "$picks" --dagger-history 10 --expert "$EXPERT" "${mix[@]}" --curve "$dir.csv" --out "$dir" ;;
        demos)
            local aug=$out/g$g/aug-$arm-s$seed.zarr
            [ -e "$aug" ] || run "g$g-augment-$arm-s$seed" $bin augment --data "$out/train.zarr" \
                --picks "$picks" --behaviour "$EXPERT" --out "$aug"
            run "g$g-train-$arm-s$seed" $bin train --fine-tune "$parent" "${ft[@]}" --seed "$seed" \
                --augmented "$aug" "${mix[@]}" --curve "$dir.csv" --out "$dir" ;;
        control)
            run "g$g-train-$arm-s$seed" $bin train --fine-tune "$parent" "${ft[@]}" --seed "$seed" \
                --curve "$dir.csv" --out "$dir" ;;
    esac
}

log "critical scenarios of the $((TRAIN_SCENES * 10)) training windows against the base policy"
[ -e "$out/train-picks.json" ] || run train-search $bin critical --data "$out/train.zarr" \
    --policy "$base" "${search[@]}" --threads "$JOBS" --history 10 --start-every 20 \
    --out "$out/train-picks.json"

# The held-out picks are fixed by the base policy alone, before any fine-tuning.
log "critical scenarios of the $((HELDOUT_SCENES * 5)) held-out windows against the base policy"
[ -e "$out/heldout-picks.json" ] || run heldout-search $bin critical --data "$out/heldout.zarr" \
    --policy "$base" --agents "$AGENTS" --radius 60 --allow-fewer --threads "$JOBS" --history 10 \
    --start-every 40 --out "$out/heldout-picks.json" --report "$out/heldout-report.json"

# Each policy is evaluated once on the held-out picks (critical and log-replay rows, one flag
# per window); summarise.py pairs the per-window flags. $1: name, $2: checkpoint.
mkdir -p "$out/evals"
evaluate() {
    local e=$out/evals/$1.json t0=$SECONDS
    [ -e "$e" ] && return 0
    $bin eval --data "$out/heldout.zarr" --critical "$out/heldout-picks.json" --history 10 \
        --policy "$2" --json >"$e.tmp" 2>"$out/logs/eval-$1.log" && mv "$e.tmp" "$e" &&
        echo "eval-$1 $((SECONDS - t0)) s" >>"$out/timings.txt"
}
# The floor: the DRF ego itself on the held-out picks; and the base policy.
floor() {
    local e=$out/evals/expert.json t0=$SECONDS
    [ -e "$e" ] && return 0
    $bin augment --data "$out/heldout.zarr" --picks "$out/heldout-picks.json" --history 10 \
        --behaviour "$EXPERT" --check-only --json >"$e.tmp" 2>"$out/logs/expert.log" &&
        mv "$e.tmp" "$e" && echo "expert $((SECONDS - t0)) s" >>"$out/timings.txt"
}
throttle
{ floor && evaluate base "$base"; } &
for g in $(seq 1 "$GENERATIONS"); do
    arms=$ARMS
    [ "$g" -gt 1 ] && arms=${LATER_ARMS:-$ARMS}
    for seed in $SEEDS; do
        for arm in $arms; do
            parent=$base
            [ "$g" -gt 1 ] && parent=$out/g$((g - 1))/$arm-s$seed/final
            # A generation's arm needs its parent: wait for the jobs still training it.
            while [ "$g" -gt 1 ] && [ ! -e "$parent" ]; do
                [ "$(jobs -rp | wc -l)" -eq 0 ] && { echo "missing $parent" >&2; exit 1; }
                wait -n || true
            done
            throttle
            log "generation $g: $arm, seed $seed, $FT_ITERS iterations"
            { generation "$arm" "$seed" "$g" "$parent" &&
                evaluate "g$g-$arm-s$seed" "$out/g$g/$arm-s$seed/final"; } &
        done
    done
done
wait_all
python3 experiments/summarise.py "$out" | tee "$out/summary.md"
