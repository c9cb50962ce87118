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
# On a machine with an NVIDIA GPU (nvidia-smi lists one) or with LAGS_CUDA=1 the venv gets the
# CUDA build of the same torch instead, with its pinned runtime wheels (requirements/lock-cuda.txt,
# hash-checked, about 3 GB), and mmcv is built with CUDA ops (FORCE_CUDA=1, for the GPU's
# architecture) where nvcc exists; without nvcc its ops are built for the CPU and the script says
# what still works. The CUDA wheels are cached under a key that names the CUDA version:
#   $LAGS_CACHE_DIR/wheels/cp<py>-torch<ver>-cu<torch cuda>-sm<arches>|-cpuops/mmcv-2.1.0-*.whl
#
# Environment: PYTHON (interpreter to build the venv from), VENV (default .venv),
# LAGS_CACHE_DIR, MAX_JOBS (parallel compile jobs for the mmcv build, default: nproc),
# LAGS_CUDA (1: CUDA build even without a visible GPU, 0: CPU build even with one; default: auto),
# TORCH_CUDA_ARCH_LIST (e.g. "9.0"; default: the visible GPUs' compute capabilities),
# CUDA_HOME (the toolkit whose nvcc builds mmcv; default: the nvcc on PATH).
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

# --- CPU or CUDA --------------------------------------------------------------------------
case "${LAGS_CUDA:-auto}" in
  1) USE_CUDA=1 ;;
  0) USE_CUDA=0 ;;
  auto) if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L 2>/dev/null | grep -q '^GPU '; then USE_CUDA=1; else USE_CUDA=0; fi ;;
  *) die "LAGS_CUDA must be 1, 0 or unset (auto), got '${LAGS_CUDA}'" ;;
esac
# torch and the packages its CUDA build needs besides the lock (the lock's torch line is dropped).
TORCH_DEPS='^(torch|filelock|fsspec|Jinja2|MarkupSafe|mpmath|networkx|sympy|typing_extensions|numpy)=='
KEY="${PY_TAG}-torch${TORCH_VERSION}"
if [ "$USE_CUDA" = 1 ]; then
  case "$PY_TAG" in
    cp311|cp312) ;;
    *) die "the CUDA lock (requirements/lock-cuda.txt) has wheels for Python 3.11 and 3.12 only, not $PY_TAG; set PYTHON=/path/to/python3.11 or LAGS_CUDA=0" ;;
  esac
  TORCH_CUDA="$(sed -n 's/^# torch-cuda: *\([0-9.]*\).*/\1/p' requirements/lock-cuda.txt)"
  [ -n "$TORCH_CUDA" ] || die "requirements/lock-cuda.txt lacks its '# torch-cuda: X.Y' line"
  if [ -z "${CUDA_HOME:-}" ] && command -v nvcc >/dev/null 2>&1; then
    CUDA_HOME="$(dirname "$(dirname "$(command -v nvcc)")")"
  fi
  NVCC="${CUDA_HOME:+$CUDA_HOME/bin/nvcc}"
  if [ -n "$NVCC" ] && [ -x "$NVCC" ]; then
    NVCC_VERSION="$("$NVCC" --version | sed -n 's/.*release \([0-9.]*\).*/\1/p')"
    [ "${NVCC_VERSION%%.*}" = "${TORCH_CUDA%%.*}" ] \
      || die "nvcc at $NVCC is CUDA $NVCC_VERSION but the pinned torch is built for CUDA $TORCH_CUDA: torch refuses to build extensions across CUDA major versions; point CUDA_HOME at a CUDA ${TORCH_CUDA%%.*}.x toolkit"
    if [ -z "${TORCH_CUDA_ARCH_LIST:-}" ]; then
      TORCH_CUDA_ARCH_LIST="$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | sort -u | paste -sd ';' - || true)"
      [ -n "$TORCH_CUDA_ARCH_LIST" ] \
        || die "no GPU visible to tell the architecture to build mmcv's CUDA ops for; set TORCH_CUDA_ARCH_LIST (e.g. \"9.0\" for an H100)"
    fi
    MMCV_OPS="sm$(printf '%s' "$TORCH_CUDA_ARCH_LIST" | tr -d '.' | tr -c 'A-Za-z0-9' '-')"
    export CUDA_HOME TORCH_CUDA_ARCH_LIST
    say "CUDA build: torch ${TORCH_VERSION} (CUDA ${TORCH_CUDA}), mmcv ops for ${TORCH_CUDA_ARCH_LIST} with nvcc ${NVCC_VERSION} ($NVCC)"
  else
    MMCV_OPS=cpuops
    say "CUDA build without nvcc: torch ${TORCH_VERSION} (CUDA ${TORCH_CUDA}) runs on the GPU, but mmcv ${MMCV_VERSION}'s ops are built for the CPU only."
    say "  still works on the GPU: the whole model and lags.ops (splatting, flex/sliding-window attention, LSS pooling); mmcv's deformable attention takes its PyTorch path (lags.ops.msda, slower)."
    say "  for mmcv's CUDA kernels: install a CUDA ${TORCH_CUDA%%.*}.x toolkit (nvcc), set CUDA_HOME, delete nothing, and run 'make env' again."
  fi
  KEY="${KEY}-cu${TORCH_CUDA/./}-${MMCV_OPS}"
