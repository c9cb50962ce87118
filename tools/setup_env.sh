#!/usr/bin/env bash
# One-command, idempotent development environment for LaGS (what `make env` runs).
#
#   .venv/                 the stack of requirements/lock.txt, every version pinned, installed
#                          with --no-deps (several upstream metadata pins are wrong for this
#                          stack, see docs/environment.md), plus this project editable.
#   $LAGS_CACHE_DIR/wheels/cp<py>-torch<ver>/mmcv-2.1.0-*.whl
#                          mmcv built once from its sdist with ops, reused by every later run and
#                          every fresh clone on this machine (default cache: ~/.cache/lags).
#
# Environment: PYTHON (interpreter to build the venv from), VENV (default .venv),
# LAGS_CACHE_DIR, MAX_JOBS (parallel compile jobs for the mmcv build, default: nproc).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="${VENV:-.venv}"
CACHE_DIR="${LAGS_CACHE_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/lags}"
TORCH_VERSION="$(sed -n 's/^torch==\([^ #]*\).*/\1/p' requirements/lock.txt)"
MMCV_VERSION="$(sed -n 's/^mmcv==\([^ #]*\).*/\1/p' requirements/mmcv.txt)"
BUILD_SETUPTOOLS="$(sed -n 's/^setuptools==\([^ #]*\).*/\1/p' requirements/mmcv.txt)"
BUILD_WHEEL="$(sed -n 's/^wheel==\([^ #]*\).*/\1/p' requirements/mmcv.txt)"

say() { printf '[make env] %s\n' "$*"; }
die() { printf '[make env] ERROR: %s\n' "$*" >&2; exit 1; }

# --- the interpreter ---------------------------------------------------------------------
if [ -z "${PYTHON:-}" ]; then
  if command -v python3.11 >/dev/null 2>&1; then PYTHON=python3.11; else PYTHON=python3; fi
fi
command -v "$PYTHON" >/dev/null 2>&1 || die "no Python interpreter '$PYTHON' on PATH; install Python 3.11 or set PYTHON=/path/to/python3.11"
PY_TAG="$("$PYTHON" -c 'import sys; print(f"cp{sys.version_info[0]}{sys.version_info[1]}")')"
case "$PY_TAG" in
  cp310|cp311|cp312) ;;
  *) die "unsupported $("$PYTHON" -V 2>&1) at $(command -v "$PYTHON"): torch ${TORCH_VERSION} + mmcv ${MMCV_VERSION} need Python 3.10-3.12 (3.11 is the verified one); set PYTHON=/path/to/python3.11" ;;
esac
"$PYTHON" -c 'import venv, ensurepip' 2>/dev/null || die "$PYTHON lacks the venv/ensurepip modules (Debian: apt-get install python3-venv)"

KEY="${PY_TAG}-torch${TORCH_VERSION}"
WHEEL_DIR="$CACHE_DIR/wheels/$KEY"
STAMP="$VENV/.lags-env-stamp"
FINGERPRINT="$(cat requirements/lock.txt requirements/mmcv.txt setup.py tools/setup_env.sh | sha256sum | cut -d' ' -f1)-$KEY"

# --- fast path: nothing changed ----------------------------------------------------------
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$FINGERPRINT" ] \
   && "$VENV/bin/python" -c 'import lags, mmcv.ops' >/dev/null 2>&1; then
  say "environment up to date ($VENV, $KEY)"
  exit 0
fi

