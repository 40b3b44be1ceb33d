#!/usr/bin/env bash
# Hand-run container check of deploy/ on a Debian host with no container registry (not part
# of `cargo test` or CI; about 30-60 min on 2 cores, most of it the image's release build):
#
#  1. a Docker engine: Debian's docker.io and docker-compose, `dockerd --storage-driver=vfs`
#     started in the background if none answers;
#  2. the base images the Dockerfile names, made locally: `debian:bookworm-slim` from
#     debootstrap + `docker import`, and `rust:1-slim-bookworm` from it plus gcc and this
#     host's Rust toolchain and crate cache (no registry of images is reachable);
#  3. `docker build -f deploy/Dockerfile` unchanged; Prometheus (Debian's package) and
#     Datasette (PyPI) images built locally under the names compose.yaml takes from
#     PROMETHEUS_IMAGE and DATASETTE_IMAGE; Grafana has no Debian package, so its service is
#     left out here (deploy/validate.sh checks its files);
#  4. `docker-compose up` of the coordinator, two workers, the trainer, Prometheus and
#     Datasette; one batch submitted from the host with this checkout's drfsearch, waited for,
#     and its every combination compared with the in-process search of each window;
#  5. Prometheus scraped the coordinator, both workers and the trainer (their counters moved,
#     `drfsearch_batches{status}` counts the batch as succeeded), Datasette answers the
#     `batch_progress` and `critical_scenes` canned queries with the batch and its critical
#     picks;
#  6. the development cycle on the stack (DRFSEARCH_CHECK_CYCLE=0 skips it): the shipped base
#     policy published from the host and searched, the trainer container's round, the
#     re-validation, and Table 2 equal through GetCycleTable and Datasette; then, when
#     chromium is installed, screenshots of the Datasette pages and of drfsearch_batches in
#     Prometheus, written to DRFSEARCH_SHOTS_DIR (default $work/shots);
#  7. everything torn down (`docker-compose down -v`, the dockerd it started).
#
# Each step prints one `==` line with the time; the summary lines are indented under them.
#
# Run as root from anywhere: `bash deploy/container-check.sh`. Needs a built host binary
# (`cargo build --release -p drfsearch`, or DRFSEARCH_BIN) and the Lyft sample beside the
# checkout (or DRFSEARCH_DATA_DIR, the folder holding lyft-sample/).
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"
work="${DRFSEARCH_CHECK_DIR:-/tmp/drfsearch-container-check}"
bin="${DRFSEARCH_BIN:-$root/target/release/drfsearch}"
data_dir="${DRFSEARCH_DATA_DIR:-$(cd "$root/.." && pwd)/shared/data}"
shots="${DRFSEARCH_SHOTS_DIR:-$work/shots}"
project=drfsearch-check
mkdir -p "$work" "$shots"
t_start=$(date +%s)
log() { echo "== $(date -u +%H:%M:%S) $*"; }
die() { echo "container-check: $*" >&2; exit 1; }

[ -x "$bin" ] || die "no drfsearch binary at $bin (cargo build --release -p drfsearch)"
[ -d "$data_dir/lyft-sample/single_scene.zarr" ] || die "no Lyft sample under $data_dir"
[ "$(id -u)" = 0 ] || die "run as root (apt-get, dockerd)"

# ---------------------------------------------------------------- 1. the engine
started_dockerd=""
cleanup() {
  set +e
  if [ -n "${compose_up:-}" ]; then
    log "tearing down"
    dc down -v --remove-orphans >"$work/down.log" 2>&1
  fi
  if [ -n "$started_dockerd" ]; then
    kill "$started_dockerd" 2>/dev/null
    wait "$started_dockerd" 2>/dev/null
  fi
}
trap cleanup EXIT

if ! docker info >/dev/null 2>&1; then
  log "installing docker.io, docker-compose and debootstrap (Debian)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker.io docker-compose debootstrap \
    >"$work/apt.log" 2>&1 || die "apt-get install failed: $work/apt.log"
  log "starting dockerd --storage-driver=vfs"
  dockerd --storage-driver=vfs >"$work/dockerd.log" 2>&1 &
  started_dockerd=$!
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || die "dockerd did not start: $work/dockerd.log"
fi
command -v docker-compose >/dev/null || DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker-compose >>"$work/apt.log" 2>&1
command -v debootstrap >/dev/null || DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >>"$work/apt.log" 2>&1

