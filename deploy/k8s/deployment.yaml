apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-attc
  labels:
    app.kubernetes.io/name: vla-attc
    app.kubernetes.io/component: server
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml, minReplicas 2) owns it, and a
  # fixed value here would reset it on every apply.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-attc
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vla-attc
        app.kubernetes.io/component: server
    spec:
      # Longer than VLA_ATTC_SHUTDOWN_GRACE (10 s): on SIGTERM health goes NOT_SERVING,
      # new work gets UNAVAILABLE and in-flight RPCs and Control streams drain within the
      # grace, then the process exits 0 before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: vla-attc
          image: vla-attc:latest
          imagePullPolicy: IfNotPresent
          # The image's entrypoint is `vla-attc serve`; settings come from the ConfigMap.
          envFrom:
            - configMapRef:
                name: vla-attc
          env:
            - name: TMPDIR
              value: /tmp
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # gRPC health (grpc.health.v1): NOT_SERVING until the model is loaded and
          # warmed up, NOT_SERVING again once shutdown begins. Health needs no bearer
          # token; kubelet gRPC probes do not speak TLS, so with VLA_ATTC_TLS_* use
          # tcpSocket probes instead.
          startupProbe:
            # Model load + warm-up: up to 5 minutes (60 x 5 s) before liveness applies.
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            # CPU inference: the model thread and preprocessing use several cores. For
            # CUDA images add `nvidia.com/gpu: 1` to limits (one model worker per device).
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # Checkpoints (LeRobot layout), critic and calibration; never baked into the image.
        - name: models
          persistentVolumeClaim:
            claimName: vla-attc-models
            readOnly: true
        # The server writes scratch files (e.g. the demo model) under TMPDIR.
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
