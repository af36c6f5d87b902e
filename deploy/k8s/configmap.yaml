# serve settings as VLA_ATTC_* environment variables (every `vla-attc serve` flag reads
# VLA_ATTC_<FLAG>; see `vla-attc serve --help`). Only flags that exist are listed.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vla-attc
  labels:
    app.kubernetes.io/name: vla-attc
data:
  # Checkpoints on the model volume (deployment.yaml mounts it read-only at /models).
  # Leave VLA_ATTC_MODEL unset to serve the embedded demo model (random weights).
  VLA_ATTC_MODEL: /models/pi0
  # VLA_ATTC_TOKENIZER: /models/pi0/tokenizer.json
  VLA_ATTC_CRITIC: /models/pi0-critic
  VLA_ATTC_CALIBRATION: /models/pi0-calibration.json
  VLA_ATTC_LISTEN: "0.0.0.0:50051"
  VLA_ATTC_METRICS_LISTEN: "0.0.0.0:9090"
  VLA_ATTC_QUEUE_CAPACITY: "64"
  VLA_ATTC_CONTEXT_TTL_MS: "30000"
  VLA_ATTC_CONTEXT_BUDGET_BYTES: "4294967296"
  VLA_ATTC_MAX_MESSAGE_BYTES: "16777216"
  # AUTO's default percentile; alerts.yml's deliberation-rate rule expects 1 - P/100.
  VLA_ATTC_DEFAULT_PERCENTILE: "80"
  # VLA_ATTC_DEFAULT_THRESHOLD: "5.0"
  # Keep below the Deployment's terminationGracePeriodSeconds.
  VLA_ATTC_SHUTDOWN_GRACE: "10"
  VLA_ATTC_LOG_FORMAT: json
  # TLS / auth: mount a Secret and point at its files, e.g.
  # VLA_ATTC_TLS_CERT: /etc/vla-attc/tls/tls.crt
  # VLA_ATTC_TLS_KEY: /etc/vla-attc/tls/tls.key
  # VLA_ATTC_TLS_CLIENT_CA: /etc/vla-attc/tls/ca.crt
  # VLA_ATTC_AUTH_TOKEN_FILE: /etc/vla-attc/auth/tokens
  # A TOML file with the same keys instead: VLA_ATTC_CONFIG: /etc/vla-attc/serve.toml
