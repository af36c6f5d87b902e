apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: vla-attc
  labels:
    app.kubernetes.io/name: vla-attc
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-attc
