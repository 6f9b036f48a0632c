#!/usr/bin/env bash
# The capacity table of docs/results/capacity/README.md: one release server per run on loopback,
# `sqdm-client load` against it, one row per run in OUT/table.md (and each run's JSON in OUT/).
#
#   cargo build --release --locked -p sqdm-learner -p sqdm-client
#   scripts/capacity.sh OUT r2:8:1 r2:16:1 r2:16:2 r1:16:1 probe:1:1 ...
#
# A run is PRESET:MICROSCOPES:FIT_THREADS[:NICE]. PRESET is r1 or r2 (`load --preset`, 5 warm-up
# lines so the active set is full), or `probe`: issue 14's one-session probe (200 px lines every
# 2 s, budget 1.0 s, 100 evaluations, no warm-up). NICE (default 0) is the server's nice value, as
# systemd's Nice= sets it (deploy/systemd sets -5; below 0 needs root); its fit workers run 10
# nicer. DURATION (s, default 150) is each run's length. MAX_EVALUATIONS, if set, is sent with
# every session of the r1/r2 runs: an explicit count also lifts a SELECT session's default
# fit_budget_fraction cap, so `MAX_EVALUATIONS=100` gives fits the whole backward scan (the
# heaviest load); unset, sessions take the server's defaults.
# The 1-minute load average before each run is in its row: on a shared machine it is the first
# thing to read next to a latency.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
BIN="${SQDM_BIN_DIR:-$ROOT/target/release}"
DURATION="${DURATION:-150}"
GRPC="${SQDM_CAPACITY_GRPC:-127.0.0.1:50171}"
HTTP="${SQDM_CAPACITY_HTTP:-127.0.0.1:8171}"
[ $# -ge 2 ] || { sed -n '2,12p' "$0"; exit 2; }
OUT=$1; shift
for b in sqdm-learner sqdm-client; do
    [ -x "$BIN/$b" ] || { echo "capacity: $BIN/$b missing: build it first (see the header)" >&2; exit 1; }
done
mkdir -p "$OUT"
server=
stop_server() { [ -n "$server" ] && kill "$server" 2>/dev/null && wait "$server" 2>/dev/null; server=; }
trap stop_server EXIT
table="$OUT/table.md"
[ -s "$table" ] || {
    echo "| size | max evaluations sent | fit threads | server nice | microscopes | load avg | on time | late / missing (skipped, withheld) | cut > 5 % early | CG evals per fit mean / p50 | provisional p50 / p99 / max ms | server-side provisional p50 / p99 ms | slack p50 / min ms | server CPU ms per line | errors |"
    echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
} > "$table"
for spec in "$@"; do
    IFS=: read -r preset n threads nice_v <<< "$spec"
    nice_v=${nice_v:-0}
    case $preset in
        r1|r2) args=(--preset "$preset" --warmup-lines 5 --duration "$DURATION"
                     ${MAX_EVALUATIONS:+--max-evaluations "$MAX_EVALUATIONS"}) ;;
        probe) args=(--pixels 200 --line-period 2 --budget 1.0 --max-evaluations 100 --duration 60) ;;
        *) echo "capacity: unknown preset '$preset' in '$spec' (r1, r2 or probe)" >&2; exit 2 ;;
    esac
    name="$preset-$n-$threads-nice$nice_v-evals${MAX_EVALUATIONS:-default}"
    nice -n "$nice_v" "$BIN/sqdm-learner" serve --grpc-addr "$GRPC" --http-addr "$HTTP" \
        --fit-threads "$threads" > "$OUT/$name.server.log" 2>&1 &
    server=$!
    for _ in $(seq 50); do curl -sf "http://$HTTP/readyz" > /dev/null 2>&1 && break; sleep 0.2; done
    load=$(cut -d' ' -f1 /proc/loadavg)
    echo "=== capacity: $spec (load average $load)"
    "$BIN/sqdm-client" load --server "http://$GRPC" --metrics-addr "$HTTP" --microscopes "$n" \
        "${args[@]}" --out "$OUT/$name.json"
    # The server's own view (its provisional latency histogram, fit outcomes) beside the client's.
    curl -sf "http://$HTTP/metrics" > "$OUT/$name.metrics" || true
    stop_server
    python3 - "$OUT/$name.json" "$preset" "$threads" "$load" "$nice_v" >> "$table" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))
preset, threads, load, nice = sys.argv[2:6]
on, pred = r["refined_on_time"], r["predicted_lines"]
pct = 100.0 * on / pred if pred else float("nan")
e = r.get("evaluations_per_fit") or [float("nan")] * 2
p = r["provisional_ms"] or [float("nan")] * 3
s = r.get("slack_ms") or [float("nan")] * 3
sp = r.get("server_provisional_ms")
sp = "-" if sp is None else f"<= {sp[0]:g} / <= {sp[1]:g}"
cpu = r.get("server_cpu_ms_per_line")
mx = r['config'].get('max_evaluations') or 'default'
print(f"| {preset.upper() if preset != 'probe' else 'probe'} | {mx} | {threads} | {nice} | {r['config']['microscopes']} | {load} "
      f"| {on}/{pred} ({pct:.1f} %) | {r['refined_late']} / {r['refined_missing']} "
      f"({r['reported_skipped']}, {r['reported_late']}) | {r['cut_early']} | {e[0]:.1f} / {e[1]:.0f} "
      f"| {p[0]:.1f} / {p[1]:.1f} / {p[2]:.1f} | {sp} | {s[0]:.0f} / {s[1]:.1f} "
      f"| {'-' if cpu is None else f'{cpu:.0f}'} | {r['errors']} |")
EOF
done
cat "$table"
