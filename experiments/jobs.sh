# Background jobs for the experiment scripts (sourced): at most $JOBS at a time, and no failure
# lost. Start each job as `cmd & track`: its pid is recorded, and wait_all waits for every
# recorded pid by name, which gives the exit status even of a job that ended long before (bash
# keeps the statuses of its background children until they are waited for) — walking `jobs -p`
# instead missed a job already gone from the job table, and lost its failure. A job that
# `wait -n` reaps while throttling is counted here (jobs_failed) and dropped from the record.
jobs_failed=0
job_pids=()
# Records the job just started in the background ($!).
track() { job_pids+=("$!"); }
# Waits for one background job to end, counting it when it failed.
wait_one() {
    local pid="" rc=0 p kept=()
    wait -n -p pid || rc=$?
    [ -n "${pid:-}" ] || return 0
    [ "$rc" -eq 0 ] || jobs_failed=$((jobs_failed + 1))
    for p in "${job_pids[@]}"; do [ "$p" = "$pid" ] || kept+=("$p"); done
    job_pids=("${kept[@]}")
}
# Returns once fewer than $JOBS background jobs run.
throttle() { while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait_one; done; }
# Waits for every recorded background job; fails if any job (reaped here or before) failed.
wait_all() {
    local p
    for p in "${job_pids[@]}"; do wait "$p" || jobs_failed=$((jobs_failed + 1)); done
    job_pids=()
    [ "$jobs_failed" -eq 0 ] || { echo "$jobs_failed background job(s) failed" >&2; return 1; }
}