export DRFSEARCH_IMAGE=drfsearch:check
export PROMETHEUS_IMAGE=drfsearch-check/prometheus:local
export DATASETTE_IMAGE=drfsearch-check/datasette:local
export DRFSEARCH_DATA_DIR="$data_dir"
# The stack's tokens (compose requires them); the host-side commands below use the client's.
DRFSEARCH_WORKER_TOKEN="$(od -An -N32 -tx1 /dev/urandom | tr -d ' \n')"
DRFSEARCH_CLIENT_TOKEN="$(od -An -N32 -tx1 /dev/urandom | tr -d ' \n')"
export DRFSEARCH_WORKER_TOKEN DRFSEARCH_CLIENT_TOKEN
export DRFSEARCH_TOKEN="$DRFSEARCH_CLIENT_TOKEN"
dc() { docker-compose -p "$project" -f "$root/deploy/compose.yaml" "$@"; }

# ---------------------------------------------------------------- 2. base images
if ! docker image inspect debian:bookworm-slim >/dev/null 2>&1; then
  log "debootstrap bookworm (minbase) -> debian:bookworm-slim"
  rm -rf "$work/rootfs"
  debootstrap --variant=minbase bookworm "$work/rootfs" http://deb.debian.org/debian \
    >"$work/debootstrap.log" 2>&1 || die "debootstrap failed: $work/debootstrap.log"
  tar -C "$work/rootfs" -c . | docker import - debian:bookworm-slim >/dev/null
  rm -rf "$work/rootfs"
fi
if ! docker image inspect rust:1-slim-bookworm >/dev/null 2>&1; then
  log "rust:1-slim-bookworm from debian:bookworm-slim + this host's toolchain and crate cache"
  ctx="$work/rust-base"
  rm -rf "$ctx"; mkdir -p "$ctx"
  toolchain="$(rustc --print sysroot)"
  cp -a "$toolchain" "$ctx/toolchain"
  mkdir -p "$ctx/cargo-home"
  cp -a "${CARGO_HOME:-$HOME/.cargo}/registry" "$ctx/cargo-home/registry"
  # This host's CA bundle too: where registries are reached through a TLS proxy, cargo in
  # the build container then trusts what the host trusts (the crate cache usually suffices).
  cp /etc/ssl/certs/ca-certificates.crt "$ctx/host-ca.crt"
  cat >"$ctx/Dockerfile" <<'EOF'
FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY host-ca.crt /usr/local/share/host-ca.crt
COPY toolchain /usr/local/rust
COPY cargo-home /usr/local/cargo
ENV PATH=/usr/local/rust/bin:$PATH CARGO_HOME=/usr/local/cargo \
    CARGO_HTTP_CAINFO=/usr/local/share/host-ca.crt CARGO_NET_OFFLINE=false
EOF
  docker build -q -t rust:1-slim-bookworm "$ctx" >"$work/rust-base.log" 2>&1 \
    || die "building the Rust base failed: $work/rust-base.log"
  rm -rf "$ctx"
fi

# ---------------------------------------------------------------- 3. images
log "docker build -f deploy/Dockerfile (the release build: the long part)"
t0=$(date +%s)
docker build -f deploy/Dockerfile -t "$DRFSEARCH_IMAGE" . >"$work/build.log" 2>&1 \
  || { tail -30 "$work/build.log"; die "the image build failed: $work/build.log"; }
