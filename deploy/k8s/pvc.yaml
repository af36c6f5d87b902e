# Model volume (read-only in the pods): copy checkpoints, critic and calibration onto it
# once, e.g. from a Job or `kubectl cp` through a helper pod. ReadOnlyMany lets every
# replica mount it; use a storage class that supports it (NFS, CSI file shares), or
# replace the volume with an image volume / init container that fetches the weights.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: vla-attc-models
  labels:
    app.kubernetes.io/name: vla-attc
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 20Gi
