"""Checks of deploy/ that no schema knows, for deploy/validate.sh.

    check_stack.py extract-crds RENDERED_DIR OUT.json   custom resources of the renders, as JSON
    check_stack.py check RENDERED_DIR                   every cross-file and cross-field rule
    check_stack.py break RENDERED_DIR                   broken copies the validators must reject

RENDERED_DIR holds `kubectl kustomize` output, one YAML file per kustomization. Paths are
relative to the repository root (the script's working directory).
"""

import copy
import glob
import json
import os
import re
import sqlite3
import sys

import yaml

ROOT = os.getcwd()
DEPLOY = os.path.join(ROOT, "deploy")
failures = []


def fail(msg):
    failures.append(msg)


def load_yaml(path):
    with open(path, encoding="utf-8") as f:
        return yaml.safe_load(f)


def renders(rendered_dir):
    """(file name, [objects]) of every rendered kustomization."""
    out = []
    for path in sorted(glob.glob(os.path.join(rendered_dir, "deploy_k8s_*.yaml"))):
        with open(path, encoding="utf-8") as f:
            docs = [d for d in yaml.safe_load_all(f) if d]
        out.append((os.path.basename(path), docs))
    if not out:
        fail(f"no rendered manifests in {rendered_dir}")
    return out


def seconds(value):
    """'45s', '1m30s' or a number of seconds."""
    if isinstance(value, (int, float)):
        return float(value)
    total, matched = 0.0, False
    for n, unit in re.findall(r"(\d+(?:\.\d+)?)(h|ms|m|s)", str(value)):
        matched = True
        total += float(n) * {"h": 3600, "m": 60, "s": 1, "ms": 0.001}[unit]
    if not matched:
        raise ValueError(f"not a duration: {value!r}")
    return total


# ---------------------------------------------------------------- metric names in the code


def recorded_metrics():
    """Every metric name the Rust code records (`metrics::counter!("drfsearch_...")` etc.)."""
    names = set()
    pattern = re.compile(r'(?:counter|gauge|histogram)!\(\s*"(drfsearch_[a-z0-9_]+)"')
    for crate in ("coordinator", "worker"):
        for path in glob.glob(os.path.join(ROOT, crate, "src", "**", "*.rs"), recursive=True):
            with open(path, encoding="utf-8") as f:
                names.update(pattern.findall(f.read()))
    if not names:
        fail("found no recorded metrics in coordinator/src and worker/src")
    return names