log "image built in $(( $(date +%s) - t0 )) s: $(docker image inspect -f '{{.Size}}' "$DRFSEARCH_IMAGE") bytes"
docker run --rm "$DRFSEARCH_IMAGE" --version
[ "$(docker run --rm --entrypoint id "$DRFSEARCH_IMAGE" -u)" = 10001 ] || die "the image does not run as 10001"
for name in prometheus datasette; do
  if [ $name = prometheus ]; then tag=$PROMETHEUS_IMAGE; else tag=$DATASETTE_IMAGE; fi
  if docker image inspect "$tag" >/dev/null 2>&1; then continue; fi
  ctx="$work/$name"; rm -rf "$ctx"; mkdir -p "$ctx"
  if [ $name = prometheus ]; then
    printf '%s\n' 'FROM debian:bookworm-slim' \
      'RUN apt-get update && apt-get install -y --no-install-recommends prometheus && rm -rf /var/lib/apt/lists/*' \
      'ENTRYPOINT ["/usr/bin/prometheus"]' >"$ctx/Dockerfile"
  else
    # The wheels come from the host's pip (its proxy and CA settings), installed offline.
    python3 -m pip download --quiet datasette==0.65.1 -d "$ctx/wheels" >"$work/datasette-wheels.log" 2>&1 \
      || die "pip download datasette failed: $work/datasette-wheels.log"
    printf '%s\n' 'FROM debian:bookworm-slim' \
      'RUN apt-get update && apt-get install -y --no-install-recommends python3-venv && rm -rf /var/lib/apt/lists/*' \
      'COPY wheels /tmp/wheels' \
      'RUN python3 -m venv /opt/datasette && /opt/datasette/bin/pip install --quiet --no-index --find-links /tmp/wheels datasette==0.65.1 && rm -rf /tmp/wheels' \
      'ENV PATH=/opt/datasette/bin:$PATH' >"$ctx/Dockerfile"
  fi
  log "image $tag"
  docker build -q -t "$tag" "$ctx" >"$work/$name-image.log" 2>&1 || die "building $tag failed: $work/$name-image.log"
done

# ---------------------------------------------------------------- 4. up, submit, compare
log "docker-compose up (Grafana left out: no package on this host)"
compose_up=1
dc up -d --no-build coordinator worker-1 worker-2 trainer prometheus datasette >"$work/up.log" 2>&1 \
  || { cat "$work/up.log"; die "compose up failed"; }
for _ in $(seq 60); do
  [ "$(docker inspect -f '{{.State.Health.Status}}' "$(dc ps -q coordinator)")" = healthy ] && break
  sleep 2
done
"$bin" health --addr 127.0.0.1:50051 || { dc logs coordinator | tail -20; die "the coordinator is not healthy"; }

log "submitting a batch from the host"
# Four windows of the sample's scene (four shards of 16 combinations, leased to whichever worker
# polls first: one worker may take them all, a shard takes milliseconds), every one compared
# with its own in-process search.
starts=(10 60 110 160)
window_args=(--agents 4 --steps 20 --radius 60)
t0=$(date +%s)
"$bin" submit --coordinator http://127.0.0.1:50051 --data /data/lyft-sample/single_scene.zarr \
  --start "$(IFS=,; echo "${starts[*]}")" "${window_args[@]}" --wait \
  >"$work/submit.out" 2>"$work/submit.err" || { cat "$work/submit.err"; die "the batch failed"; }
batch="$(head -1 "$work/submit.out")"
echo "   batch $batch (${#starts[@]} windows) searched by the compose workers in $(( $(date +%s) - t0 )) s"
for i in "${!starts[@]}"; do
  "$bin" results --coordinator http://127.0.0.1:50051 "$batch" --scene "$i" --json \
    >"$work/distributed-$i.json"
  "$bin" search --data "$data_dir/lyft-sample/single_scene.zarr" --start "${starts[$i]}" \
    "${window_args[@]}" --json >"$work/in-process-$i.json" 2>/dev/null
done
python3 - "$work" "${starts[@]}" <<'EOF'
import json, sys
work, starts = sys.argv[1], sys.argv[2:]
total, picks = 0, []
for i, start in enumerate(starts):
    got = json.load(open(f"{work}/distributed-{i}.json"))
    want = json.load(open(f"{work}/in-process-{i}.json"))["outcome"]
    assert len(got) == len(want["results"]) > 0, (start, len(got), len(want["results"]))
    for g, w in zip(got, want["results"]):
        assert g["index"] == w["index"] and g["cost"] == w["cost"], (start, g, w)
    crit = [g["index"] for g in got if g["critical"]]
    assert crit == [want["critical"]], (start, crit, want["critical"])
    total += len(got)
    picks.append(f"{start}:{crit[0]}")
print(f"   {total} combinations in {len(starts)} windows equal to the in-process search "
      f"(cost bit for bit); critical picks (start:combination) {' '.join(picks)}")
EOF

