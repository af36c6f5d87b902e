#!/usr/bin/env bash
# Offline checks of deploy/ (run by .ci/run; runs alone too: deploy/check.sh):
#  1. every manifest in deploy/k8s validates against the Kubernetes schemas
#     (kubernetes-validate --strict, from PyPI, in a throwaway venv); the ServiceMonitor
#     CRD has no schema there and is checked structurally by check_manifests.py; with
#     kubectl present, the kustomize output validates too;
#  2. promtool check rules / check config on deploy/prometheus;
#  3. check_dashboard.py: the dashboard JSON parses, every metric its PromQL names (and
#     every metric of the alert rules) is in docs/METRICS.md, and promtool parses the queries;
#  4. check_manifests.py: docker-compose.yml parses and its files exist, kustomization,
#     ServiceMonitor, probes / grace / flags; `docker compose config` too when available.
# Needs python3 (with venv) and network access to PyPI; installs promtool (Debian's
# prometheus package) when missing. CHECK_VENV=DIR reuses a venv between runs.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ -n "${CHECK_VENV:-}" ]; then
  venv="$CHECK_VENV"
else
  venv="$(mktemp -d)"
  trap 'rm -rf "$venv"' EXIT
fi
apt_install() {
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

if [ ! -x "$venv/bin/kubernetes-validate" ]; then
  # Debian's python3 makes venvs only with python3-venv installed.
  if ! command -v python3 >/dev/null 2>&1 || ! python3 -m venv "$venv" >/dev/null 2>&1; then
    apt_install python3 python3-venv
    rm -rf "$venv"
    python3 -m venv "$venv"
  fi
  "$venv/bin/pip" install -q --disable-pip-version-check kubernetes-validate pyyaml
fi
py="$venv/bin/python"

echo "-- kubernetes-validate $("$venv/bin/kubernetes-validate" --version) (strict) on deploy/k8s"
manifests=()
for f in deploy/k8s/*.yaml; do
  case "$f" in
    */kustomization.yaml) ;;  # kustomize's own config, not an API object
    */servicemonitor.yaml) echo "skip $f: ServiceMonitor is a CRD (monitoring.coreos.com/v1) without a schema here; checked structurally below" ;;
    *) manifests+=("$f") ;;
  esac
done
"$venv/bin/kubernetes-validate" --strict "${manifests[@]}"
if command -v kubectl >/dev/null 2>&1; then
  built="$(mktemp)"
  kubectl kustomize deploy/k8s > "$built"
  # --no-warn: the ServiceMonitor's missing schema (seen above) is not repeated.
  "$venv/bin/kubernetes-validate" --strict --quiet --no-warn "$built"
  echo "kubectl kustomize deploy/k8s: $(grep -c '^kind:' "$built") objects, valid"
  rm -f "$built"
else
  echo "kubectl not found: kustomize build not checked"
fi

echo "-- promtool"
if ! command -v promtool >/dev/null 2>&1; then
  apt_install prometheus  # Debian's prometheus package ships promtool
fi
promtool check rules deploy/prometheus/alerts.yml
promtool check config deploy/prometheus/prometheus.yml

echo "-- dashboard and alert metric names (docs/METRICS.md)"
"$py" deploy/check_dashboard.py --promtool "$(command -v promtool)"

echo "-- compose, kustomization, ServiceMonitor, probes, flags"
"$py" deploy/check_manifests.py
if command -v docker >/dev/null 2>&1 && docker compose version >/dev/null 2>&1; then
  docker compose -f deploy/docker-compose.yml config --quiet
  echo "docker compose config: valid"
else
  echo "docker compose not available: compose file checked with PyYAML only"
fi
echo "deploy files: all checks passed"
