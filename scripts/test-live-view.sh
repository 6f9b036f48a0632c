#!/usr/bin/env bash
# The live page in a real browser: headless Chromium from Debian's packages (installed when
# /usr/bin/chromium is missing), driven over the DevTools protocol by scripts/live_view.py in a
# venv with the pinned websocket-client, against the debug server and client binaries of the
# test build and a simulated R1 scan. Screenshots land in $TARGET/live-view.
set -euo pipefail
export PIP_DISABLE_PIP_VERSION_CHECK=1
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
VENV="$TARGET/live-view-venv"
REQ="$ROOT/scripts/live-view-requirements.txt"
if [ ! -x /usr/bin/chromium ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null
fi
# shellcheck source=pinned-venv.sh source-path=SCRIPTDIR
. "$ROOT/scripts/pinned-venv.sh"
pinned_venv "$VENV" "$REQ"
# The same build as `cargo test --workspace` (same feature unification, so a no-op after it).
cargo test --workspace --locked --no-run -q
work="$TARGET/live-view"
rm -rf "$work"
exec timeout -k 30 900 "$VENV/bin/python" "$ROOT/scripts/live_view.py" \
    "$TARGET/debug/sqdm-learner" "$TARGET/debug/sqdm-client" /usr/bin/chromium "$work"
