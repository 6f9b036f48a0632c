# Unit tests of alerts.yml: `promtool test rules alerts.test.yml`. Each alert is shown to fire on
# a series that should trip it and to stay quiet on a healthy instance ("b") beside it.
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  - name: instance down
    interval: 1m
    input_series:
      - series: 'up{job="sqdm-learner", instance="a"}'
        values: '1 1 0x10'
      - series: 'up{job="sqdm-learner", instance="b"}'
        values: '1x12'
    alert_rule_test:
      - eval_time: 3m
        alertname: SqdmLearnerDown
        exp_alerts: []
      - eval_time: 6m
        alertname: SqdmLearnerDown
        exp_alerts:
          - exp_labels: { severity: critical, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "sqdm-learner a is down"
              description: "Prometheus cannot scrape a for 2 minutes. Microscopes using it scan without GP feedforward (plain ESC), i.e. at the slow speed."

  - name: fits too slow and too late
    interval: 1m
    input_series:
      # a: 3 fits a minute, all between 5 and 10 s; one in three comes after the next line.
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="a", le="5"}'
        values: '0x40'
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="a", le="10"}'
        values: '0+3x40'
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="a", le="+Inf"}'
        values: '0+3x40'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="a", outcome="ok"}'
        values: '0+2x40'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="a", outcome="stale"}'
        values: '0+1x40'
      # b: fast fits, none late.
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="b", le="1"}'
        values: '0+3x40'
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="b", le="5"}'
        values: '0+3x40'
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="b", le="10"}'
        values: '0+3x40'
      - series: 'sqdm_fit_duration_seconds_bucket{job="sqdm-learner", instance="b", le="+Inf"}'
        values: '0+3x40'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="b", outcome="ok"}'
        values: '0+3x40'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="b", outcome="stale"}'
        values: '0x40'
    promql_expr_test:
      - expr: sqdm:fit_stale_ratio:rate10m
        eval_time: 30m
        exp_samples:
          - labels: 'sqdm:fit_stale_ratio:rate10m{job="sqdm-learner", instance="a"}'
            value: 0.3333333333333333
          - labels: 'sqdm:fit_stale_ratio:rate10m{job="sqdm-learner", instance="b"}'
            value: 0
    alert_rule_test:
      - eval_time: 30m
        alertname: SqdmFitDeadlinesMissed
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "33.33% of fits on a come too late"
              description: "More than 20 % of hyperparameter fits finished after the next scan line had arrived, so their refined predictions were dropped and the controller used provisional ones."
      - eval_time: 30m
        alertname: SqdmFitNearLineBudget
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "Fits on a take 9.75s (p95)"
              description: "The 95th percentile of the hyperparameter fit time is above 80 % of the line budget. Fits will soon miss their line: lower inducing_ratio or active_lines, or give the server more cores (--fit-threads)."
      - eval_time: 30m
        alertname: SqdmFitsFailing
        exp_alerts: []

  - name: errors and failed fits
    interval: 1m
    input_series:
      - series: 'sqdm_lines_received_total{job="sqdm-learner", instance="a"}'
        values: '0+10x30'
      - series: 'sqdm_errors_total{job="sqdm-learner", instance="a", kind="invalid_argument"}'
        values: '0+1x30'
      - series: 'sqdm_predictions_sent_total{job="sqdm-learner", instance="a", kind="provisional"}'
        values: '0+10x30'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="a", outcome="ok"}'
        values: '0+4x30'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="a", outcome="failed"}'
        values: '0+1x30'
      - series: 'sqdm_lines_received_total{job="sqdm-learner", instance="b"}'
        values: '0+10x30'
      - series: 'sqdm_errors_total{job="sqdm-learner", instance="b", kind="invalid_argument"}'
        values: '0x30'
      - series: 'sqdm_predictions_sent_total{job="sqdm-learner", instance="b", kind="provisional"}'
        values: '0+10x30'
      - series: 'sqdm_fits_total{job="sqdm-learner", instance="b", outcome="ok"}'
        values: '0+5x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: SqdmHighErrorRate
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "sqdm-learner a returns errors for 10% of lines"
              description: "sqdm_errors_total by kind shows which (invalid_argument: a client sends bad lines; resource_exhausted: too many sessions; internal: a bug)."
      - eval_time: 25m
        alertname: SqdmFitsFailing
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "20% of fits on a fail"
              description: "Failed fits keep the previous model (GetSession's last_fit.failure says why); the predictions go stale as the scan moves on."
      - eval_time: 25m
        alertname: SqdmNoPredictions
        exp_alerts: []

  - name: no progress
    interval: 1m
    input_series:
      # a: two sessions open, the line counter frozen at 100; lines still arrive on b.
      - series: 'sqdm_sessions{job="sqdm-learner", instance="a"}'
        values: '2x40'
      - series: 'sqdm_lines_received_total{job="sqdm-learner", instance="a"}'
        values: '100x40'
      - series: 'sqdm_sessions{job="sqdm-learner", instance="b"}'
        values: '1x40'
      - series: 'sqdm_lines_received_total{job="sqdm-learner", instance="b"}'
        values: '0+6x40'
      # b's lines get no provisional predictions: its counter never moves.
      - series: 'sqdm_predictions_sent_total{job="sqdm-learner", instance="b", kind="provisional"}'
        values: '0x40'
    alert_rule_test:
      - eval_time: 30m
        alertname: SqdmSessionsStalled
        exp_alerts:
          - exp_labels: { severity: info, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "2 sessions on a receive no lines"
              description: "No scan line arrived in 15 minutes although sessions are open. Idle sessions are dropped after --session-ttl."
      - eval_time: 30m
        alertname: SqdmNoPredictions
        exp_alerts:
          - exp_labels: { severity: critical, job: sqdm-learner, instance: b }
            exp_annotations:
              summary: "sqdm-learner b receives lines but sends no predictions"
              description: "Lines are accepted but no provisional prediction has been sent for 5 minutes; every scan on this server runs without feedforward."

  - name: provisional latency
    interval: 1m
    input_series:
      - series: 'sqdm_provisional_latency_seconds_bucket{job="sqdm-learner", instance="a", le="0.005"}'
        values: '0+1x30'
      - series: 'sqdm_provisional_latency_seconds_bucket{job="sqdm-learner", instance="a", le="0.01"}'
        values: '0+10x30'
      - series: 'sqdm_provisional_latency_seconds_bucket{job="sqdm-learner", instance="a", le="+Inf"}'
        values: '0+10x30'
      - series: 'sqdm_provisional_latency_seconds_bucket{job="sqdm-learner", instance="b", le="0.005"}'
        values: '0+10x30'
      - series: 'sqdm_provisional_latency_seconds_bucket{job="sqdm-learner", instance="b", le="0.01"}'
        values: '0+10x30'
      - series: 'sqdm_provisional_latency_seconds_bucket{job="sqdm-learner", instance="b", le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: SqdmProvisionalLatencyHigh
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "Provisional predictions on a take 7.222ms (p50)"
              description: "The median time from a line's arrival to its provisional prediction is above 5 ms."

  - name: refined predictions late or skipped
    interval: 1m
    input_series:
      # a: 10 refined predictions a minute, one of them late, three skipped.
      - series: 'sqdm_refined_predictions_total{job="sqdm-learner", instance="a", outcome="on_time"}'
        values: '0+6x30'
      - series: 'sqdm_refined_predictions_total{job="sqdm-learner", instance="a", outcome="late"}'
        values: '0+1x30'
      - series: 'sqdm_refined_predictions_total{job="sqdm-learner", instance="a", outcome="skipped"}'
        values: '0+3x30'
      # b: all on time.
      - series: 'sqdm_refined_predictions_total{job="sqdm-learner", instance="b", outcome="on_time"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 5m
        alertname: SqdmRefinedPredictionsLate
        exp_alerts: []
      - eval_time: 25m
        alertname: SqdmRefinedPredictionsLate
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "10% of refined predictions on a are late"
              description: "More than 1 % of refined predictions were ready after their line's deadline and were withheld (the provisional prediction stood). Give the server CPU it does not share, or raise the sessions' transport_margin_seconds."
      - eval_time: 25m
        alertname: SqdmRefinedPredictionsSkipped
        exp_alerts:
          - exp_labels: { severity: warning, job: sqdm-learner, instance: a }
            exp_annotations:
              summary: "30% of fits on a are skipped"
              description: "More than 20 % of fits could not buy one evaluation before their line's deadline: the server holds more microscopes than its capacity (docs/design/deadlines.md). Move sessions to another replica or add cores (--fit-threads)."
