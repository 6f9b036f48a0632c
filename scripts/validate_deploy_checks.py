#!/usr/bin/env python3
"""Checks of deploy/ that no schema can make: the pieces must agree with each other.

Called by scripts/validate-deploy.sh inside its tool venv (PyYAML, envoy-data-plane):

    validate_deploy_checks.py render   KUSTOMIZE_DIR OUT.yaml   # fallback when kubectl is absent
    validate_deploy_checks.py envoy    ENVOY.yaml               # proto-schema check of the bootstrap
    validate_deploy_checks.py crosscheck RENDERED.yaml ENVOY.yaml UNIT ENV_EXAMPLE
    validate_deploy_checks.py healthcheck Dockerfile            # run HEALTHCHECK on loopback

Each command prints what it checked and exits 1 on the first class of failure it finds.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import yaml

ROUTE_HEADER = "x-sqdm-session-id"


class CheckError(Exception):
    pass


def require(cond: bool, msg: str) -> None:
    if not cond:
        raise CheckError(msg)


# --- render: a kustomize stand-in for machines without kubectl ------------------------------


def render(kdir: Path, out: Path) -> None:
    """Concatenates the base's resources and builds its ConfigMap generators.

    Covers exactly what deploy/k8s/kustomization.yaml uses (resources, configMapGenerator with
    envs/files, images newTag); generated names get no hash suffix, and the references to them
    are left as written, so they still match. Anything else in the kustomization is an error.
    """
    k = yaml.safe_load((kdir / "kustomization.yaml").read_text())
    known = {"apiVersion", "kind", "labels", "resources", "images", "configMapGenerator"}
    require(set(k) <= known, f"render fallback does not handle {sorted(set(k) - known)}")
    docs = []
    for res in k["resources"]:
        docs.extend(d for d in yaml.safe_load_all((kdir / res).read_text()) if d)
    for gen in k.get("configMapGenerator", []):
        data = {}
        for env in gen.get("envs", []):
            for line in (kdir / env).read_text().splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    key, _, value = line.partition("=")
                    data[key] = value
        for f in gen.get("files", []):
            data[Path(f).name] = (kdir / f).read_text()
        labels = gen.get("options", {}).get("labels", {})
        docs.append(
            {
                "apiVersion": "v1",
                "kind": "ConfigMap",
                "metadata": {"name": gen["name"], "labels": labels},
                "data": data,
            }
        )
    tags = {i["name"]: i.get("newTag") for i in k.get("images", [])}
    for d in docs:
        for c in pod_spec(d).get("containers", []) if pod_spec(d) else []:
            if c["image"] in tags and tags[c["image"]]:
                c["image"] = f"{c['image']}:{tags[c['image']]}"
    out.write_text(yaml.safe_dump_all(docs, sort_keys=False))
    print(f"rendered {len(docs)} objects from {kdir} (Python fallback, no name hashes)")


# --- envoy: the bootstrap against Envoy's own protobuf schema ---------------------------------


def any_types(node):
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "@type":
                yield value
            else:
                yield from any_types(value)
    elif isinstance(node, list):
        for value in node:
            yield from any_types(value)


def check_envoy_schema(path: Path) -> None:
    """Parses the bootstrap into envoy_data_plane's generated v3 messages.

    That rejects unknown fields, wrong types, bad enum values and malformed durations at every
    depth, inside typed_config Any messages too (their modules are imported so the type URLs
    resolve). It does not run Envoy's semantic validation (required fields, cross references),
    which needs an Envoy binary; the crosscheck command covers the references that matter here.
    """
    cfg = yaml.safe_load(path.read_text())
    type_urls = sorted(set(any_types(cfg)))
    for url in type_urls:
        full = url.split("/", 1)[1]
        module = "envoy_data_plane." + full.rsplit(".", 1)[0]
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise CheckError(f"unknown typed_config type {url}: {e}") from e
    from envoy_data_plane.envoy.config.bootstrap.v3 import Bootstrap

    try:
        Bootstrap.from_dict(cfg)
    except (KeyError, ValueError, TypeError) as e:
        raise CheckError(f"{path}: not a valid envoy.config.bootstrap.v3.Bootstrap: {e}") from e
    print(f"{path}: valid Bootstrap ({len(type_urls)} typed_config types resolved)")


# --- crosscheck -------------------------------------------------------------------------------


def pod_spec(doc: dict) -> dict | None:
    if doc.get("kind") in ("StatefulSet", "Deployment"):
        return doc["spec"]["template"]["spec"]
    return None


def by_kind(docs, kind):
    return [d for d in docs if d.get("kind") == kind]


def one(docs, kind, pred=lambda d: True):
    found = [d for d in by_kind(docs, kind) if pred(d)]
    require(len(found) == 1, f"expected one {kind}, found {len(found)}")
    return found[0]


def matches(selector: dict, labels: dict) -> bool:
    return all(labels.get(k) == v for k, v in selector.items())


def port_of(container: dict, ref) -> int:
    if isinstance(ref, int):
        return ref
    for p in container.get("ports", []):
        if p.get("name") == ref:
            return p["containerPort"]
    raise CheckError(f"container {container['name']} has no port named {ref!r}")


def crosscheck(rendered: Path, envoy_path: Path, unit: Path, env_example: Path) -> None:
    docs = [d for d in yaml.safe_load_all(rendered.read_text()) if d]
    checks = []

    sts = one(docs, "StatefulSet")
    learner = sts["spec"]["template"]["spec"]["containers"][0]
    pod_labels = sts["spec"]["template"]["metadata"]["labels"]
    require(matches(sts["spec"]["selector"]["matchLabels"], pod_labels), "StatefulSet selector")
    grpc_port = port_of(learner, "grpc")
    http_port = port_of(learner, "http")
    env = {e["name"]: e.get("value") for e in learner.get("env", [])}
    require(env.get("SQDM_GRPC_ADDR") == f"0.0.0.0:{grpc_port}", "SQDM_GRPC_ADDR vs grpc port")
    require(env.get("SQDM_HTTP_ADDR") == f"0.0.0.0:{http_port}", "SQDM_HTTP_ADDR vs http port")
    checks.append("learner listen addresses match its container ports")

    probes = {k: learner.get(k) for k in ("livenessProbe", "readinessProbe", "startupProbe")}
    require(all(probes.values()), "learner lacks a liveness, readiness or startup probe")
    require(probes["livenessProbe"].get("grpc", {}).get("port") == grpc_port, "liveness: gRPC")
    require(probes["readinessProbe"]["httpGet"]["path"] == "/readyz", "readiness: /readyz")
    for name, probe in probes.items():
        target = probe.get("grpc") or probe.get("httpGet")
        require(port_of(learner, target["port"]) in (grpc_port, http_port), f"{name} port")
    checks.append("probes: gRPC health on the gRPC port, /readyz and /healthz on the HTTP port")

    # Security posture.
    for d in by_kind(docs, "StatefulSet") + by_kind(docs, "Deployment"):
        spec = pod_spec(d)
        require(spec["securityContext"].get("runAsNonRoot") is True, f"{d['kind']} non-root")
        for c in spec["containers"]:
            sc = c.get("securityContext", {})
            require(sc.get("readOnlyRootFilesystem") is True, f"{c['name']}: read-only root")
            require(sc.get("allowPrivilegeEscalation") is False, f"{c['name']}: no escalation")
            require(sc.get("capabilities", {}).get("drop") == ["ALL"], f"{c['name']}: caps")
            require("limits" in c.get("resources", {}), f"{c['name']}: resource limits")
    checks.append("every pod non-root, read-only root fs, no privilege escalation, caps dropped")

    # Data volume.
    claims = [t["metadata"]["name"] for t in sts["spec"].get("volumeClaimTemplates", [])]
    mounts = {m["name"]: m["mountPath"] for m in learner.get("volumeMounts", [])}
    require("data" in claims and "data" in mounts, "data volumeClaimTemplate is mounted")
    require(mounts["data"] == env.get("SQDM_DATA_DIR"), "SQDM_DATA_DIR is the data mount")
    checks.append(f"session store: volumeClaimTemplate 'data' mounted at {mounts['data']}")

    # ConfigMap of settings, and the drain vs grace periods.
    cm_names = [r["configMapRef"]["name"] for r in learner.get("envFrom", [])]
    require(len(cm_names) == 1, "learner reads one settings ConfigMap")
    cm = one(docs, "ConfigMap", lambda d: d["metadata"]["name"] == cm_names[0])
    for key in cm["data"]:
        require(re.fullmatch(r"SQDM_[A-Z_]+", key) is not None, f"ConfigMap key {key}")
    drain = float(cm["data"]["SQDM_DRAIN_SECONDS"])
    grace = sts["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    pause = float(cm["data"].get("SQDM_UNREADY_GRACE_SECONDS", "0.5"))
    pre = learner.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
    pause += float(pre[1]) if pre[:1] == ["/bin/sleep"] else 0.0
    require(pause + drain + 5 <= grace,
            f"unready {pause:g}s + drain {drain:g}s + 5s margin must fit the grace period {grace}s")
    checks.append(f"unready {pause:g}s + drain {drain:g}s fit the learner's grace period {grace}s")

    # Services.
    headless = one(docs, "Service", lambda d: d["spec"].get("clusterIP") == "None")
    require(sts["spec"]["serviceName"] == headless["metadata"]["name"], "serviceName is headless")
    pods = {
        "learner": (pod_labels, learner),
    }
    envoy_dep = one(docs, "Deployment")
    envoy_c = envoy_dep["spec"]["template"]["spec"]["containers"][0]
    pods["router"] = (envoy_dep["spec"]["template"]["metadata"]["labels"], envoy_c)
    for svc in by_kind(docs, "Service"):
        sel = svc["spec"]["selector"]
        hits = [k for k, (labels, _) in pods.items() if matches(sel, labels)]
        require(len(hits) == 1, f"Service {svc['metadata']['name']} selects {hits}")
        _, container = pods[hits[0]]
        for p in svc["spec"]["ports"]:
            port_of(container, p["targetPort"])
    for pdb in by_kind(docs, "PodDisruptionBudget"):
        require(matches(pdb["spec"]["selector"]["matchLabels"], pod_labels), "PDB selector")
    checks.append("every Service and the PDB select exactly one workload; target ports exist")

    # The Envoy router: config mount and the per-replica routes.
    vols = {v["name"]: v for v in envoy_dep["spec"]["template"]["spec"]["volumes"]}
    mount = {m["name"]: m["mountPath"] for m in envoy_c["volumeMounts"]}
    cfg_vol = [n for n, v in vols.items() if "configMap" in v]
    require(len(cfg_vol) == 1, "Envoy mounts one ConfigMap")
    envoy_cm = one(docs, "ConfigMap", lambda d: d["metadata"]["name"] == vols[cfg_vol[0]]["configMap"]["name"])
    args = envoy_c.get("args", [])
    cfg_path = args[args.index("--config-path") + 1]
    require(cfg_path.startswith(mount[cfg_vol[0]] + "/"), "--config-path is in the config mount")
    require(Path(cfg_path).name in envoy_cm["data"], "config file is in the ConfigMap")
    envoy = yaml.safe_load(envoy_cm["data"][Path(cfg_path).name])
    require(envoy == yaml.safe_load(envoy_path.read_text()), "rendered Envoy config = envoy.yaml")
    checks.append(f"Envoy reads {cfg_path} from ConfigMap {envoy_cm['metadata']['name']}")

    listeners = {l["name"]: l for l in envoy["static_resources"]["listeners"]}
    clusters = {c["name"]: c for c in envoy["static_resources"]["clusters"]}
    envoy_ports = {p["containerPort"] for p in envoy_c["ports"]}
    for l in listeners.values():
        require(l["address"]["socket_address"]["port_value"] in envoy_ports, f"listener {l['name']} port")
    hcm = listeners["grpc"]["filter_chains"][0]["filters"][0]["typed_config"]
    routes = [r for vh in hcm["route_config"]["virtual_hosts"] for r in vh["routes"]]
    for r in routes:
        require(r["route"]["cluster"] in clusters, f"route to unknown cluster {r['route']['cluster']}")
    replicas = sts["spec"]["replicas"]
    sts_name, hl_name = sts["metadata"]["name"], headless["metadata"]["name"]
    pod_dns = [f"{sts_name}-{i}.{hl_name}" for i in range(replicas)]
    env = {e["name"]: e for e in learner.get("env", [])}
    # Replica N stamps its sessions `rN-`: SQDM_REPLICA_ID = r + the pod index label.
    idx = [n for n, e in env.items()
           if e.get("valueFrom", {}).get("fieldRef", {}).get("fieldPath")
           == "metadata.labels['apps.kubernetes.io/pod-index']"]
    require(len(idx) == 1, "learner gets its pod index from the downward API")
    require(env.get("SQDM_REPLICA_ID", {}).get("value") == f"r$({idx[0]})",
            "SQDM_REPLICA_ID = r<pod index>")

    def eps_of(cl):
        return [e["endpoint"] for g in cl["load_assignment"]["endpoints"] for e in g["lb_endpoints"]]

    def check_upstream(cl, want):
        require(cl.get("cluster_type", {}).get("name") == "envoy.clusters.dns",
                f"cluster {cl['name']} resolves per-pod DNS names (DnsCluster)")
        require("type" not in cl and "dns_refresh_rate" not in cl,
                f"cluster {cl['name']}: no deprecated type/dns_refresh_rate fields")
        got = [e["address"]["socket_address"]["address"] for e in eps_of(cl)]
        require(got == want, f"cluster {cl['name']} endpoints {got} != {want}")
        require(all(e["address"]["socket_address"]["port_value"] == grpc_port for e in eps_of(cl)),
                f"cluster {cl['name']}: endpoint gRPC port")
        require("http2_protocol_options" in cl["typed_extension_protocol_options"][
            "envoy.extensions.upstreams.http.v3.HttpProtocolOptions"]["explicit_http_config"],
                f"cluster {cl['name']}: upstream speaks HTTP/2 (gRPC)")

    # CreateSession: to any healthy replica, never by the header.
    create = [r for r in routes if r["match"].get("path") == "/sqdm.learner.v1.Learner/CreateSession"]
    require(len(create) == 1 and routes.index(create[0]) == 0, "CreateSession is the first route")
    any_cl = clusters[create[0]["route"]["cluster"]]
    check_upstream(any_cl, pod_dns)
    require("hash_policy" not in create[0]["route"], "CreateSession is not hashed")
    hc = any_cl["health_checks"][0]
    require(hc["http_health_check"]["path"] == "/readyz", "Envoy health-checks /readyz")
    require(all(e.get("health_check_config", {}).get("port_value") == http_port for e in eps_of(any_cl)),
            "health checks go to the learner's HTTP port")
    require(hc.get("no_traffic_interval") == hc["interval"],
            "health checks at their interval before traffic too (no_traffic_interval)")
    checks.append(f"CreateSession to any of {replicas} /readyz-checked replicas {pod_dns}")

    # One route per replica on the session id's prefix, to a cluster of that replica alone.
    per = [r for r in routes if r["match"].get("prefix") == "/sqdm.learner.v1.Learner/"
           and r["match"].get("headers")]
    require(len(per) == replicas, f"{len(per)} per-replica routes for {replicas} replicas")
    for n, r in enumerate(per):
        (h,) = r["match"]["headers"]
        require(h["name"] == ROUTE_HEADER and h["string_match"] == {"prefix": f"r{n}-"},
                f"route {n} matches {ROUTE_HEADER} prefix r{n}-")
        require(r["route"].get("timeout") == "0s", f"route r{n} has no timeout (Scan streams are long)")
        require("hash_policy" not in r["route"], f"route r{n} is not hashed")
        cl = clusters[r["route"]["cluster"]]
        check_upstream(cl, [pod_dns[n]])
        require(not cl.get("health_checks"), f"cluster {cl['name']}: the call decides, no health check")
    checks.append(f"{replicas} routes '{ROUTE_HEADER}: rN-' -> the one pod sqdm-learner-N, no timeout")

    # A dead replica's calls get a message that says so.
    mappers = hcm.get("local_reply_config", {}).get("mappers", [])
    require(any("unavailable" in m.get("body_format_override", {}).get("text_format_source", {})
                .get("inline_string", "") for m in mappers), "local reply names an unavailable replica")

    envoy_grace = envoy_dep["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    require(envoy_grace > pause + drain, "Envoy's grace period outlasts the learner's drain")

    # Prometheus annotations point at real ports.
    for d in (sts, envoy_dep):
        ann = d["spec"]["template"]["metadata"]["annotations"]
        c = pod_spec(d)["containers"][0]
        require(int(ann["prometheus.io/port"]) in {p["containerPort"] for p in c["ports"]},
                f"{d['metadata']['name']}: prometheus.io/port is a container port")
    checks.append("prometheus.io/port annotations name container ports")

    # systemd: stop timeout vs drain.
    unit_text = unit.read_text()
    m = re.search(r"^TimeoutStopSec=(\d+)$", unit_text, re.M)
    require(m is not None, "unit sets TimeoutStopSec")
    stop = int(m.group(1))
    m = re.search(r"^#?SQDM_DRAIN_SECONDS=(\d+)", env_example.read_text(), re.M)
    require(m is not None, "env example documents SQDM_DRAIN_SECONDS")
    m2 = re.search(r"^#?SQDM_UNREADY_GRACE_SECONDS=([\d.]+)", env_example.read_text(), re.M)
    unready = float(m2.group(1)) if m2 else 0.5
    require(unready + int(m.group(1)) + 5 <= stop, "unit TimeoutStopSec outlasts the drain")
    require(re.search(r"^ExecStart=/usr/local/bin/sqdm-learner serve\b", unit_text, re.M) is not None,
            "unit runs /usr/local/bin/sqdm-learner serve")
    # Whether each SQDM_* name is a real flag is checked against the built binary's --help by
    # python/tests/test_server.py (test_deploy_settings_name_real_flags).
    checks.append(f"systemd TimeoutStopSec={stop}s outlasts the drain")

    for c in checks:
        print(f"  ok: {c}")


# --- healthcheck: the Dockerfile's HEALTHCHECK command, run against a loopback HTTP server ------


def healthcheck(dockerfile: Path) -> None:
    """Runs the image's HEALTHCHECK command (its port swapped for a free loopback one) against a
    stand-in HTTP server: it must pass on 200 from /healthz and fail on 503 and on no server."""
    import http.server
    import json
    import subprocess
    import threading

    text = dockerfile.read_text().replace("\\\n", "")
    m = re.search(r"^HEALTHCHECK .*?CMD (\[.*\])\s*$", text, re.M)
    require(m is not None, "no exec-form HEALTHCHECK CMD in the Dockerfile")
    cmd = json.loads(m.group(1))
    require(any("/dev/tcp/127.0.0.1/8080" in a for a in cmd), "HEALTHCHECK probes 127.0.0.1:8080")

    class Handler(http.server.BaseHTTPRequestHandler):
        code = 200

        def do_GET(self):
            try:
                self.send_response(Handler.code if self.path == "/healthz" else 404)
                self.end_headers()
                self.wfile.write(b"ok\n")
            except OSError:
                pass  # the probe hangs up after the status line

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    port = srv.server_address[1]
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    probe = [a.replace("/dev/tcp/127.0.0.1/8080", f"/dev/tcp/127.0.0.1/{port}") for a in cmd]

    def run() -> int:
        return subprocess.run(probe, timeout=10, stderr=subprocess.DEVNULL).returncode

    try:
        require(run() == 0, "HEALTHCHECK fails although /healthz answers 200")
        Handler.code = 503
        require(run() != 0, "HEALTHCHECK passes although /healthz answers 503")
    finally:
        srv.shutdown()
        srv.server_close()
    require(run() != 0, "HEALTHCHECK passes with nothing listening")
    print(f"HEALTHCHECK {cmd[0]} ...: passes on 200, fails on 503 and on a closed port")


def main(argv: list[str]) -> int:
    try:
        if argv[1:2] == ["render"]:
            render(Path(argv[2]), Path(argv[3]))
        elif argv[1:2] == ["envoy"]:
            check_envoy_schema(Path(argv[2]))
        elif argv[1:2] == ["healthcheck"]:
            healthcheck(Path(argv[2]))
        elif argv[1:2] == ["crosscheck"]:
            crosscheck(*map(Path, argv[2:6]))
        else:
            print(__doc__, file=sys.stderr)
            return 2
    except CheckError as e:
        print(f"FAILED: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
