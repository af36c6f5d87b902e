# Prometheus for docker-compose (deploy/docker-compose.yml): scrapes the server's metrics
# listener (VLA_ATTC_METRICS_LISTEN, :9090) and loads the alert rules next to this file.
# In Kubernetes the Prometheus Operator uses deploy/k8s/servicemonitor.yaml instead.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: vla-attc
    metrics_path: /metrics
    static_configs:
      - targets: ["vla-attc:9090"]
