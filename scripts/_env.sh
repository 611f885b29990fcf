# Sourced by scripts/demo and scripts/test: create (or reuse) .venv at the repo root, install
# torch==2.13.0 first where the venv has no torch (a bare `torch` requirement left to resolve on its
# own downloads a multi-GB CUDA build), then the project with its test extras, then (optional, never
# fatal) the `interop` extra (Mitsuba 3). Reinstalls only when pyproject.toml changed since the last
# install.
set -euo pipefail
# pip on some machines warns about local index folders it cannot find; keep that noise out
pipq() {
    local log rc=0
    log="$(mktemp)"
    "$VPY" -m pip install -q "$@" >"$log" 2>&1 || rc=$?
    grep -v "^WARNING: Location" "$log" >&2 || true
    rm -f "$log"
    return "$rc"
}
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
    echo "[setup] torchsss needs Python >= 3.10; $PY is $("$PY" --version 2>&1)" >&2
    echo "[setup] set PYTHON=/path/to/python3.10+ and run again" >&2
    exit 1
fi
if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv with $($PY --version 2>&1)" >&2
    "$PY" -m venv .venv
fi
VPY="$ROOT/.venv/bin/python"
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
    echo "[setup] installing torch==2.13.0" >&2
    pipq --upgrade pip
    pipq "torch==2.13.0"
fi
STAMP=".venv/.torchsss-installed"
HASH="$(cat pyproject.toml | "$VPY" -c 'import hashlib,sys; print(hashlib.sha256(sys.stdin.buffer.read()).hexdigest())')"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$HASH" ]; then
    echo "[setup] installing torchsss with its test extras" >&2
    pipq -e ".[test]"
    # optional: Mitsuba 3 (extra `interop`) lets the interop test render a plate against
    # torchsss relight; where it cannot be installed that one test skips and says why
    pipq -e ".[interop]" || echo "[setup] mitsuba could not be installed: the Mitsuba" \
        "rendering test will skip (pip install -e '.[interop]' to retry)" >&2
    echo "$HASH" > "$STAMP"
fi
# optional (never fatal): the browser viewer's npm packages (`torchsss view` and its test; pinned
# by torchsss/view/package-lock.json), installed where npm is present and again only when the
# lock file changes
VIEW_DIR="torchsss/view"
VIEW_STAMP="$VIEW_DIR/node_modules/.torchsss-npm-ci"
if command -v npm >/dev/null 2>&1 && [ -f "$VIEW_DIR/package-lock.json" ]; then
    VHASH="$("$VPY" -c 'import hashlib,sys; print(hashlib.sha256(open(sys.argv[1],"rb").read()).hexdigest())' "$VIEW_DIR/package-lock.json")"
    if [ ! -f "$VIEW_STAMP" ] || [ "$(cat "$VIEW_STAMP")" != "$VHASH" ]; then
        echo "[setup] installing the viewer's npm packages (npm ci in $VIEW_DIR)" >&2
        vlog="$(mktemp)"
        if (cd "$VIEW_DIR" && npm ci --ignore-scripts --no-audit --no-fund --loglevel=error) \
                >"$vlog" 2>&1; then
            echo "$VHASH" > "$VIEW_STAMP"
        else
            tail -n 3 "$vlog" >&2 || true
            echo "[setup] npm ci failed: torchsss view will say how to install, and its" \
                "browser test will skip" >&2
        fi
        rm -f "$vlog"
    fi
fi
# optional (never fatal): Debian's chromium for the viewer's browser test, as root where apt-get
# is present; tried once (.venv/.torchsss-chromium-tried; delete it to try again)
CHROME_TRIED=".venv/.torchsss-chromium-tried"
if ! command -v chromium >/dev/null 2>&1 && [ ! -f "$CHROME_TRIED" ] \
        && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "[setup] installing Debian's chromium (the viewer's browser test)" >&2
    touch "$CHROME_TRIED"
    export DEBIAN_FRONTEND=noninteractive
    if ! { apt-get install -y -qq chromium >/dev/null 2>&1 \
            || { apt-get update -qq >/dev/null 2>&1 \
                 && apt-get install -y -qq chromium >/dev/null 2>&1; }; }; then
        echo "[setup] chromium could not be installed: the viewer's browser test will skip" \
            "(apt-get install chromium to retry)" >&2
    fi
fi
