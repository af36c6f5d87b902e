#!/usr/bin/env python3
"""Structural checks of deploy/ that schemas do not cover (needs PyYAML).

- deploy/docker-compose.yml parses, has the vla-attc, prometheus and grafana services, and
  every file it builds from or mounts exists (deploy/models may be empty);
- deploy/k8s/kustomization.yaml lists exactly the manifests in deploy/k8s;
- deploy/k8s/servicemonitor.yaml (a CRD: no schema in kubernetes-validate) has the
  fields monitoring.coreos.com/v1 ServiceMonitor requires and scrapes a port the Service has;
- every VLA_ATTC_* setting (ConfigMap, compose, Dockerfile) is a real `serve` flag;
- the Deployment has gRPC startup/readiness/liveness probes on the gRPC port and a
  terminationGracePeriodSeconds longer than VLA_ATTC_SHUTDOWN_GRACE.

The flag list is hard-coded from src/cli.rs (ServeArgs and the global --log-format).
"""
import os
import re
import sys

import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.chdir(ROOT)
HERE = "deploy"
K8S = os.path.join(HERE, "k8s")

SERVE_FLAGS = [
    "model", "tokenizer", "listen", "metrics-listen", "queue-capacity", "context-ttl-ms",
    "context-budget-bytes", "max-message-bytes", "calibration", "critic",
    "default-percentile", "default-threshold", "tls-cert", "tls-key", "tls-client-ca",
    "auth-token-file", "shutdown-grace", "config", "log-format",
]
ENV_VARS = {"VLA_ATTC_" + f.upper().replace("-", "_") for f in SERVE_FLAGS}
SHUTDOWN_GRACE_DEFAULT = 10.0

errors = []


def err(msg):
    errors.append(msg)


def load_all(path):
    with open(path, encoding="utf-8") as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


def check_env(where, names):
    for n in names:
        if n.startswith("VLA_ATTC_") and n not in ENV_VARS:
            err(f"{where}: {n} is not a `vla-attc serve` flag's variable")


def check_compose():
    path = os.path.join(HERE, "docker-compose.yml")
    (doc,) = load_all(path)
    services = doc.get("services") or {}
    for s in ("vla-attc", "prometheus", "grafana"):
        if s not in services:
            err(f"{path}: no service {s}")
    for name, svc in services.items():
        if "image" not in svc and "build" not in svc:
            err(f"{path}: service {name} has neither image nor build")
        build = svc.get("build")
        if isinstance(build, dict):
            ctx = os.path.normpath(os.path.join(HERE, build.get("context", ".")))
            dockerfile = os.path.join(ctx, build.get("dockerfile", "Dockerfile"))
            if not os.path.isdir(ctx):
                err(f"{path}: {name}: build context {ctx} missing")
            if not os.path.isfile(dockerfile):
                err(f"{path}: {name}: Dockerfile {dockerfile} missing")
        for v in svc.get("volumes", []):
            src = v.split(":")[0] if isinstance(v, str) else v.get("source", "")
            if src.startswith((".", "/")):
                full = os.path.normpath(os.path.join(HERE, src))
                if not os.path.exists(full):
                    err(f"{path}: {name}: mounted path {src} missing")
        env = svc.get("environment") or {}
        names = env.keys() if isinstance(env, dict) else [e.split("=")[0] for e in env]
        check_env(f"{path}: {name}", names)
        grace = env.get("VLA_ATTC_SHUTDOWN_GRACE") if isinstance(env, dict) else None
        if name == "vla-attc":
            stop = str(svc.get("stop_grace_period", "10s"))
            m = re.fullmatch(r"(\d+)s", stop)
            if not m or float(m.group(1)) <= float(grace or SHUTDOWN_GRACE_DEFAULT):
                err(f"{path}: vla-attc stop_grace_period {stop} not longer than the shutdown grace")
    prom = os.path.join(HERE, "prometheus", "prometheus.yml")
    (pcfg,) = load_all(prom)
    targets = [t for sc in pcfg.get("scrape_configs", []) for st in sc.get("static_configs", [])
               for t in st.get("targets", [])]
    if "vla-attc:9090" not in targets:
        err(f"{prom}: does not scrape vla-attc:9090")
    print(f"{path}: services {', '.join(services)}; built and mounted files exist")


