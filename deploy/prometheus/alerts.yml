# Alert rules for vla-attc (metric names: docs/METRICS.md). Loaded by
# deploy/prometheus/prometheus.yml (compose); for the Prometheus Operator wrap the group in
# a PrometheusRule. Thresholds are starting points: tune them to the robot's control rate.
groups:
  - name: vla-attc
    rules:
      - alert: VlaAttcDown
        expr: up{job="vla-attc"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "vla-attc {{ $labels.instance }} is down"
          description: "Prometheus cannot scrape {{ $labels.instance }}/metrics for 1 minute."

      - alert: VlaAttcNoTraffic
        # Act steps cover both Act and Control (a Control stream's requests_total sample
        # only appears when the stream ends).
        expr: up{job="vla-attc"} == 1 and on (instance) sum by (instance) (rate(vla_attc_acts_total[10m])) == 0
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "vla-attc {{ $labels.instance }} served no Act steps for 15 minutes"
          description: "The server is up but no robot is being controlled (expected when idle)."

      - alert: VlaAttcHighActLatencyP99
        # Control's duration is the stream lifetime, so only unary RPCs are watched here;
        # Control streams are watched through the control interval below.
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(vla_attc_request_duration_seconds_bucket{rpc="Act"}[5m]))) > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "vla-attc {{ $labels.instance }} Act p99 latency {{ $value | humanizeDuration }}"
          description: "p99 of Act latency above 500 ms for 10 minutes."

      - alert: VlaAttcQueueWaitHigh
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(vla_attc_stage_duration_seconds_bucket{stage="queue"}[5m]))) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "vla-attc {{ $labels.instance }} p99 queue wait {{ $value | humanizeDuration }}"
          description: "Model jobs wait over 100 ms for the model thread: the replica is saturated (scale out)."

      - alert: VlaAttcControlIntervalHigh
        # Median time between responses on a Control stream; 0.2 s = below 5 Hz.
        expr: histogram_quantile(0.5, sum by (instance, le) (rate(vla_attc_control_interval_seconds_bucket[5m]))) > 0.2
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "vla-attc {{ $labels.instance }} control frequency below 5 Hz"
          description: "Median Control response interval is {{ $value | humanizeDuration }}."

      - alert: VlaAttcQueueFull
        # RESOURCE_EXHAUSTED: the bounded queue (--queue-capacity) or the context memory
        # (--context-budget-bytes) is full; requests are refused at once.
        expr: sum by (instance) (rate(vla_attc_requests_total{code="RESOURCE_EXHAUSTED"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "vla-attc {{ $labels.instance }} refuses requests with RESOURCE_EXHAUSTED"
          description: "{{ $value | humanize }} refusals/s: the queue or context memory is full."

      - alert: VlaAttcDeliberationRateOff
        # With AUTO and a calibration, the rate is about 1 - percentile/100: 0.2 for the
        # default --default-percentile 80. Change 0.2 when the percentile changes.
        expr: |
          abs(
            sum by (instance) (rate(vla_attc_deliberations_total{mode="auto"}[30m]))
            /
            sum by (instance) (rate(vla_attc_acts_total{mode="auto"}[30m]))
            - 0.2
          ) > 0.1
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "vla-attc {{ $labels.instance }} deliberation rate far from the calibrated percentile"
          description: "AUTO deliberates on a share of steps {{ $value | humanize }} away from 0.2: the calibration may not match the deployment's observations."

      - alert: VlaAttcServerErrors
        # Codes that mean a server fault (bad input is INVALID_ARGUMENT, never INTERNAL).
        expr: sum by (instance, rpc, code) (rate(vla_attc_requests_total{code=~"INTERNAL|UNKNOWN|DATA_LOSS"}[5m])) > 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "vla-attc {{ $labels.instance }} answers {{ $labels.rpc }} with {{ $labels.code }}"
          description: "{{ $value | humanize }}/s server errors."

      - alert: VlaAttcErrorRatioHigh
        expr: |
          sum by (instance) (rate(vla_attc_requests_total{code!="OK"}[5m]))
          /
          sum by (instance) (rate(vla_attc_requests_total[5m]))
          > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "vla-attc {{ $labels.instance }}: {{ $value | humanizePercentage }} of RPCs fail"
          description: "More than 5% of RPCs end with a code other than OK (see the dashboard's errors-by-code panel)."

      - alert: VlaAttcContextEvictionsLru
        expr: sum by (instance) (rate(vla_attc_context_evictions_total{reason="lru"}[10m])) > 0
        for: 10m
        labels:
          severity: info
        annotations:
          summary: "vla-attc {{ $labels.instance }} evicts contexts for the byte budget"
          description: "Prefilled contexts are evicted before their TTL: raise --context-budget-bytes or Release contexts sooner."
