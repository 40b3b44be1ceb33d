#!/usr/bin/env bash
# Offline validation of deploy/ (no cluster, no Docker engine, no registry of images):
#
#  1. renders the kustomize base and every overlay (`kubectl kustomize`);
#  2. validates each rendered object against the Kubernetes JSON schemas of several versions,
#     rejecting unknown fields (`kubernetes-validate --strict`, PyPI: the schemas ship in the
#     package), and the KEDA ScaledObject against KEDA's CRD schema (npm
#     `@kubernetes-models/keda`: validators generated from KEDA's CRDs);
#  3. validates compose.yaml against the Compose specification's schema (PyPI
#     `check-jsonschema`, its vendored `compose-spec` schema);
#  4. checks what no schema knows (deploy/validate/check_stack.py): the Grafana dashboard's
#     structure, data sources and metric names (against the names the code records), the
#     Prometheus targets against the compose services, Datasette's canned queries and the
#     dashboard's SQL against a database built from migrations/, and the manifests' cross-field
#     rules (grace period > drain timeout, CPU request = capacity, gRPC probes, ...);
#  5. proves the validators bite: a manifest with an unknown field and a ScaledObject with a
#     mistyped field must be rejected.
#
# Needs python3, node/npm and kubectl (on every machine of this project); installs its Python
# and npm packages, pinned (deploy/validate/requirements.txt, package-lock.json), under
# ${CARGO_TARGET_DIR:-target}/deploy-validate/ and reuses them. About 30 s the first time,
# a few seconds after. Run from anywhere: `bash deploy/validate.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"

# The Kubernetes versions validated against (the gRPC probes need 1.27 or later).
k8s_versions=(1.27.0 1.30.0 1.33.0)

die() { echo "deploy/validate.sh: $*" >&2; exit 1; }
for tool in python3 node npm kubectl; do
  command -v "$tool" >/dev/null || die "$tool is needed and not on PATH"
done

env_dir="${CARGO_TARGET_DIR:-$root/target}/deploy-validate"
mkdir -p "$env_dir"
py="$env_dir/venv/bin/python"
stamp="$env_dir/venv/.requirements"
if ! cmp -s deploy/validate/requirements.txt "$stamp" 2>/dev/null; then
  echo "== installing the Python validators into $env_dir/venv (PyPI)"
  rm -rf "$env_dir/venv"
  python3 -m venv "$env_dir/venv"
  "$py" -m pip install --quiet --disable-pip-version-check -r deploy/validate/requirements.txt \
    || die "pip install -r deploy/validate/requirements.txt failed (is PyPI reachable?)"
  cp deploy/validate/requirements.txt "$stamp"
fi
node_dir="$env_dir/node"
if ! cmp -s deploy/validate/package-lock.json "$node_dir/package-lock.json" 2>/dev/null \
    || [ ! -d "$node_dir/node_modules/@kubernetes-models/keda" ]; then
  echo "== installing the KEDA schema into $node_dir (npm)"
  rm -rf "$node_dir"
  mkdir -p "$node_dir"
  cp deploy/validate/package.json deploy/validate/package-lock.json "$node_dir/"
  (cd "$node_dir" && npm ci --silent --no-audit --no-fund) \
    || die "npm ci of deploy/validate/package.json failed (is the npm registry reachable?)"
fi
cp deploy/validate/check_crds.mjs "$node_dir/"

out="$env_dir/rendered"
rm -rf "$out"
mkdir -p "$out"

echo "== kustomize: rendering"
kustomizations=(deploy/k8s/base)
for o in deploy/k8s/overlays/*/; do kustomizations+=("${o%/}"); done
for k in "${kustomizations[@]}"; do
  name="$(echo "$k" | tr '/' '_')"
  kubectl kustomize "$k" > "$out/$name.yaml" || die "kubectl kustomize $k failed"
  echo "   $k: $(grep -c '^kind:' "$out/$name.yaml") objects"
done

echo "== Kubernetes schemas (kubernetes-validate --strict, ${k8s_versions[*]})"
for f in "$out"/*.yaml; do
  for v in "${k8s_versions[@]}"; do
    log="$("$env_dir/venv/bin/kubernetes-validate" --strict --quiet -k "$v" "$f" 2>&1)" \
      || die "$(basename "$f") fails the Kubernetes $v schemas:"$'\n'"$log"
    # Only the KEDA custom resource may lack a built-in schema (checked just below).
    unknown="$(grep "Couldn't find schema" <<<"$log" | grep -v 'kind ScaledObject with api version keda.sh/v1alpha1' || true)"
    [ -z "$unknown" ] || die "objects without a schema in $(basename "$f"):"$'\n'"$unknown"
  done
  echo "   $(basename "$f"): every built-in object valid"
done

echo "== KEDA ScaledObject schema (@kubernetes-models/keda)"
"$py" deploy/validate/check_stack.py extract-crds "$out" "$out/crds.json"
node "$node_dir/check_crds.mjs" "$out/crds.json"

echo "== compose.yaml (check-jsonschema, compose-spec)"
"$env_dir/venv/bin/check-jsonschema" --builtin-schema vendor.compose-spec deploy/compose.yaml
# Where a Compose implementation is installed, its own parser too (not needed, not installed).
if command -v docker-compose >/dev/null; then
  DRFSEARCH_DATA_DIR=/nonexistent docker-compose -f deploy/compose.yaml config -q \
    || die "docker-compose config rejects deploy/compose.yaml"
  echo "   docker-compose $(docker-compose version --short 2>/dev/null) config: ok"
fi

echo "== dashboards, scrape targets, canned queries, cross-field rules"
"$py" deploy/validate/check_stack.py check "$out"

echo "== the validators reject broken input"
"$py" deploy/validate/check_stack.py break "$out"
if "$env_dir/venv/bin/kubernetes-validate" --strict --quiet -k "${k8s_versions[0]}" \
    "$out/broken-deployment.yaml" >/dev/null 2>&1; then
  die "kubernetes-validate accepted a Deployment with an unknown field"
fi
if node "$node_dir/check_crds.mjs" "$out/broken-crds.json" >/dev/null 2>&1; then
  die "the KEDA schema accepted a ScaledObject with a mistyped field"
fi
if "$env_dir/venv/bin/check-jsonschema" --builtin-schema vendor.compose-spec \
    "$out/broken-compose.yaml" >/dev/null 2>&1; then
  die "check-jsonschema accepted a compose file with an unknown service key"
fi
echo "   an unknown Deployment field, a mistyped ScaledObject field and an unknown compose key are rejected"

echo "deploy/validate.sh: all deploy/ checks passed"