def check_k8s():
    kust_path = os.path.join(K8S, "kustomization.yaml")
    (kust,) = load_all(kust_path)
    listed = kust.get("resources", [])
    present = sorted(f for f in os.listdir(K8S)
                     if f.endswith((".yaml", ".yml")) and f != "kustomization.yaml")
    for f in listed:
        if not os.path.isfile(os.path.join(K8S, f)):
            err(f"{kust_path}: lists {f}, which does not exist")
    for f in present:
        if f not in listed:
            err(f"{kust_path}: does not list {f}")
    docs = {}
    for f in present:
        for d in load_all(os.path.join(K8S, f)):
            docs[(d.get("kind"), d.get("metadata", {}).get("name"))] = (f, d)

    # ServiceMonitor: the CRD's required structure.
    sm = [v for k, v in docs.items() if k[0] == "ServiceMonitor"]
    svc_ports = {p.get("name") for k, (f, d) in docs.items() if k[0] == "Service"
                 for p in d["spec"].get("ports", [])}
    for f, d in sm:
        where = f"{f}: ServiceMonitor"
        if d.get("apiVersion") != "monitoring.coreos.com/v1":
            err(f"{where}: apiVersion must be monitoring.coreos.com/v1")
        if not d.get("metadata", {}).get("name"):
            err(f"{where}: no metadata.name")
        spec = d.get("spec") or {}
        sel = spec.get("selector")
        if not isinstance(sel, dict) or not (sel.get("matchLabels") or sel.get("matchExpressions")):
            err(f"{where}: spec.selector needs matchLabels or matchExpressions")
        eps = spec.get("endpoints")
        if not isinstance(eps, list) or not eps:
            err(f"{where}: spec.endpoints must be a non-empty list")
        for ep in eps or []:
            allowed = {"port", "targetPort", "path", "scheme", "interval", "scrapeTimeout",
                       "honorLabels", "relabelings", "metricRelabelings", "tlsConfig",
                       "bearerTokenSecret", "authorization", "params", "followRedirects"}
            unknown = set(ep) - allowed
            if unknown:
                err(f"{where}: endpoint has unknown fields {sorted(unknown)}")
            if "port" not in ep and "targetPort" not in ep:
                err(f"{where}: endpoint needs port or targetPort")
            if ep.get("port") and ep["port"] not in svc_ports:
                err(f"{where}: endpoint port {ep['port']} is no Service port name")
            for k in ("interval", "scrapeTimeout"):
                if k in ep and not re.fullmatch(r"(\d+(ms|s|m|h))+", str(ep[k])):
                    err(f"{where}: {k} {ep[k]!r} is not a duration")
        print(f"{f}: ServiceMonitor checked structurally (CRD: no schema in kubernetes-validate)")

    # ConfigMap settings.
    grace = SHUTDOWN_GRACE_DEFAULT
    for k, (f, d) in docs.items():
        if k[0] == "ConfigMap":
            data = d.get("data") or {}
            check_env(f"{f}: ConfigMap {k[1]}", data)
            if "VLA_ATTC_SHUTDOWN_GRACE" in data:
                grace = float(data["VLA_ATTC_SHUTDOWN_GRACE"])

    # Deployment probes and grace.
    deps = [v for k, v in docs.items() if k[0] == "Deployment"]
    if not deps:
        err("deploy/k8s: no Deployment")
    for f, d in deps:
        pod = d["spec"]["template"]["spec"]
        tgp = pod.get("terminationGracePeriodSeconds", 30)
        if not tgp > grace:
            err(f"{f}: terminationGracePeriodSeconds {tgp} not longer than VLA_ATTC_SHUTDOWN_GRACE {grace}")
        for c in pod["containers"]:
            for e in c.get("env", []):
                check_env(f"{f}: container {c['name']}", [e["name"]])
            for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
                p = c.get(probe)
                if not p or p.get("grpc", {}).get("port") != 50051:
                    err(f"{f}: container {c['name']}: {probe} is not a gRPC probe on 50051")
            sc = c.get("securityContext", {})
            if not sc.get("readOnlyRootFilesystem"):
                err(f"{f}: container {c['name']}: root filesystem not read-only")
            if not any(m.get("mountPath") == "/tmp" for m in c.get("volumeMounts", [])):
                err(f"{f}: container {c['name']}: no writable /tmp")
        if not pod.get("securityContext", {}).get("runAsNonRoot"):
            err(f"{f}: pod not runAsNonRoot")
        print(f"{f}: gRPC probes, grace {tgp}s > shutdown grace {grace}s, non-root, read-only root")


def check_dockerfile():
    path = os.path.join(HERE, "Dockerfile")
    text = open(path, encoding="utf-8").read()
    check_env(path, re.findall(r"\bVLA_ATTC_[A-Z_]+", text))
    for needle in ("cargo build --release --locked", "EXPOSE 50051 9090", "USER ",
                   'ENTRYPOINT ["vla-attc", "serve"]'):
        if needle not in text:
            err(f"{path}: missing `{needle}`")
    ignore = os.path.join(ROOT, ".dockerignore")
    if not os.path.isfile(ignore):
        err(f"{ignore} missing")
    print(f"{path}: builder, non-root runtime, ports and entrypoint present")


def main():
    check_compose()
    check_k8s()
    check_dockerfile()
    for e in errors:
        print(f"ERROR {e}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
