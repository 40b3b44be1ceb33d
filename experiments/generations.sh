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
#   before any fine-tuning, topped up by the next HELDOUT_TOPUP scenes of the same generator and
#   seed (heldout-topup.zarr; only its scenes past the first HELDOUT_SCENES are searched);
#   summarise.py keeps the first HELDOUT_WINDOWS picks in scene then start order, the rule being
#   fixed before any result: a window without a candidate agent gives no pick, so 1 000 scenes
#   give 4 999. Every policy is evaluated once on them (critical and log-replay windows), and
#   the DRF ego itself on the same picks (the floor); summarise.py pairs each arm with the
#   control of its seed and generation (exact McNemar tests, paired differences).
#   own-critical: each policy of OWN (default: the last generation's) searched on the held-out
#   windows of the first OWN_SCENES scenes (its own worst case over the 2^M combinations, the
#   picks a user searching it sees), evaluated there; paired window by window like the rest.
#
# usage: experiments/generations.sh [OUT_DIR]      every step is seeded and skipped when its
# output exists (a run resumes); see docs/EXPERIMENTS.md for what it
# measured and how long it takes.
# Knobs (environment; the defaults are the documented run):
#   GENERATIONS (3), LATER_ARMS (ARMS: the arms of generations 2 and later),
#   FT_ITERS (400 per generation), FRACTION (0.4: share of every batch from the critical data),
#   RAMP (0: iterations over which that share rises from none), SEEDS ("11 12"), AGENTS (4),
#   TRAIN_SCENES (60, seed 101), HELDOUT_SCENES (1000, seed 404), HELDOUT_TOPUP (1 scene),
#   HELDOUT_WINDOWS (5000), OWN (policy names such as g3-dagger-s11; default: the last
#   generation's, "none" for none), OWN_SCENES (HELDOUT_SCENES + HELDOUT_TOPUP), EXPERT (drf-only: the DRF
#   ego's behaviour for both modes), JOBS (2: processes side by side), BASE (shipped | train),
#   ARMS ("dagger demos control"), BIN (a built drfsearch to use instead of building one) with
#   BIN_COMMIT (the commit it was built from, recorded in runs.txt), STOP_AT (a time such as
#   22:25: no step starts after it; the run resumes later).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
out=${1:-out/generations}
GENERATIONS=${GENERATIONS:-3}
FT_ITERS=${FT_ITERS:-400}
FRACTION=${FRACTION:-0.4}
RAMP=${RAMP:-0}
SEEDS=${SEEDS:-11 12}
AGENTS=${AGENTS:-4}
TRAIN_SCENES=${TRAIN_SCENES:-60}
HELDOUT_SCENES=${HELDOUT_SCENES:-1000}
HELDOUT_TOPUP=${HELDOUT_TOPUP:-1}
HELDOUT_WINDOWS=${HELDOUT_WINDOWS:-5000}
OWN_SCENES=${OWN_SCENES:-$((HELDOUT_SCENES + HELDOUT_TOPUP))}
EXPERT=${EXPERT:-drf-only}
JOBS=${JOBS:-2}
BASE=${BASE:-shipped}
ARMS=${ARMS:-dagger demos control}
LATER_ARMS=${LATER_ARMS:-$ARMS}

if [ -z "${BIN:-}" ]; then
    cargo build --release --quiet
fi
bin=${BIN:-${CARGO_TARGET_DIR:-target}/release/drfsearch}
mkdir -p "$out"
[ -e "$out/commit.txt" ] || git rev-parse HEAD >"$out/commit.txt"   # the first run's: a resumed run keeps it
[ -e "$out/uncommitted.txt" ] || git status --short --untracked-files=no >"$out/uncommitted.txt"
# Every invocation: when, the binary's commit, the knobs and the load.
echo "$(date -u +%FT%TZ) commit ${BIN_COMMIT:-$(git rev-parse HEAD)} GENERATIONS=$GENERATIONS" \
    "ARMS='$ARMS' LATER_ARMS='$LATER_ARMS' SEEDS='$SEEDS' JOBS=$JOBS OWN='${OWN:-}'" \
    "load $(cut -d' ' -f1-3 /proc/loadavg)" >>"$out/runs.txt"
