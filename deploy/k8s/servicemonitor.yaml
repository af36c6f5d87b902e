# Prometheus Operator scrape config (CRD monitoring.coreos.com/v1): needs the operator's
# CRDs installed; drop it from kustomization.yaml otherwise. The `job` label becomes the
# Service name, vla-attc, as alerts.yml expects.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: vla-attc
  labels:
    app.kubernetes.io/name: vla-attc
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-attc
    matchExpressions:
      - key: app.kubernetes.io/component
        operator: NotIn
        values: ["headless"]
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