# ---------------------------------------------------------------- 5. Prometheus, Datasette
log "Prometheus scraped both sides"
sleep 12
q() { curl -fsS --get "http://127.0.0.1:9090/api/v1/query" --data-urlencode "query=$1"; }
python3 - "$(q 'up')" "$(q 'drfsearch_results_persisted_total')" "$(q 'sum by (instance) (drfsearch_worker_rollouts_total)')" "$(q 'drfsearch_batches')" <<'EOF'
import json, sys
up, results, rollouts, batches = (json.loads(a)["data"]["result"] for a in sys.argv[1:])
ups = {r["labels"]["instance"] if "labels" in r else r["metric"]["instance"]: r["value"][1] for r in up}
for t in ("coordinator:9100", "worker-1:9101", "worker-2:9101", "trainer:9101"):
    assert ups.get(t) == "1", ("not up", t, ups)
assert results and float(results[0]["value"][1]) > 0, results
assert sum(float(r["value"][1]) for r in rollouts) > 0, rollouts
print(f"   targets up: {sorted(ups)}; results persisted {results[0]['value'][1]}; "
      f"rollouts per worker {[(r['metric']['instance'], r['value'][1]) for r in rollouts]}")
by_status = {r["metric"]["status"]: r["value"][1] for r in batches}
assert set(by_status) == {"pending", "running", "succeeded", "failed", "cancelled"}, by_status
assert by_status["succeeded"] == "1", by_status
print(f"   drfsearch_batches: {by_status}")
EOF
log "Datasette canned query batch_progress"
for _ in $(seq 30); do curl -fsS http://127.0.0.1:8001/-/versions.json >/dev/null 2>&1 && break; sleep 1; done
curl -fsS "http://127.0.0.1:8001/results/batch_progress.json?_shape=array" >"$work/datasette.json"
python3 - "$work/datasette.json" "$batch" <<'EOF'
import json, sys
rows = json.load(open(sys.argv[1]))
row = next(r for r in rows if r["batch_id"] == sys.argv[2])
assert row["status"] == "succeeded" and row["done_combinations"] == row["total_combinations"], row
print(f"   batch_progress: {row['batch_id']} {row['status']} {row['done_combinations']}/{row['total_combinations']}")
EOF
log "Datasette canned query critical_scenes"
curl -fsS --get "http://127.0.0.1:8001/results/critical_scenes.json" --data-urlencode "batch_id=$batch" \
  --data-urlencode _shape=array >"$work/datasette-critical.json"
python3 - "$work" "${starts[@]}" <<'EOF'
import json, sys
work, starts = sys.argv[1], sys.argv[2:]
rows = {r["start_frame"]: r for r in json.load(open(f"{work}/datasette-critical.json"))}
assert sorted(rows) == sorted(int(s) for s in starts), sorted(rows)
for i, start in enumerate(starts):
    want = json.load(open(f"{work}/in-process-{i}.json"))["outcome"]
    r = rows[int(start)]
    assert r["combination"] == want["critical"], (start, r, want["critical"])
print(f"   critical_scenes: {len(rows)} rows for the batch, each window's critical combination "
      f"as in process (lowest J {min(r['cost'] for r in rows.values()):.3f})")
