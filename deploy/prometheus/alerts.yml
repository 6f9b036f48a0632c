# Alert rules for sqdm-learner. Metric names are those of src/metrics.rs; the thresholds follow
# the paper's operating point (a refined prediction must arrive within the backward-scan time of
# a line; the provisional one within a few milliseconds). Checked by `promtool check rules` and
# unit-tested by `promtool test rules alerts.test.yml` (scripts/validate-deploy.sh).
groups:
  - name: sqdm-learner.recording
    rules:
      # Fraction of fits whose result came too late to be used: the next line had already
      # arrived (outcome="stale"), so that line's refined prediction was never sent. This is a
      # missed deadline as the microscope sees it.
      - record: sqdm:fit_stale_ratio:rate10m
        expr: |
          sum by (job, instance) (rate(sqdm_fits_total{outcome="stale"}[10m]))
            /
          sum by (job, instance) (rate(sqdm_fits_total[10m]))
      - record: sqdm:fit_duration_seconds:p95_10m
        expr: |
          histogram_quantile(0.95,
            sum by (job, instance, le) (rate(sqdm_fit_duration_seconds_bucket[10m])))
      - record: sqdm:provisional_latency_seconds:p50_10m
        expr: |
          histogram_quantile(0.5,
            sum by (job, instance, le) (rate(sqdm_provisional_latency_seconds_bucket[10m])))

      # Refined predictions by timeliness (sqdm_refined_predictions_total{outcome}): late ones
      # were ready after their line's deadline and withheld; skipped ones could not buy one CG
      # evaluation before it (the server is past its capacity, or budgets are too short).
      - record: sqdm:refined_late_ratio:rate10m
        expr: |
          sum by (job, instance) (rate(sqdm_refined_predictions_total{outcome="late"}[10m]))
            /
          clamp_min(sum by (job, instance) (rate(sqdm_refined_predictions_total[10m])), 1e-9)
      - record: sqdm:refined_skipped_ratio:rate10m
        expr: |
          sum by (job, instance) (rate(sqdm_refined_predictions_total{outcome="skipped"}[10m]))
            /
          clamp_min(sum by (job, instance) (rate(sqdm_refined_predictions_total[10m])), 1e-9)

  - name: sqdm-learner.alerts
    rules:
      - alert: SqdmRefinedPredictionsLate
        # The fit scheduler reserves measured conditioning and prediction time and the session's
        # transport margin before each deadline; late ones mean its estimates are off (a
        # machine much busier than when they were measured).
        expr: sqdm:refined_late_ratio:rate10m > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of refined predictions on {{ $labels.instance }} are late"
          description: >-
            More than 1 % of refined predictions were ready after their line's deadline and were
            withheld (the provisional prediction stood). Give the server CPU it does not share,
            or raise the sessions' transport_margin_seconds.

      - alert: SqdmRefinedPredictionsSkipped
        expr: sqdm:refined_skipped_ratio:rate10m > 0.2
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of fits on {{ $labels.instance }} are skipped"
          description: >-
            More than 20 % of fits could not buy one evaluation before their line's deadline:
            the server holds more microscopes than its capacity (docs/design/deadlines.md).
            Move sessions to another replica or add cores (--fit-threads).

      - alert: SqdmLearnerDown
        expr: up{job="sqdm-learner"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "sqdm-learner {{ $labels.instance }} is down"
          description: >-
            Prometheus cannot scrape {{ $labels.instance }} for 2 minutes. Microscopes using it
            scan without GP feedforward (plain ESC), i.e. at the slow speed.

      - alert: SqdmFitNearLineBudget
        # 7.6 s = 80 % of the default line budget (9.5 s, the R1 backward scan; set by
        # --default-budget-seconds). Raise it for slower scans (R2: 27 s).
        expr: sqdm:fit_duration_seconds:p95_10m > 7.6
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Fits on {{ $labels.instance }} take {{ $value | humanizeDuration }} (p95)"
          description: >-
            The 95th percentile of the hyperparameter fit time is above 80 % of the line budget.
            Fits will soon miss their line: lower inducing_ratio or active_lines, or give the
            server more cores (--fit-threads).

      - alert: SqdmFitDeadlinesMissed
        expr: sqdm:fit_stale_ratio:rate10m > 0.2
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of fits on {{ $labels.instance }} come too late"
          description: >-
            More than 20 % of hyperparameter fits finished after the next scan line had arrived,
            so their refined predictions were dropped and the controller used provisional ones.

      - alert: SqdmFitsFailing
        expr: |
          sum by (job, instance) (rate(sqdm_fits_total{outcome="failed"}[10m]))
            /
          sum by (job, instance) (rate(sqdm_fits_total[10m]))
            > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of fits on {{ $labels.instance }} fail"
          description: >-
            Failed fits keep the previous model (GetSession's last_fit.failure says why); the
            predictions go stale as the scan moves on.

      - alert: SqdmHighErrorRate
        # Errors returned to clients per line received.
        expr: |
          sum by (job, instance) (rate(sqdm_errors_total[5m]))
            /
          clamp_min(sum by (job, instance) (rate(sqdm_lines_received_total[5m])), 1e-9)
            > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "sqdm-learner {{ $labels.instance }} returns errors for {{ $value | humanizePercentage }} of lines"
          description: >-
            sqdm_errors_total by kind shows which (invalid_argument: a client sends bad lines;
            resource_exhausted: too many sessions; internal: a bug).

      - alert: SqdmSessionsStalled
        # Sessions are open but no line has arrived for 15 minutes: a microscope stopped
        # mid-scan, or its client lost the stream and did not reconnect.
        expr: |
          max by (job, instance) (sqdm_sessions) > 0
            and
          sum by (job, instance) (increase(sqdm_lines_received_total[15m])) == 0
        for: 5m
        labels:
          severity: info
        annotations:
          summary: "{{ $value }} sessions on {{ $labels.instance }} receive no lines"
          description: >-
            No scan line arrived in 15 minutes although sessions are open. Idle sessions are
            dropped after --session-ttl.

      - alert: SqdmNoPredictions
        # Lines arrive but no provisional prediction goes out: the model is not being built.
        expr: |
          sum by (job, instance) (rate(sqdm_lines_received_total[5m])) > 0
            unless
          sum by (job, instance) (rate(sqdm_predictions_sent_total{kind="provisional"}[5m])) > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "sqdm-learner {{ $labels.instance }} receives lines but sends no predictions"
          description: >-
            Lines are accepted but no provisional prediction has been sent for 5 minutes; every
            scan on this server runs without feedforward.

      - alert: SqdmProvisionalLatencyHigh
        # The provisional prediction is the feedforward of the next line; its target is 5 ms.
        expr: sqdm:provisional_latency_seconds:p50_10m > 0.005
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Provisional predictions on {{ $labels.instance }} take {{ $value | humanizeDuration }} (p50)"
          description: >-
            The median time from a line's arrival to its provisional prediction is above 5 ms.
