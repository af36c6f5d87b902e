# Scales on CPU (the model worker is CPU-bound on CPU images). Better signals are the
# server's own metrics through a custom-metrics adapter (e.g. prometheus-adapter):
# vla_attc_queue_depth per pod (type: Pods, averageValue), or the queue stage p99 of
# vla_attc_stage_duration_seconds; Control sessions are long-lived, so scaling in moves
# robots only when their stream ends (see the PodDisruptionBudget).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vla-attc
  labels:
    app.kubernetes.io/name: vla-attc
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: vla-attc
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # Slow scale-in: each removed pod drains its Control streams.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
