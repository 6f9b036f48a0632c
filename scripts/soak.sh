#!/usr/bin/env bash
# An hour-long soak of one server on loopback, run by hand (not part of scripts/test-all):
# eight R2 microscopes (200 px lines every 13.5 s), half of them streaming pixels in chunks, a
# disk store (--data-dir) so sessions survive, one SIGKILL and restart of the server half-way,
# and one microscope that drops its stream mid-line and resumes.
#
#   cargo build --release --locked -p sqdm-learner -p sqdm-client
#   scripts/soak.sh OUT            # OUT e.g. docs/results/soak
#
# Environment: DURATION (s, default 3600), MICROSCOPES (8), PIXEL_MICROSCOPES (4), KILL_AT (s after
# the load starts, default DURATION/2), DOWN_S (s the server stays dead, default 3),
# DISCONNECT_AT (s, default DURATION/3), DISCONNECT_FOR (s, default 30), SAMPLE_S (RSS sample
# period, default 10), SQDM_BIN_DIR (default target/release), METHOD (fitc), IMAGE_LINES (lines
# per image, default 200: the whole 45-min R2 image; fewer end each image and start a new
# session sooner, so the run sees many whole images), STAGGER (1: microscopes start spread over
# one image's time, so images end spread out; default 0), SERVER_ARGS (more `serve` flags).
#
# OUT gets: rss.csv (Unix time, server pid, VmRSS KiB, 1-min load average, server CPU s),
# events.jsonl (the load client's per-line, error and resume records), load.json (its report),
# server-*.log, times.env (load start, kill, restart), and summary.json / summary.md from
# scripts/soak_report.py (RSS slope after warm-up, errors outside the restart window, refined
# predictions on time, acknowledged lines and pixels lost), which can be re-run on OUT alone.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
BIN="${SQDM_BIN_DIR:-$ROOT/target/release}"
DURATION="${DURATION:-3600}"
MICROSCOPES="${MICROSCOPES:-8}"
PIXEL_MICROSCOPES="${PIXEL_MICROSCOPES:-4}"
KILL_AT="${KILL_AT:-$((DURATION / 2))}"
DOWN_S="${DOWN_S:-3}"
DISCONNECT_AT="${DISCONNECT_AT:-$((DURATION / 3))}"
DISCONNECT_FOR="${DISCONNECT_FOR:-30}"
SAMPLE_S="${SAMPLE_S:-10}"
METHOD="${METHOD:-fitc}"
IMAGE_LINES="${IMAGE_LINES:-200}"
STAGGER="${STAGGER:-0}"
SERVER_ARGS="${SERVER_ARGS:-}"
[ $# -eq 1 ] || { sed -n '2,22p' "$0"; exit 2; }
OUT=$1
for b in sqdm-learner sqdm-client; do
    [ -x "$BIN/$b" ] || { echo "soak: $BIN/$b missing: build it first (see the header)" >&2; exit 1; }
done
mkdir -p "$OUT"
rm -f "$OUT/events.jsonl" "$OUT/rss.csv" "$OUT/times.env" "$OUT"/server-*.log
DATA="$(mktemp -d "${TMPDIR:-/tmp}/sqdm-soak.XXXXXX")"
server=
sampler=
cleanup() {
    [ -n "$sampler" ] && kill "$sampler" 2>/dev/null || true
    [ -n "$server" ] && kill "$server" 2>/dev/null && wait "$server" 2>/dev/null || true
    rm -rf "$DATA"
}
trap cleanup EXIT

# Starts the server (on $1 = grpc and $2 = http address, 127.0.0.1:0 the first time) and waits
# for its JSON "serving" line, which names the addresses it bound.
start_server() {
    local log="$OUT/server-$3.log"
    # shellcheck disable=SC2086 # SERVER_ARGS is a list of flags
    "$BIN/sqdm-learner" serve --grpc-addr "$1" --http-addr "$2" --log-format json \
        --data-dir "$DATA/store" $SERVER_ARGS > "$log" 2>&1 &
    server=$!
    echo "$server" > "$DATA/pid"
    for _ in $(seq 300); do
        if line=$(grep -m1 '"sqdm-learner serving"' "$log" 2>/dev/null); then
            GRPC=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["fields"]["grpc_addr"])' "$line")
            HTTP=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["fields"]["http_addr"])' "$line")
            return 0
        fi
        kill -0 "$server" 2>/dev/null || { echo "soak: the server exited:" >&2; tail "$log" >&2; exit 1; }
        sleep 0.1
    done
    echo "soak: no serving line in 30 s" >&2
    exit 1
}

start_server 127.0.0.1:0 127.0.0.1:0 1
echo "soak: server $server on grpc $GRPC, http $HTTP; load average $(cut -d' ' -f1-3 /proc/loadavg)"

# RSS, load average and the server's CPU time every SAMPLE_S s (the pid changes at the restart).
(
    echo "t,pid,rss_kib,load1,cpu_s"
    tck=$(getconf CLK_TCK)
    while :; do
        pid=$(cat "$DATA/pid" 2>/dev/null || true)
        rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
        cpu=$(awk -v t="$tck" '{print ($14 + $15) / t}' "/proc/$pid/stat" 2>/dev/null || true)
        [ -n "$rss" ] && echo "$(date +%s.%N),$pid,$rss,$(cut -d' ' -f1 /proc/loadavg),$cpu"
        sleep "$SAMPLE_S"
    done
) > "$OUT/rss.csv" &
sampler=$!

stagger=()
[ "$STAGGER" = 1 ] && stagger=(--stagger)
load_start=$(date +%s.%N)
"$BIN/sqdm-client" load --server "http://$GRPC" --preset r2 --method "$METHOD" \
    --microscopes "$MICROSCOPES" --pixel-microscopes "$PIXEL_MICROSCOPES" \
    --image-lines "$IMAGE_LINES" "${stagger[@]}" \
    --duration "$DURATION" --disconnect-at "$DISCONNECT_AT" --disconnect-for "$DISCONNECT_FOR" \
    --events "$OUT/events.jsonl" --out "$OUT/load.json" > "$OUT/load.txt" 2>&1 &
load=$!

sleep "$KILL_AT"
kill_t=$(date +%s.%N)
kill -KILL "$server"
wait "$server" 2>/dev/null || true
sleep "$DOWN_S"
start_server "$GRPC" "$HTTP" 2
serving_t=$(date +%s.%N)
echo "soak: SIGKILL at +${KILL_AT} s, serving again $(python3 -c "print(round($serving_t - $kill_t, 2))") s later (pid $server)"
cat > "$OUT/times.env" <<EOF
load_start=$load_start
kill=$kill_t
serving_again=$serving_t
duration=$DURATION
microscopes=$MICROSCOPES
pixel_microscopes=$PIXEL_MICROSCOPES
disconnect_at=$DISCONNECT_AT
disconnect_for=$DISCONNECT_FOR
method=$METHOD
image_lines=$IMAGE_LINES
stagger=$STAGGER
server_args=$SERVER_ARGS
bin=$BIN
commit=$(git -C "$ROOT" rev-parse --short HEAD)
nproc=$(nproc)
EOF

wait "$load" || echo "soak: the load client exited with $?" >&2
cat "$OUT/load.txt"
kill "$sampler" 2>/dev/null || true
sampler=
python3 "$ROOT/scripts/soak_report.py" "$OUT"
