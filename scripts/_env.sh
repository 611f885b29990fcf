# Sourced by scripts/demo and scripts/test: create (or reuse) .venv at the repo root, install
# torch==2.13.0 first where the venv has no torch (a bare `torch` requirement left to resolve on its
# own downloads a multi-GB CUDA build), then the project with its test extras. Reinstalls only when
# pyproject.toml changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv with $($PY --version 2>&1)" >&2
    "$PY" -m venv .venv
fi
VPY="$ROOT/.venv/bin/python"
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
    echo "[setup] installing torch==2.13.0" >&2
    "$VPY" -m pip install -q --upgrade pip >&2
    "$VPY" -m pip install -q "torch==2.13.0" >&2
fi
STAMP=".venv/.torchsss-installed"
HASH="$(cat pyproject.toml | "$VPY" -c 'import hashlib,sys; print(hashlib.sha256(sys.stdin.buffer.read()).hexdigest())')"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$HASH" ]; then
    echo "[setup] installing torchsss with its test extras" >&2
    "$VPY" -m pip install -q -e ".[test]" >&2
    echo "$HASH" > "$STAMP"
fi
