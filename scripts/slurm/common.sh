# Sourced by the job scripts beside it. CLFNET_DRY_RUN=1 prints each command instead of running it
# (the tests do that; no scheduler is needed). CLFNET_PYTHON picks the interpreter (default: the
# project's .venv on the shared file system).
set -euo pipefail
PYTHON=${CLFNET_PYTHON:-.venv/bin/python}

run() {
    if [ -n "${CLFNET_DRY_RUN:-}" ]; then
        printf '%q ' "$@"
        echo
    else
        "$@"
    fi
}