log() { echo "== $(date +%H:%M:%S) $*" >&2; }
# "<name> <seconds> s (load <1-minute load average at the end>)" in timings.txt.
timed() { echo "$1 $((SECONDS - $2)) s (load $(cut -d' ' -f1 /proc/loadavg))" >>"$out/timings.txt"; }
# Whether STOP_AT has passed (then no step starts: it fails, naming itself).
stopped() {
    [ -n "${STOP_AT:-}" ] && [ "$(date +%s)" -ge "$(date -d "$STOP_AT" +%s)" ] &&
        echo "STOP_AT $STOP_AT passed: $1 not started" >&2
}
# Runs "$@" with its output in $out/logs/<name>.log, timing it.
mkdir -p "$out/logs"
run() {
    local name=$1
    shift
    stopped "$name" && return 1
    local t0=$SECONDS
    "$@" >"$out/logs/$name.log" 2>&1 || { echo "failed: $name (see $out/logs/$name.log)" >&2; return 1; }
    timed "$name" "$t0"
}
# At most $JOBS background jobs at a time (throttle, wait_one); each started as `... & track`;
# wait_all fails if any failed.
source experiments/jobs.sh

log "datasets: $TRAIN_SCENES training scenes (seed 101), $HELDOUT_SCENES held-out scenes (seed 404)"
[ -e "$out/train.zarr" ] || $bin synth --scenes "$TRAIN_SCENES" --seed 101 --out "$out/train.zarr"
[ -e "$out/heldout.zarr" ] || $bin synth --scenes "$HELDOUT_SCENES" --seed 404 --out "$out/heldout.zarr"
# Scenes are generated each from (seed, index): the top-up's first HELDOUT_SCENES are the
# held-out set's, and only the ones past them are searched.
topup_scenes=$HELDOUT_SCENES-$((HELDOUT_SCENES + HELDOUT_TOPUP - 1))
[ "$HELDOUT_TOPUP" -eq 0 ] || [ -e "$out/heldout-topup.zarr" ] || $bin synth \
    --scenes "$((HELDOUT_SCENES + HELDOUT_TOPUP))" --seed 404 --out "$out/heldout-topup.zarr"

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
# heldout_search NAME POLICY [critical flags]: NAME's picks of the held-out set in
# $out/<NAME>-picks.json and of the top-up in $out/<NAME>-topup-picks.json.
heldout_search() {
    local name=$1 policy=$2
    shift 2
    local crit=(critical --policy "$policy" --agents "$AGENTS" --radius 60 --allow-fewer
        --threads "$JOBS" --history 10 --start-every 40)
    [ -e "$out/$name-picks.json" ] || run "$name-search" $bin "${crit[@]}" "$@" \
        --data "$out/heldout.zarr" --out "$out/$name-picks.json" --report "$out/$name-report.json"
    [ "$HELDOUT_TOPUP" -eq 0 ] || [ -e "$out/$name-topup-picks.json" ] || run "$name-topup-search" \
        $bin "${crit[@]}" --data "$out/heldout-topup.zarr" --scenes "$topup_scenes" \
        --out "$out/$name-topup-picks.json" --report "$out/$name-topup-report.json"
}
log "critical scenarios of the $(((HELDOUT_SCENES + HELDOUT_TOPUP) * 5)) held-out windows against the base policy"
heldout_search heldout "$base"

