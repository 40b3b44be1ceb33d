# Background jobs for the experiment scripts (sourced): at most $JOBS at a time, and no failure
# lost. A job that `wait -n` reaps while throttling is gone from `jobs` afterwards, so its exit
# status is counted here (jobs_failed); wait_all waits for the rest and fails if any job failed,
# wherever it was reaped.
jobs_failed=0
# Waits for one background job to end, counting it when it failed.
wait_one() { wait -n || jobs_failed=$((jobs_failed + 1)); }
# Returns once fewer than $JOBS background jobs run.
throttle() { while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait_one; done; }
# Waits for every background job; fails if any job (reaped here or before) failed.
wait_all() {
    local p
    for p in $(jobs -p); do wait "$p" || jobs_failed=$((jobs_failed + 1)); done
    [ "$jobs_failed" -eq 0 ] || { echo "$jobs_failed background job(s) failed" >&2; return 1; }
}
