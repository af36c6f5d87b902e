# vla-attc with Prometheus and Grafana on one host:
#   docker compose -f deploy/docker-compose.yml up --build
# gRPC on localhost:50051, metrics on localhost:9090/metrics, Prometheus on
# localhost:9091, Grafana on localhost:3000 (dashboard "vla-attc").
# Without VLA_ATTC_MODEL the server serves its embedded demo model (random weights);
# to serve a checkpoint, put it under deploy/models/ (or change the volume) and set
# VLA_ATTC_MODEL / VLA_ATTC_CRITIC / VLA_ATTC_CALIBRATION below.
name: vla-attc

services:
  vla-attc:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        FEATURES: ""
    image: vla-attc:latest
    environment:
      VLA_ATTC_LISTEN: "0.0.0.0:50051"
      VLA_ATTC_METRICS_LISTEN: "0.0.0.0:9090"
      VLA_ATTC_QUEUE_CAPACITY: "64"
      VLA_ATTC_CONTEXT_TTL_MS: "30000"
      VLA_ATTC_CONTEXT_BUDGET_BYTES: "4294967296"
      VLA_ATTC_DEFAULT_PERCENTILE: "80"
      VLA_ATTC_SHUTDOWN_GRACE: "10"
      VLA_ATTC_LOG_FORMAT: "json"
      # VLA_ATTC_MODEL: /models/pi0
      # VLA_ATTC_CRITIC: /models/pi0-critic
      # VLA_ATTC_CALIBRATION: /models/pi0-calibration.json
    volumes:
      - ./models:/models:ro
    tmpfs:
      - /tmp
    read_only: true
    # Longer than VLA_ATTC_SHUTDOWN_GRACE, so the drain finishes before SIGKILL.
    stop_grace_period: 20s
    ports:
      - "50051:50051"
      - "9090:9090"
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
    ports:
      - "9091:9090"
    depends_on:
      - vla-attc
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/vla-attc.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped
