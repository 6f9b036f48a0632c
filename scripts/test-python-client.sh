#!/usr/bin/env bash
# The Python client package (python/) and its pytest suite (python/tests), against the real
# server: a venv under the cargo target dir with the pinned python/requirements.txt (reused while
# that file is unchanged), a debug build of `sqdm-learner`, the package built into a wheel the way
# `pip install ./python` builds it (isolated build environment, stubs generated from proto/, the
# same pins applied as constraints) and installed from that wheel, then pytest. Pytest runs from a
# neutral directory so it imports the installed package, not python/sqdm_learner.
set -euo pipefail
export PIP_DISABLE_PIP_VERSION_CHECK=1
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
VENV="${SQDM_PY_VENV:-$TARGET/python-client-venv}"
REQ="$ROOT/python/requirements.txt"
# The whole pytest run is bounded; each test bounds its own waits well below this.
PYTEST_TIMEOUT="${SQDM_PYTEST_TIMEOUT:-900}"

# shellcheck source=pinned-venv.sh source-path=SCRIPTDIR
. "$ROOT/scripts/pinned-venv.sh"
pinned_venv "$VENV" "$REQ"

# The same build as `cargo test --workspace` (same feature unification, so a no-op after it): it
# links target/debug/sqdm-learner for the integration tests, and these tests use that binary.
cargo test --workspace --locked --no-run
export SQDM_LEARNER_BIN="$TARGET/debug/sqdm-learner"

wheels="$TARGET/python-client-wheel"
# setuptools builds in python/build (git-ignored); a module left there from an older tree would
# end up in the wheel.
rm -rf "$wheels" "$ROOT/python/build"
PIP_CONSTRAINT="$REQ" "$VENV/bin/python" -m pip wheel -q --no-deps -w "$wheels" "$ROOT/python"
wheel=("$wheels"/sqdm_learner-*.whl)
"$VENV/bin/python" -m pip install -q --no-deps --force-reinstall "${wheel[0]}"
export SQDM_WHEEL="${wheel[0]}"

mkdir -p "$TARGET/python-client-run"
cd "$TARGET/python-client-run"
set +e
timeout -k 30 "$PYTEST_TIMEOUT" "$VENV/bin/python" -P -m pytest -q -p no:cacheprovider \
    --rootdir "$ROOT/python" -c "$ROOT/python/pyproject.toml" "$ROOT/python/tests" "$@"
rc=$?
set -e
case $rc in
    0) ;;
    5) echo "test-python-client: pytest collected no tests" >&2; exit 1 ;;
    124|137) echo "test-python-client: pytest did not finish within ${PYTEST_TIMEOUT} s" >&2; exit 1 ;;
    *) exit "$rc" ;;
esac