fi
WHEEL_DIR="$CACHE_DIR/wheels/$KEY"
STAMP="$VENV/.lags-env-stamp"
FINGERPRINT="$(cat requirements/lock.txt requirements/lock-cuda.txt requirements/mmcv.txt setup.py tools/setup_env.sh | sha256sum | cut -d' ' -f1)-$KEY"
# Installs torch (CPU: from the lock; CUDA: lock-cuda.txt, hash-checked) into the venv folder $1.
install_torch() {
  local venv="$1"
  if [ "$USE_CUDA" = 1 ]; then
    grep -E "$TORCH_DEPS" requirements/lock.txt | grep -v '^torch==' >"$venv/torch-deps.txt"
    "$venv/bin/python" -m pip install -q --no-deps -r "$venv/torch-deps.txt" \
      && "$venv/bin/python" -m pip install -q --no-deps --require-hashes -r requirements/lock-cuda.txt
  else
    grep -E "$TORCH_DEPS" requirements/lock.txt >"$venv/torch-deps.txt"
    "$venv/bin/python" -m pip install -q --no-deps -r "$venv/torch-deps.txt"
  fi
}

# --- fast path: nothing changed ----------------------------------------------------------
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$FINGERPRINT" ] \
   && "$VENV/bin/python" -c "import lags, mmcv.ops, torch; assert (torch.version.cuda is not None) == ($USE_CUDA == 1)" >/dev/null 2>&1; then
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
  install_torch "$BUILD_VENV" \
    || die "could not install torch ${TORCH_VERSION} into the mmcv build environment"
  # CUDA ops where nvcc exists; else CPU ops, with the GPU hidden (mmcv's setup.py would otherwise
  # pick the CUDA extension whenever torch sees a GPU).
  BUILD_ENV=(MMCV_WITH_OPS=1 MAX_JOBS="${MAX_JOBS:-$(nproc)}")
  case "$KEY" in
    *-cpuops) BUILD_ENV+=(FORCE_CUDA=0 CUDA_VISIBLE_DEVICES=) ;;
    *-cu*) BUILD_ENV+=(FORCE_CUDA=1) ;;
  esac
  if ! env "${BUILD_ENV[@]}" "$BUILD_VENV/bin/python" -m pip wheel --no-deps --no-build-isolation \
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
if [ "$USE_CUDA" = 1 ]; then
  say "installing the pinned stack (requirements/lock.txt with the CUDA torch of requirements/lock-cuda.txt)"
  grep -v '^torch==' requirements/lock.txt >"$VENV/.lock-without-torch.txt"
  "${PIP[@]}" -r "$VENV/.lock-without-torch.txt" || die "installing requirements/lock.txt failed (see pip's message above)"
  "${PIP[@]}" --require-hashes -r requirements/lock-cuda.txt \
    || die "installing requirements/lock-cuda.txt failed (see pip's message above; the CUDA wheels are about 3 GB)"
else
  say "installing the pinned stack (requirements/lock.txt)"
  "${PIP[@]}" -r requirements/lock.txt || die "installing requirements/lock.txt failed (see pip's message above)"
fi
"${PIP[@]}" "$MMCV_WHEEL" || die "installing $MMCV_WHEEL failed; delete it and run 'make env' to rebuild"
say "installing lags (editable)"
"${PIP[@]}" --no-build-isolation -e . || die "the editable install of this project failed"

"$VENV/bin/python" - <<'PY' || die "the environment was installed but does not import; see the traceback above"
import mmcv, mmcv.ops, mmdet, mmdet3d, mmengine, torch
import mmdet3d.models, mmdet3d.datasets, mmdet3d.structures  # noqa: F401
import lags
cuda = f' (CUDA {torch.version.cuda}, GPU visible: {torch.cuda.is_available()})' if torch.version.cuda else ''
print(f'[make env] torch {torch.__version__}{cuda}, mmengine {mmengine.__version__}, mmcv {mmcv.__version__} (ops), '
      f'mmdet {mmdet.__version__}, mmdet3d {mmdet3d.__version__}, lags {lags.__version__}')
PY
say "building the fused CPU kernels of lags.ops (once per source change, cached in ~/.cache/torch_extensions)"
"$VENV/bin/python" -c 'from lags.ops.cpu_kernels import load_splat_kernel; load_splat_kernel(required=True)' \
  || die "building the fused CPU splat kernel failed (needs g++ and ninja; see above); LAGS_SPLAT_BACKEND=torch runs without it"
echo "$FINGERPRINT" > "$STAMP"
say "ready: source $VENV/bin/activate"