EOF
# ---------------------------------------------------------------- 6. the cycle (trainer)
# The shipped base policy published from the host, three windows searched against it; the
# batch's critical picks become a round (round trigger batch-complete), the trainer container
# fine-tunes and publishes the child, the coordinator re-validates: Table 2 (GetCycleTable and
# Datasette's table2_per_policy) then has its four rows. DRFSEARCH_CHECK_CYCLE=0 skips it.
if [ "${DRFSEARCH_CHECK_CYCLE:-1}" = 1 ]; then
  log "the development cycle: publish, search, the trainer's round, re-validation"
  t0=$(date +%s)
  coord=(--coordinator http://127.0.0.1:50051)
  "$bin" publish "${coord[@]}" --checkpoint "$root/assets/policies/il-small-synth101" >"$work/publish.out"
  parent="$(grep -o 'il-[0-9a-f]*' "$work/publish.out" | head -1)"
  "$bin" submit "${coord[@]}" --policy "$parent" --data /data/lyft-sample/single_scene.zarr \
    --start 10,60,110 --agents 4 --wait >"$work/submit-il.out" 2>"$work/submit-il.err" \
    || { cat "$work/submit-il.err"; die "the batch against $parent failed"; }
  echo "   published $parent; batch $(head -1 "$work/submit-il.out") searched against it in $(( $(date +%s) - t0 )) s"
  child=""
  for _ in $(seq 180); do
    "$bin" rounds "${coord[@]}" --policy "$parent" --json >"$work/rounds.json"
    state="$(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print(r[0]["status"] + " " + r[0]["child_version"] if r else "none")' "$work/rounds.json")"
    case "$state" in
      ROUND_STATUS_DONE\ il-*) child="${state#* }"; break ;;
      ROUND_STATUS_FAILED*) cat "$work/rounds.json"; dc logs trainer | tail -20; die "the round failed" ;;
    esac
    sleep 5
  done
  [ -n "$child" ] || { dc logs trainer | tail -20; die "no round of $parent completed within 15 min"; }
  "$bin" rounds "${coord[@]}" --json >"$work/rounds-all.json"
  dc logs --no-color trainer 2>/dev/null | grep -o 'published il-.*' | tail -1 | sed 's/^/   trainer: /'
  for _ in $(seq 120); do
    "$bin" table "${coord[@]}" --policy "$child" --json >"$work/table2.json"
    python3 -c 'import json,sys; sys.exit(json.load(open(sys.argv[1]))["incomplete"])' "$work/table2.json" && break
    sleep 5
  done
  curl -fsS "http://127.0.0.1:8001/results/table2_per_policy.json?_shape=array" >"$work/datasette-table2.json"
  python3 - "$work/table2.json" "$work/datasette-table2.json" "$child" <<'EOF'
import json, sys
grpc = json.load(open(sys.argv[1]))
child = sys.argv[3]
assert not grpc["incomplete"], grpc
cols = ("scenarios", "collision_front", "collision_rear", "collision_side", "off_road",
        "aggressive_driving", "interventions")
want = {(r["scenario"], r["policy"]): tuple(r[c] for c in cols) for r in grpc["rows"]}
got = {(r["scenario"], r["policy"]): tuple(r[c] for c in cols)
       for r in json.load(open(sys.argv[2])) if r["child_version"] == child}
assert len(want) == 4 and got == want, (got, want)
print(f"   Table 2 of {child} (GetCycleTable = Datasette table2_per_policy), "
      f"{'/'.join(cols)}:")
for (scenario, policy), v in sorted(want.items(), reverse=True):
    print(f"     {scenario:10} {policy:6} {' '.join(str(x) for x in v)}")
EOF
  sleep 12
  curl -fsS "http://127.0.0.1:8001/results/batch_progress.json?_shape=array" >"$work/datasette.json"
  python3 - "$(q 'drfsearch_batches')" "$work/datasette.json" <<'EOF'
import json, sys
by_status = {r["metric"]["status"]: r["value"][1] for r in json.loads(sys.argv[1])["data"]["result"]}
rows = json.load(open(sys.argv[2]))
succeeded = sum(r["status"] == "succeeded" for r in rows)
assert len(rows) == succeeded and by_status["succeeded"] == str(succeeded), (by_status, rows)
print(f"   drfsearch_batches: {by_status} (Datasette: {succeeded} batches, all succeeded)")
EOF
  echo "   the cycle took $(( $(date +%s) - t0 )) s"
fi

if command -v chromium >/dev/null; then
  log "screenshots (headless Chromium) in $shots"
  shot() {
    local profile; profile="$(mktemp -d)"
    timeout 120 chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
      --disable-background-networking --disable-component-update --disable-sync \
      --user-data-dir="$profile" --window-size=1400,1000 --virtual-time-budget=10000 \
      --screenshot="$shots/$1.png" "$2" \
      >"$work/chromium-$1.log" 2>&1 || true
    rm -rf "$profile"
    if [ -s "$shots/$1.png" ]; then echo "   $shots/$1.png: $2"; else echo "   no screenshot of $2"; fi
  }
  shot datasette-batch-progress "http://127.0.0.1:8001/results/batch_progress"
  shot datasette-critical-scenes "http://127.0.0.1:8001/results/critical_scenes?batch_id=$batch"
  shot datasette-table2 "http://127.0.0.1:8001/results/table2_per_policy"
  shot prometheus-batches "http://127.0.0.1:9090/graph?g0.expr=drfsearch_batches&g0.tab=1"
fi

log "container check passed in $(( $(date +%s) - t_start )) s (logs in $work)"