# Each policy is evaluated once on the held-out picks (critical and log-replay rows, one flag
# per window; the top-up's in evals/topup/); summarise.py pairs the per-window flags.
# $1: name, $2: checkpoint, $3: the picks' name (heldout: the base policy's), $4: where.
mkdir -p "$out/evals/topup"
evaluate() {
    local picks=${3:-heldout} dir=${4:-$out/evals} tag=eval${3:+-own}-$1 part data e t0
    for part in "" topup; do
        if [ -n "$part" ]; then
            [ "$HELDOUT_TOPUP" -eq 0 ] && continue
            e=$dir/topup/$1.json data=$out/heldout-topup.zarr
        else
            e=$dir/$1.json data=$out/heldout.zarr
        fi
        [ -e "$e" ] && continue
        stopped "$tag${part:+-$part}" && return 1
        mkdir -p "$(dirname "$e")"
        t0=$SECONDS
        $bin eval --data "$data" --critical "$out/$picks${part:+-$part}-picks.json" --history 10 \
            --policy "$2" --json >"$e.tmp" 2>"$out/logs/$tag${part:+-$part}.log" && mv "$e.tmp" "$e" ||
            return 1
        timed "$tag${part:+-$part}" "$t0"
    done
}
# The floor: the DRF ego itself on the held-out picks; and the base policy.
floor() {
    local e=$out/evals/expert.json t0=$SECONDS
    if [ ! -e "$e" ]; then
        stopped expert && return 1
        $bin augment --data "$out/heldout.zarr" --picks "$out/heldout-picks.json" --history 10 \
            --behaviour "$EXPERT" --check-only --json >"$e.tmp" 2>"$out/logs/expert.log" &&
            mv "$e.tmp" "$e" && timed expert "$t0" || return 1
    fi
    e=$out/evals/topup/expert.json t0=$SECONDS
    [ "$HELDOUT_TOPUP" -eq 0 ] || [ -e "$e" ] && return 0
    stopped expert-topup && return 1
    $bin augment --data "$out/heldout-topup.zarr" --picks "$out/heldout-topup-picks.json" \
        --history 10 --behaviour "$EXPERT" --check-only --json >"$e.tmp" 2>"$out/logs/expert-topup.log" &&
        mv "$e.tmp" "$e" && timed expert-topup "$t0"
}
throttle
{ floor && evaluate base "$base"; } & track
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
                wait_one
            done
            throttle
            log "generation $g: $arm, seed $seed, $FT_ITERS iterations"
            { generation "$arm" "$seed" "$g" "$parent" &&
                evaluate "g$g-$arm-s$seed" "$out/g$g/$arm-s$seed/final"; } & track
        done
    done
done
wait_all

# Own-critical rows: each policy's own critical search of the held-out windows (of the first
# OWN_SCENES scenes), evaluated on its own picks.
[ -n "${OWN:-}" ] || OWN=$(for seed in $SEEDS; do for arm in $LATER_ARMS; do
    echo "g$GENERATIONS-$arm-s$seed"; done; done)
[ "$OWN" = none ] && OWN=
own_scenes=0-$((OWN_SCENES < HELDOUT_SCENES ? OWN_SCENES - 1 : HELDOUT_SCENES - 1))
mkdir -p "$out/own" "$out/logs/own"
for name in $OWN; do
    if [[ $name =~ ^g([0-9]+)-([a-z]+)-s([0-9]+)$ ]]; then
        ckpt=$out/g${BASH_REMATCH[1]}/${BASH_REMATCH[2]}-s${BASH_REMATCH[3]}/final
    else
        echo "OWN: $name is not a policy name such as g3-dagger-s11" >&2
        exit 1
    fi
    [ -e "$ckpt" ] || { log "own-critical: no $ckpt, skipped"; continue; }
    throttle
    log "own-critical search of $name on the held-out windows of scenes $own_scenes"
    {
        [ "$OWN_SCENES" -gt "$HELDOUT_SCENES" ] || HELDOUT_TOPUP=0
        heldout_search "own/$name" "$ckpt" --scenes "$own_scenes" &&
            evaluate "$name" "$ckpt" "own/$name" "$out/evals/own"
    } & track
done
wait_all
python3 experiments/summarise.py "$out" "$HELDOUT_WINDOWS" | tee "$out/summary.md"
