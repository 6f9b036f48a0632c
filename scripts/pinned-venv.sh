# Sourced by the test scripts: `pinned_venv VENV REQUIREMENTS` makes VENV a venv with exactly the
# pinned REQUIREMENTS, rebuilt only when that file changes (its hash is kept in the venv).
# shellcheck shell=bash
pinned_venv() {
    local venv=$1 req=$2
    local stamp="$venv/.requirements.sha256" want
    want="$(sha256sum "$req" | cut -d' ' -f1)"
    if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
        rm -rf "$venv"
        python3 -m venv "$venv"
        "$venv/bin/python" -m pip install -q -r "$req"
        echo "$want" >"$stamp"
    fi
}
