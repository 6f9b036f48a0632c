#!/usr/bin/env bash
# Our Gwyddion Simple Field files against an independent reader and writer (PyPI `gsffile`):
# a venv under the cargo target dir with pinned packages (reused while they are unchanged), the
# debug `sqdm-client` binary of the test build, then scripts/gsf_interop.py.
set -euo pipefail
export PIP_DISABLE_PIP_VERSION_CHECK=1
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
VENV="$TARGET/gsf-interop-venv"
REQ="$ROOT/scripts/gsf-interop-requirements.txt"
# shellcheck source=pinned-venv.sh source-path=SCRIPTDIR
. "$ROOT/scripts/pinned-venv.sh"
pinned_venv "$VENV" "$REQ"
# The same build as `cargo test --workspace` (same feature unification, so a no-op after it).
cargo test --workspace --locked --no-run -q
work="$TARGET/gsf-interop"
rm -rf "$work"
exec "$VENV/bin/python" "$ROOT/scripts/gsf_interop.py" "$TARGET/debug/sqdm-client" "$work"