def metric_family(name):
    """The recorded name behind an exported series name (summaries and histograms add these)."""
    for suffix in ("_bucket", "_count", "_sum"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


# ---------------------------------------------------------------- compose


def compose():
    return load_yaml(os.path.join(DEPLOY, "compose.yaml"))


def flag_value(command, flag):
    """`--flag=value` or `--flag value` of a command list."""
    for i, arg in enumerate(command or []):
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
        if arg == flag and i + 1 < len(command):
            return command[i + 1]
    return None


def check_compose():
    c = compose()
    services = c["services"]
    for need in ("coordinator", "worker-1", "worker-2", "trainer", "prometheus", "grafana",
                 "datasette"):
        if need not in services:
            fail(f"compose.yaml: no service {need}")
    coord = services.get("coordinator", {})
    if not any(str(v).startswith("results:") for v in coord.get("volumes", [])):
        fail("compose.yaml: the coordinator's database is not on the named volume `results`")
    db = flag_value(coord.get("command"), "--db") or ""
    for name in ("datasette",):
        mounts = [str(v) for v in services.get(name, {}).get("volumes", [])]
        results = [m for m in mounts if m.startswith("results:")]
        if not results or not results[0].endswith(":ro"):
            fail(f"compose.yaml: {name} must mount the results volume read-only")
        elif not db.startswith(results[0].split(":")[1] + "/"):
            fail(f"compose.yaml: {name} mounts the results volume where {db} is not")
    for v in services.get("grafana", {}).get("volumes", []):
        if str(v).startswith("results:") and not str(v).endswith(":ro"):
            fail("compose.yaml: grafana must not mount the results volume writable")
    if db and not any(db == a for a in services.get("datasette", {}).get("command", [])):
        fail(f"compose.yaml: datasette does not serve the coordinator's database {db}")
    for name, s in services.items():
        if "worker" in (s.get("command") or [""])[0:1]:
            grace = seconds(s.get("stop_grace_period", "10s"))
            if grace <= 30:
                fail(f"compose.yaml: {name}'s stop_grace_period {grace} s is not longer than "
                     "the worker's 30 s drain timeout")
            if not s.get("healthcheck", {}).get("disable"):
                fail(f"compose.yaml: {name} serves no gRPC; disable the image's health check")
    return c


def check_prometheus(c):
    prom = load_yaml(os.path.join(DEPLOY, "prometheus", "prometheus.yml"))
    targets = set()
    for job in prom.get("scrape_configs", []):
        for sc in job.get("static_configs", []):
            targets.update(sc.get("targets", []))
    services = c["services"]
    scraped = set()
    for name, s in services.items():
        listen = flag_value(s.get("command"), "--metrics-listen")
        if listen:
            port = listen.rsplit(":", 1)[1]
            if f"{name}:{port}" not in targets:
                fail(f"prometheus.yml does not scrape {name}:{port} (its --metrics-listen)")
            scraped.add(f"{name}:{port}")
        elif (s.get("image") or "").startswith("${DRFSEARCH_IMAGE"):
            fail(f"compose.yaml: {name} runs drfsearch without --metrics-listen")
    for t in targets - scraped - {"localhost:9090"}:
        fail(f"prometheus.yml scrapes {t}, which no compose service serves")


# ---------------------------------------------------------------- Grafana


REQUIRED_PANELS = {
    "queue depth": "drfsearch_queue_depth_shards",
    "results": "drfsearch_results_persisted_total",
    "rollouts": "drfsearch_worker_rollouts_total",
    "pollwork": "drfsearch_poll_seconds",
    "live workers": "drfsearch_workers_live",
    "failed shards": "drfsearch_shards_failed_total",
    "batches by status": "drfsearch_batches",
}
PANEL_TYPES = {"timeseries", "stat", "gauge", "bargauge", "table", "piechart", "text",
               "barchart", "heatmap", "state-timeline"}


def check_grafana(c, metrics):
    ds_file = load_yaml(os.path.join(DEPLOY, "grafana", "provisioning", "datasources",
                                     "datasource.yaml"))
    datasources = {d["uid"]: d for d in ds_file.get("datasources", [])}
    if not any(d.get("isDefault") for d in datasources.values()):
        fail("datasource.yaml: no default data source")
    prov = load_yaml(os.path.join(DEPLOY, "grafana", "provisioning", "dashboards",
                                  "dashboards.yaml"))
    grafana = c["services"]["grafana"]
    mounts = {str(v).split(":")[1]: str(v).split(":")[0] for v in grafana.get("volumes", [])}
    for p in prov.get("providers", []):
        path = p.get("options", {}).get("path")
        if mounts.get(path) != "./grafana/dashboards":
            fail(f"dashboards.yaml loads {path}, where compose mounts no dashboards folder")
    plugins = str(grafana.get("environment", {}).get("GF_INSTALL_PLUGINS", ""))
    for d in datasources.values():
        if d["type"] not in ("prometheus",) and d["type"] not in plugins:
            fail(f"data source {d['uid']} of type {d['type']} is neither built in nor installed")

    boards = sorted(glob.glob(os.path.join(DEPLOY, "grafana", "dashboards", "*.json")))
    if not boards:
        fail("no dashboard JSON in deploy/grafana/dashboards")
    sql = []
    for path in boards:
        name = os.path.relpath(path, ROOT)
        with open(path, encoding="utf-8") as f:
            board = json.load(f)
        for key in ("uid", "title", "panels", "schemaVersion", "time"):
            if key not in board:
                fail(f"{name}: no `{key}`")
        ids, cells, found = set(), set(), {}
        for p in board.get("panels", []):
            pid, title = p.get("id"), p.get("title", "")
            where = f"{name} panel {pid} ({title})"
            if not isinstance(pid, int) or pid in ids:
                fail(f"{where}: ids must be unique integers")
            ids.add(pid)
            if p.get("type") not in PANEL_TYPES:
                fail(f"{where}: unknown panel type {p.get('type')!r}")
            g = p.get("gridPos", {})
            if not all(isinstance(g.get(k), int) for k in "hwxy") or g["x"] + g["w"] > 24:
                fail(f"{where}: gridPos {g} is not inside the 24-column grid")
            else:
                for x in range(g["x"], g["x"] + g["w"]):
                    for y in range(g["y"], g["y"] + g["h"]):
                        if (x, y) in cells:
                            fail(f"{where}: overlaps another panel at column {x}, row {y}")
                        cells.add((x, y))
            targets = p.get("targets", [])
            if not targets:
                fail(f"{where}: no queries")
            refs = [t.get("refId") for t in targets]
            if len(set(refs)) != len(refs) or None in refs:
                fail(f"{where}: refIds {refs} must be present and unique")
            text = ""
            for t in targets:
                uid = (t.get("datasource") or p.get("datasource") or {}).get("uid")
                ds = datasources.get(uid)
                if ds is None:
                    fail(f"{where}: data source {uid!r} is not provisioned")
                    continue
                if ds["type"] == "prometheus":
                    expr = t.get("expr", "")
                    if expr.count("(") != expr.count(")") or expr.count("{") != expr.count("}"):
                        fail(f"{where}: unbalanced PromQL {expr!r}")
                    for m in re.findall(r"drfsearch_[a-z0-9_]+", expr):
                        if metric_family(m) not in metrics:
                            fail(f"{where}: metric {m} is recorded nowhere in the code")
                    text += expr
                else:
                    q = t.get("rawQueryText") or t.get("queryText") or ""
                    sql.append((where, q))
                    text += q
            for key, needle in REQUIRED_PANELS.items():
                # The whole name: drfsearch_batches is not drfsearch_batches_submitted_total.
                if key in title.lower() and re.search(re.escape(needle) + r"(?![a-z0-9_])",
                                                      text):
                    found[key] = pid
        for key in REQUIRED_PANELS:
            if key not in found:
                fail(f"{name}: no panel for {key!r} reading {REQUIRED_PANELS[key]}")
        print(f"   {name}: {len(ids)} panels, every required one present")
    return sql


# ---------------------------------------------------------------- SQL against the schema


def migrated_database():
    db = sqlite3.connect(":memory:")
    files = sorted(glob.glob(os.path.join(ROOT, "migrations", "*.sql")))
    if not files:
        fail("no migrations/*.sql")
    for path in files:
        with open(path, encoding="utf-8") as f:
            db.executescript(f.read())
    return db


def check_sql(c, grafana_sql):
    db = migrated_database()
    meta = load_yaml(os.path.join(DEPLOY, "datasette", "metadata.yaml"))
    served = flag_value(c["services"]["datasette"].get("command"), "serve")
    dbs = meta.get("databases", {})
    coord_db = flag_value(c["services"]["coordinator"].get("command"), "--db")
    stem = os.path.splitext(os.path.basename(coord_db or ""))[0]
    if stem not in dbs:
        fail(f"datasette metadata names databases {list(dbs)}, the served file is {stem}")
    queries = dbs.get(stem, {}).get("queries", {})
    for need, view in (("batch_progress", "batch_summary"),
                       ("critical_scenes", "scene_critical_results"),
                       ("table2_per_policy", "cycle_table")):
        if view not in queries.get(need, {}).get("sql", ""):
            fail(f"datasette metadata: canned query {need} does not read {view}")
    checked = 0
    for name, q in list(queries.items()):
        if q.get("write"):
            fail(f"datasette canned query {name} writes")
        text = q["sql"]
        params = {p: "" for p in re.findall(r":([a-z_]+)", text)}
        try:
            db.execute(text, params).fetchall()
            checked += 1
        except sqlite3.Error as e:
            fail(f"datasette canned query {name}: {e}")
    for where, text in grafana_sql:
        try:
            db.execute(text).fetchall()
            checked += 1
        except sqlite3.Error as e:
            fail(f"{where}: {e}")
    del served
    print(f"   {checked} canned and dashboard SQL queries run against the migrated schema")


# ---------------------------------------------------------------- Kubernetes cross-field rules


def env_of(container, objects):
    """A container's environment from its env list and the ConfigMaps of its envFrom."""
    env = {}
    maps = {o["metadata"]["name"]: o.get("data", {}) for o in objects if o["kind"] == "ConfigMap"}
    for ref in container.get("envFrom", []):
        name = ref.get("configMapRef", {}).get("name")
        if name is not None:
            if name not in maps:
                fail(f"container {container['name']} reads ConfigMap {name}, not rendered")
            env.update(maps.get(name, {}))
    for e in container.get("env", []):
        if "value" in e:
            env[e["name"]] = e["value"]
    return env


def cpu(q):
    q = str(q)
    return float(q[:-1]) / 1000 if q.endswith("m") else float(q)


def check_k8s(rendered_dir):
    for fname, objs in renders(rendered_dir):
        by = {}
        for o in objs:
            by.setdefault(o["kind"], {})[o["metadata"]["name"]] = o
        workloads = {**by.get("Deployment", {}), **by.get("StatefulSet", {})}
        where = fname
        coord = by.get("StatefulSet", {}).get("drfsearch-coordinator")
        worker = by.get("Deployment", {}).get("drfsearch-worker")
        trainer = by.get("Deployment", {}).get("drfsearch-trainer")
        so = by.get("ScaledObject", {}).get("drfsearch-worker")
        if not (coord and worker and trainer and so):
            fail(f"{where}: coordinator StatefulSet, worker and trainer Deployments and the "
                 "ScaledObject must all be rendered")
            continue
        # Coordinator: one replica, native gRPC probes on the port that serves health (the
        # plaintext health-only listener where one is set, since the kubelet's gRPC probes
        # speak no TLS; the listen port otherwise), that port declared, DB on the claim.
        if coord["spec"].get("replicas") != 1:
            fail(f"{where}: the coordinator must have exactly one replica (one SQLite writer)")
        c = coord["spec"]["template"]["spec"]["containers"][0]
        cenv = env_of(c, objs)
        listen_port = int(cenv.get("DRFSEARCH_LISTEN", "127.0.0.1:50051").rsplit(":", 1)[1])
        health = cenv.get("DRFSEARCH_HEALTH_LISTEN")
        port = int(health.rsplit(":", 1)[1]) if health else listen_port
        if cenv.get("DRFSEARCH_TLS_CERT") and not health:
            fail(f"{where}: the coordinator serves TLS but sets no DRFSEARCH_HEALTH_LISTEN: "
                 "the kubelet's gRPC probes cannot speak TLS")
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            if c.get(probe, {}).get("grpc", {}).get("port") != port:
                fail(f"{where}: the coordinator's {probe} is not a gRPC probe on port {port}")
        declared = {p.get("containerPort") for p in c.get("ports", [])}
        if not {listen_port, port} <= declared:
            fail(f"{where}: the coordinator's ports {sorted(declared)} do not declare "
                 f"{listen_port} (DRFSEARCH_LISTEN) and {port} (health)")
        db_dir = os.path.dirname(cenv.get("DRFSEARCH_DB", ""))
        claims = {t["metadata"]["name"] for t in coord["spec"].get("volumeClaimTemplates", [])}
        if not any(m["mountPath"] == db_dir and m["name"] in claims
                   for m in c.get("volumeMounts", [])):
            fail(f"{where}: {db_dir} (DRFSEARCH_DB) is not on a volumeClaimTemplate")
        # Workers: grace > drain, CPU = capacity, replicas left to KEDA.
        w = worker["spec"]["template"]["spec"]
        wc = w["containers"][0]
        wenv = env_of(wc, objs)
        drain = float(wenv.get("DRFSEARCH_DRAIN_TIMEOUT_S", 30))
        grace = w.get("terminationGracePeriodSeconds", 30)
        if grace <= drain:
            fail(f"{where}: worker terminationGracePeriodSeconds {grace} <= drain timeout {drain}")
        capacity = int(wenv.get("DRFSEARCH_WORKER_CAPACITY", 1))
        req = cpu(wc.get("resources", {}).get("requests", {}).get("cpu", 0))
        if req != capacity or "limits" not in wc.get("resources", {}):
            fail(f"{where}: worker CPU request {req} != DRFSEARCH_WORKER_CAPACITY {capacity}, "
                 "or no limits")
        if "replicas" in worker["spec"]:
            fail(f"{where}: the worker Deployment sets replicas, which KEDA owns")
        # Workers and the trainer reach the coordinator Service on its listen port, over TLS
        # with a CA file where the coordinator serves TLS.
        scheme = "https" if cenv.get("DRFSEARCH_TLS_CERT") else "http"
        want = f"{scheme}://drfsearch-coordinator:{listen_port}"
        for role, spec_ in (("worker", w), ("trainer", trainer["spec"]["template"]["spec"])):
            renv = env_of(spec_["containers"][0], objs)
            if renv.get("DRFSEARCH_COORDINATOR", "").rstrip("/") != want:
                fail(f"{where}: the {role} points at {renv.get('DRFSEARCH_COORDINATOR')!r}, "
                     f"not the coordinator Service {want}")
            if scheme == "https" and not renv.get("DRFSEARCH_CA_FILE"):
                fail(f"{where}: the {role} talks TLS without DRFSEARCH_CA_FILE")
        # ScaledObject: the worker Deployment, to zero, on queue depth, cooldown > lease.
        spec = so["spec"]
        if spec.get("scaleTargetRef", {}).get("name") not in by.get("Deployment", {}):
            fail(f"{where}: the ScaledObject scales {spec.get('scaleTargetRef')}, not rendered")
        if spec.get("minReplicaCount") != 0:
            fail(f"{where}: the ScaledObject must scale to zero")
        lease = float(cenv.get("DRFSEARCH_LEASE_S", 60))
        if spec.get("cooldownPeriod", 300) <= lease:
            fail(f"{where}: cooldownPeriod must exceed the lease time {lease} s")
        trig = spec.get("triggers", [{}])[0]
        if trig.get("type") != "prometheus" or "drfsearch_queue_depth_shards" not in \
                trig.get("metadata", {}).get("query", ""):
            fail(f"{where}: the ScaledObject does not scale on drfsearch_queue_depth_shards")
        threshold = float(trig.get("metadata", {}).get("threshold", 0))
        prefetch = int(wenv.get("DRFSEARCH_WORKER_PREFETCH", 1))
        if threshold < capacity + prefetch:
            fail(f"{where}: threshold {threshold} below capacity + prefetch "
                 f"({capacity} + {prefetch}): replicas would start with nothing to lease")
        # Selectors: Services, PDBs and NetworkPolicies select rendered pods.
        pods = [(n, o["spec"]["template"]["metadata"].get("labels", {}))
                for n, o in workloads.items()]

        def selects(sel):
            labels = sel.get("matchLabels", sel) if isinstance(sel, dict) else {}
            exprs = sel.get("matchExpressions", []) if isinstance(sel, dict) else []
            hits = []
            for n, lab in pods:
                ok = all(lab.get(k) == v for k, v in labels.items()
                         if k not in ("matchExpressions",))
                for e in exprs:
                    if e["operator"] == "In":
                        ok = ok and lab.get(e["key"]) in e["values"]
                if ok:
                    hits.append(n)
            return hits

        for n, s in by.get("Service", {}).items():
            if not selects(s["spec"].get("selector", {})):
                fail(f"{where}: Service {n} selects no pod")
        for n, p in by.get("PodDisruptionBudget", {}).items():
            if not selects(p["spec"].get("selector", {})):
                fail(f"{where}: PodDisruptionBudget {n} selects no pod")
        for n, p in by.get("NetworkPolicy", {}).items():
            if not selects(p["spec"].get("podSelector", {})):
                fail(f"{where}: NetworkPolicy {n} selects no pod")
        for d in (worker, trainer):
            lab = d["spec"]["template"]["metadata"].get("labels", {})
            if lab.get("drfsearch.io/coordinator-client") != "true":
                fail(f"{where}: {d['metadata']['name']} pods may not reach the coordinator")
        images = {ct["image"] for o in workloads.values()
                  for ct in o["spec"]["template"]["spec"]["containers"]}
        if len(images) != 1:
            fail(f"{where}: the workloads run different images {images}")
        print(f"   {where}: cross-field rules hold")


# ---------------------------------------------------------------- commands


def extract_crds(rendered_dir, out):
    docs = []
    for fname, objs in renders(rendered_dir):
        for o in objs:
            if "." in o.get("apiVersion", "").split("/")[0] and \
                    not o["apiVersion"].split("/")[0].endswith(".k8s.io"):
                docs.append({"file": fname, "doc": o})
    with open(out, "w", encoding="utf-8") as f:
        json.dump(docs, f)


def write_broken(rendered_dir):
    fname, objs = renders(rendered_dir)[0]
    dep = copy.deepcopy(next(o for o in objs if o["kind"] == "Deployment"))
    dep["spec"]["template"]["spec"]["containers"][0]["livenessProbes"] = {}
    with open(os.path.join(rendered_dir, "broken-deployment.yaml"), "w") as f:
        yaml.safe_dump(dep, f)
    so = copy.deepcopy(next(o for o in objs if o["kind"] == "ScaledObject"))
    so["spec"]["minReplicaCount"] = "zero"
    with open(os.path.join(rendered_dir, "broken-crds.json"), "w") as f:
        json.dump([{"file": "broken", "doc": so}], f)
    c = compose()
    c["services"]["coordinator"]["imagee"] = "typo"
    with open(os.path.join(rendered_dir, "broken-compose.yaml"), "w") as f:
        yaml.safe_dump(c, f)


def main(argv):
    if len(argv) >= 3 and argv[1] == "extract-crds":
        extract_crds(argv[2], argv[3])
    elif len(argv) == 3 and argv[1] == "check":
        metrics = recorded_metrics()
        c = check_compose()
        check_prometheus(c)
        grafana_sql = check_grafana(c, metrics)
        check_sql(c, grafana_sql)
        check_k8s(argv[2])
        print(f"   compose services, scrape targets and {len(metrics)} recorded metric names "
              "agree")
    elif len(argv) == 3 and argv[1] == "break":
        write_broken(argv[2])
    else:
        sys.exit(__doc__)
    if failures:
        for f in failures:
            print(f"FAIL {f}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main(sys.argv)
