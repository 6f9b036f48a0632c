#!/usr/bin/env bash
# Regenerates docs/figures/*.png and docs/results/* (sweep.csv, table.md, summary.json,
# comptime-*.csv): the paper's experiments, see docs/results/paper/README.md.
#   scripts/reproduce.sh            # the full reproduction (R1, then R2 merged into the same docs/)
#   scripts/reproduce.sh --reduced  # what CI runs as client/tests/reproduce.rs (R1 V+, ~1 min)
# Extra arguments go to `sqdm-client reproduce` (e.g. --learner-jobs 1 --raw /tmp/raw).
# Learner scans are timed in wall-clock time: run it on an otherwise idle machine for the
# compute-time figures to mean "this machine" rather than "this machine under load".
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p sqdm-client
bin="${CARGO_TARGET_DIR:-target}/release/sqdm-client"
start=$(date +%s)
if [[ "${1:-}" == "--reduced" ]]; then
  shift
  "$bin" reproduce --reduced --out "${CARGO_TARGET_DIR:-target}/reproduce-reduced" "$@"
else
  # In two parts so that a part's results are on disk before the next starts; --merge keeps R1's.
  "$bin" reproduce --only r1 --out docs "$@"
  "$bin" reproduce --only r2 --merge --out docs "$@"
fi
echo "reproduce.sh: $(( $(date +%s) - start )) s wall-clock"