# --- mmcv wheel: build once, cache outside the repository --------------------------------
mkdir -p "$WHEEL_DIR"
find_wheel() { ls "$WHEEL_DIR"/mmcv-"${MMCV_VERSION}"-*.whl 2>/dev/null | head -n 1 || true; }
exec 9>"$WHEEL_DIR/.lock"
flock 9   # two clones building at once: the second waits and reuses the first one's wheel
MMCV_WHEEL="$(find_wheel)"
if [ -z "$MMCV_WHEEL" ]; then
  command -v gcc >/dev/null 2>&1 && command -v g++ >/dev/null 2>&1 \
    || die "building mmcv ${MMCV_VERSION} with ops needs a C++ compiler (gcc and g++); none found (Debian: apt-get install build-essential)"
  "$PYTHON" -c 'import sysconfig, os, sys; sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) else 1)' \
    || die "building mmcv needs the Python headers (Python.h) for $PYTHON (Debian: apt-get install python3-dev)"
  say "no cached mmcv wheel in $WHEEL_DIR: building mmcv ${MMCV_VERSION} with ops (about 10-15 min on 2 cores, once per machine)"
  BUILD_VENV="$(mktemp -d "$CACHE_DIR/build-venv.XXXXXX")"
  BUILD_LOG="$CACHE_DIR/mmcv-build-$KEY.log"
  trap 'rm -rf "$BUILD_VENV"' EXIT
  "$PYTHON" -m venv "$BUILD_VENV"
  "$BUILD_VENV/bin/python" -m pip install -q --no-deps "setuptools==${BUILD_SETUPTOOLS}" "wheel==${BUILD_WHEEL}" \
    || die "could not install the mmcv build tools (setuptools ${BUILD_SETUPTOOLS}, wheel ${BUILD_WHEEL}) from the package index"
  # torch's metadata asks for setuptools>=77, which has no pkg_resources for mmcv's setup.py:
  # take torch and its own dependencies from the lock file without resolving.
  grep -E '^(torch|filelock|fsspec|Jinja2|MarkupSafe|mpmath|networkx|sympy|typing_extensions|numpy)==' requirements/lock.txt \
    > "$BUILD_VENV/requirements.txt"
  "$BUILD_VENV/bin/python" -m pip install -q --no-deps -r "$BUILD_VENV/requirements.txt" \
    || die "could not install torch ${TORCH_VERSION} into the mmcv build environment"
  if ! MMCV_WITH_OPS=1 MAX_JOBS="${MAX_JOBS:-$(nproc)}" "$BUILD_VENV/bin/python" -m pip wheel --no-deps --no-build-isolation \
        -w "$WHEEL_DIR" "mmcv==${MMCV_VERSION}" >"$BUILD_LOG" 2>&1; then
    tail -n 30 "$BUILD_LOG" >&2
    die "the mmcv ${MMCV_VERSION} build failed; full log: $BUILD_LOG. Check the compiler and free disk space, then run 'make env' again"
  fi
  MMCV_WHEEL="$(find_wheel)"
  [ -n "$MMCV_WHEEL" ] || die "the mmcv build reported success but left no wheel in $WHEEL_DIR (log: $BUILD_LOG)"
  say "built $(basename "$MMCV_WHEEL")"
else
  say "reusing cached $MMCV_WHEEL"
fi
flock -u 9

# --- the venv ----------------------------------------------------------------------------
if [ ! -x "$VENV/bin/python" ]; then
  say "creating $VENV with $("$PYTHON" -V 2>&1)"
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip install -q --no-deps)
say "installing the pinned stack (requirements/lock.txt)"
"${PIP[@]}" -r requirements/lock.txt || die "installing requirements/lock.txt failed (see pip's message above)"
"${PIP[@]}" "$MMCV_WHEEL" || die "installing $MMCV_WHEEL failed; delete it and run 'make env' to rebuild"
say "installing lags (editable)"
"${PIP[@]}" --no-build-isolation -e . || die "the editable install of this project failed"

"$VENV/bin/python" - <<'PY' || die "the environment was installed but does not import; see the traceback above"
import mmcv, mmcv.ops, mmdet, mmdet3d, mmengine, torch
import mmdet3d.models, mmdet3d.datasets, mmdet3d.structures  # noqa: F401
import lags
print(f'[make env] torch {torch.__version__}, mmengine {mmengine.__version__}, mmcv {mmcv.__version__} (ops), '
      f'mmdet {mmdet.__version__}, mmdet3d {mmdet3d.__version__}, lags {lags.__version__}')
PY
say "building the fused CPU kernels of lags.ops (once per source change, cached in ~/.cache/torch_extensions)"
"$VENV/bin/python" -c 'from lags.ops.cpu_kernels import load_splat_kernel; load_splat_kernel(required=True)' \
  || die "building the fused CPU splat kernel failed (needs g++ and ninja; see above); LAGS_SPLAT_BACKEND=torch runs without it"
echo "$FINGERPRINT" > "$STAMP"
say "ready: source $VENV/bin/activate"
