#!/usr/bin/env bash
# The GPU check, on a bare GPU box without a package index, within a fixed time budget:
#
#   tools/device_check.sh OUTDIR [BUNDLE_DIR]        (bundle: tools/prepare_device_bundle.sh,
#                                                     default .device_bundle)
#
# The box brings CPython with its own CUDA torch and Triton. This script
#   1. makes a venv on top of that Python (--system-site-packages: the box's torch is used) and
#      installs the bundle's wheels (--no-index --no-deps);
#   2. builds mmcv with CUDA ops from the bundled sdist IN THE BACKGROUND (FORCE_CUDA=1, the GPU's
#      architecture; nvcc from the box or from the bundle's compiler wheels; CPU ops if that fails),
#      unless the bundle holds an mmcv wheel prebuilt for the box's torch (PREBUILD_MMCV=1). mmcv
#      has ~300 C++/CUDA sources: a build may not fit the budget even on 16 cores, then the
#      mmcv-dependent steps are recorded as skipped;
#   3. meanwhile runs what needs no mmcv (lags.ops alone, through an import shim that skips the
#      package's registrations): `pytest -m gpu tests/ops`, tools/benchmark_splat.py --device cuda at
#      the paper size (C = 256) and the S2GO size (9k Gaussians, 640k voxels, 18 channels);
#   4. with mmcv installed: `pytest -m gpu` over the whole suite and tools/benchmark.py on the V99
#      paper config in bf16 (per-stage latency, peak memory; then one training step's memory).
# Every step has a `timeout` cut to what is left of the budget, and the summary is rewritten after
# every step, so a run that is killed still leaves its partial results:
#   OUTDIR/device_check.json, OUTDIR/device_check.md, OUTDIR/logs/<step>.log
#
# Environment: PYTHON (the box's interpreter, default python3), LAGS_CHECK_BUDGET_S (default 540),
# LAGS_CHECK_WORK (scratch folder for the venvs and the build, default: a new /tmp folder),
# BENCH_CONFIG (default: the V99 nuScenes stage-1 paper config), MAX_JOBS (default: nproc).
set -uo pipefail

[ $# -ge 1 ] || { echo "usage: $0 OUTDIR [BUNDLE_DIR]" >&2; exit 2; }
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
mkdir -p "$1/logs" || exit 2
OUT="$(cd "$1" && pwd)"
LOGS="$OUT/logs"
BUNDLE="$(cd "${2:-.device_bundle}" 2>/dev/null && pwd)" || { echo "no bundle at ${2:-.device_bundle}: run tools/prepare_device_bundle.sh where the package index is reachable" >&2; exit 2; }
PYTHON="${PYTHON:-python3}"
BUDGET_S="${LAGS_CHECK_BUDGET_S:-540}"
RESERVE_S=15   # kept for the last summary
JOBS="${MAX_JOBS:-$(nproc)}"
BENCH_CONFIG="${BENCH_CONFIG:-configs/lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py}"
WORK="${LAGS_CHECK_WORK:-$(mktemp -d /tmp/lags-device-check.XXXXXX)}"
mkdir -p "$WORK"
VENV="$WORK/venv"
STEPS="$OUT/steps.tsv"
START=$SECONDS
DEADLINE=$((START + BUDGET_S))
printf 'step\trc\tseconds\tlimit\tnote\n' >"$STEPS"

say() { printf '[device check %4ds] %s\n' "$((SECONDS - START))" "$*"; }

summarize() {
  "$PYTHON" - "$OUT" <<'PY' || true
import json, os, sys
out = sys.argv[1]
rows = []
with open(os.path.join(out, 'steps.tsv')) as f:
    next(f)
    for line in f:
        name, rc, secs, limit, note = (line.rstrip('\n').split('\t') + [''] * 5)[:5]
        log = os.path.join(out, 'logs', f'{name}.log')
        tail = ''
        if os.path.exists(log):
            with open(log, errors='replace') as g:
                tail = ''.join(g.readlines()[-60:])
        status = 'ok' if rc == '0' else ('timeout' if rc in ('124', '137') else ('skipped' if rc == 'skip' else 'failed'))
        rows.append(dict(step=name, status=status, rc=rc, seconds=float(secs or 0), limit_s=limit, note=note, log_tail=tail))
env = {}
if os.path.exists(os.path.join(out, 'env.json')):
    with open(os.path.join(out, 'env.json')) as f:
        env = json.load(f)
with open(os.path.join(out, 'device_check.json'), 'w') as f:
    json.dump(dict(environment=env, steps=rows), f, indent=1)
md = ['# LaGS device check', '']
md += [f'- {k}: {v}' for k, v in env.items()] + ['']
md += ['| step | status | seconds | limit (s) | note |', '| --- | --- | ---: | ---: | --- |']
md += [f"| {r['step']} | {r['status']} (rc {r['rc']}) | {r['seconds']:.0f} | {r['limit_s']} | {r['note']} |" for r in rows]
for r in rows:
    if r['step'].startswith(('bench', 'pytest')) and r['log_tail']:
        md += ['', f"## {r['step']} ({r['status']})", '', '```', r['log_tail'].rstrip()[-6000:], '```']
with open(os.path.join(out, 'device_check.md'), 'w') as f:
    f.write('\n'.join(md) + '\n')
PY
}

record() {  # record NAME RC SECONDS LIMIT NOTE
  printf '%s\t%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$4" "${5:-}" >>"$STEPS"
  summarize
}

# step NAME LIMIT_S CMD...: runs CMD under `timeout`, cut to what is left of the budget.
step() {
  local name="$1" limit="$2" left t0 rc
  shift 2
  left=$((DEADLINE - SECONDS - RESERVE_S))
  [ "$limit" -le "$left" ] || limit="$left"
  if [ "$limit" -lt 10 ]; then
    say "$name: skipped (budget spent)"
    record "$name" skip 0 0 'budget spent'
    return 1
  fi
  say "$name (at most ${limit}s)"
  t0=$SECONDS
  if declare -F "$1" >/dev/null; then  # a function of this script: run by a child bash
    timeout -k 10 "$limit" bash -c '"$@"' _ "$@" >"$LOGS/$name.log" 2>&1
  else
    timeout -k 10 "$limit" "$@" >"$LOGS/$name.log" 2>&1
  fi
  rc=$?
  say "$name: rc $rc after $((SECONDS - t0))s"
  record "$name" "$rc" "$((SECONDS - t0))" "$limit"
  return "$rc"
}

# --- 0. what the box has -------------------------------------------------------------------
"$PYTHON" - "$OUT/env.json" <<'PY' >"$LOGS/env.log" 2>&1
import json, platform, shutil, subprocess, sys
info = {'python': platform.python_version(), 'cores': __import__('os').cpu_count()}
try:
    import torch
    info.update(torch=torch.__version__, torch_cuda=torch.version.cuda, cuda_available=torch.cuda.is_available())
    if torch.cuda.is_available():
        info.update(gpu=torch.cuda.get_device_name(0), capability='.'.join(map(str, torch.cuda.get_device_capability(0))))
except Exception as exc:  # recorded, the steps below then fail with their own messages
    info['torch_error'] = repr(exc)
try:
    import triton
    info['triton'] = triton.__version__
except Exception as exc:
    info['triton_error'] = repr(exc)
info['nvcc'] = shutil.which('nvcc') or 'none on PATH'
with open(sys.argv[1], 'w') as f:
    json.dump(info, f, indent=1)
print(json.dumps(info, indent=1))
PY
record env $? 0 0 "$(tr -d '\n' <"$LOGS/env.log" | cut -c1-300)"
ARCH="$("$PYTHON" -c 'import torch; print("%d.%d" % torch.cuda.get_device_capability(0))' 2>/dev/null || true)"

# --- 1. the venv -----------------------------------------------------------------------------
# A venv that also sees the box's packages (its torch, Triton): a .pth file lists the site folders
# of $PYTHON itself, which --system-site-packages would miss where $PYTHON is a venv or conda env.
# Those folders come after the venv's own, so the bundle's pinned versions win.
make_venv() {
  "$PYTHON" -m venv "$1" || return 1
  local site
  site="$("$1/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" || return 1
  "$PYTHON" -c 'import site, sys; print("\n".join(p for p in (*site.getsitepackages(), site.getusersitepackages()) if p))' \
    >"$site/_device_box_site.pth"
}
install_bundle() {
  make_venv "$VENV" \
    && "$VENV/bin/python" -m pip install -q --no-index --no-deps --find-links "$BUNDLE/wheels" \
         -r "$BUNDLE/requirements.txt" \
    && "$VENV/bin/python" -c 'import torch, mmengine, numpy; print("venv torch", torch.__version__, torch.version.cuda)'
}
export -f make_venv install_bundle
export PYTHON VENV BUNDLE
step venv 150 install_bundle || say "the venv is incomplete: the steps below will say what is missing"
PY="$VENV/bin/python"

# --- 2. mmcv with CUDA ops, in the background -------------------------------------------------
find_cuda_home() {  # the box's toolkit, else the bundle's compiler wheels unpacked into $WORK/cuda
  local nvcc
  nvcc="$(command -v nvcc || true)"
  [ -n "$nvcc" ] || { [ -n "${CUDA_HOME:-}" ] && [ -x "$CUDA_HOME/bin/nvcc" ] && nvcc="$CUDA_HOME/bin/nvcc"; }
  [ -n "$nvcc" ] || { [ -x /usr/local/cuda/bin/nvcc ] && nvcc=/usr/local/cuda/bin/nvcc; }
  if [ -n "$nvcc" ]; then dirname "$(dirname "$nvcc")"; return 0; fi
  ls "$BUNDLE"/nvcc/*.whl >/dev/null 2>&1 || return 1
  "$PY" -m pip install -q --no-index --no-deps --target "$WORK/cuda" "$BUNDLE"/nvcc/*.whl >&2 || return 1
  local home
  home="$(dirname "$(dirname "$(find "$WORK/cuda" -path '*/bin/nvcc' | head -n 1)")")"
  [ -x "$home/bin/nvcc" ] || return 1
  # The wheels ship versioned libraries only; the linker wants the plain names, torch lib64.
  for lib in "$home"/lib/lib*.so.*; do
    [ -e "$lib" ] && [ ! -e "${lib%%.so.*}.so" ] && ln -s "$(basename "$lib")" "${lib%%.so.*}.so"
  done
  [ -e "$home/lib64" ] || ln -s lib "$home/lib64"
  echo "$home"
}

build_mmcv() {
  local sdist status=failed home inc whl
  mkdir -p "$WORK/mmcv-wheel"
  # A wheel prebuilt for this box's torch (prepare_device_bundle.sh with PREBUILD_MMCV=1) saves
  # the build; it is used only if its ops import with the box's torch and were built with CUDA.
  for whl in "$BUNDLE"/mmcv/mmcv-*-cp3*.whl; do
    [ -e "$whl" ] || continue
    if make_venv "$WORK/probe" && "$WORK/probe/bin/python" -m pip install -q --no-index --no-deps "$whl" \
       && "$WORK/probe/bin/python" -c 'import sys, mmcv.ops; sys.exit(mmcv.ops.get_compiling_cuda_version() == "not available")'; then
      echo "using the prebuilt $(basename "$whl")"
      cp "$whl" "$WORK/mmcv-wheel/" && echo prebuilt >"$WORK/mmcv.status" && return 0
    fi
    echo "the prebuilt $(basename "$whl") does not fit this box's torch: building mmcv"
  done
  sdist="$(ls "$BUNDLE"/sdist/mmcv-*.tar.gz | head -n 1)"
  make_venv "$WORK/build" \
    && "$WORK/build/bin/python" -m pip install -q --no-index --no-deps --find-links "$BUNDLE/sdist" \
         --find-links "$BUNDLE/wheels" -r "$BUNDLE/sdist/build-requirements.txt" ninja || return 1
  mkdir -p "$WORK/mmcv-wheel"
  if home="$(find_cuda_home)"; then
    # Headers of the CUDA libraries torch's own wheels brought (cublas, cusparse, ...).
    inc="$("$PYTHON" -c 'import glob, os, sys; print(":".join(sorted({d for p in sys.path for d in glob.glob(os.path.join(p, "nvidia", "*", "include"))})))' 2>/dev/null || true)"
    echo "building mmcv with CUDA ops: CUDA_HOME=$home, arch ${ARCH:-?}, $JOBS jobs"
    if env MMCV_WITH_OPS=1 FORCE_CUDA=1 MAX_JOBS="$JOBS" CUDA_HOME="$home" PATH="$home/bin:$PATH" \
         TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-$ARCH}" CPATH="$home/include${inc:+:$inc}${CPATH:+:$CPATH}" \
         "$WORK/build/bin/python" -m pip wheel -v --no-index --no-deps --no-build-isolation -w "$WORK/mmcv-wheel" "$sdist" \
       && ls "$WORK"/mmcv-wheel/mmcv-*-cp3*.whl >/dev/null 2>&1; then  # a py3-none-any wheel has no ops
      status=cuda
    fi
  else
    echo "no nvcc on the box and none usable in the bundle"
  fi
  if [ "$status" != cuda ]; then
    echo "building mmcv with CPU ops only (its deformable attention then falls back on the GPU)"
    rm -f "$WORK"/mmcv-wheel/*.whl
    env MMCV_WITH_OPS=1 FORCE_CUDA=0 CUDA_VISIBLE_DEVICES= MAX_JOBS="$JOBS" \
      "$WORK/build/bin/python" -m pip wheel --no-index --no-deps --no-build-isolation -w "$WORK/mmcv-wheel" "$sdist" \
      && ls "$WORK"/mmcv-wheel/mmcv-*-cp3*.whl >/dev/null 2>&1 && status=cpuops
  fi
  echo "$status" >"$WORK/mmcv.status"
  [ "$status" != failed ]
}
MMCV_LIMIT=$((DEADLINE - SECONDS - 150))   # leaves time for the mmcv-dependent steps
[ "$MMCV_LIMIT" -ge 30 ] || MMCV_LIMIT=30
say "mmcv build in the background (at most ${MMCV_LIMIT}s, log: logs/mmcv_build.log)"
MMCV_T0=$SECONDS
( export -f make_venv find_cuda_home build_mmcv; export BUNDLE WORK PY PYTHON ARCH JOBS
  timeout -k 10 "$MMCV_LIMIT" bash -c build_mmcv ) >"$LOGS/mmcv_build.log" 2>&1 &
MMCV_PID=$!

# --- 3. the ops alone (no mmcv): a `lags` package object without its registrations ------------
SHIM="$WORK/ops-only"
mkdir -p "$SHIM"
cat >"$SHIM/sitecustomize.py" <<PY
# device_check.sh: 'import lags.ops' without lags/__init__ (which needs mmcv, still being built).
import sys, types
_pkg = types.ModuleType('lags')
_pkg.__path__ = ['$ROOT/projects/LaGS/lags']
_pkg.__version__ = 'ops-only'
sys.modules['lags'] = _pkg
PY
OPS_ENV=(env PYTHONPATH="$SHIM:$ROOT")
# Test modules that import more of lags than its ops fail to collect here; they run in step 4.
step pytest_ops 150 "${OPS_ENV[@]}" "$PY" -m pytest -m gpu tests/ops -q -p no:cacheprovider \
  --continue-on-collection-errors --junitxml="$OUT/pytest_ops.xml"
step bench_splat_paper 150 "${OPS_ENV[@]}" "$PY" tools/benchmark_splat.py --device cuda --channels 256 --skip-scaling
step bench_splat_s2go 120 "${OPS_ENV[@]}" "$PY" tools/benchmark_splat.py --device cuda --channels 18 \
  --fine 8192 --coarse 808 --skip-scaling --skip-wsa

# --- 4. with mmcv ------------------------------------------------------------------------------
say "waiting for the mmcv build"
wait "$MMCV_PID"
MMCV_RC=$?
MMCV_STATUS="$(cat "$WORK/mmcv.status" 2>/dev/null || echo "not finished")"
record mmcv_build "$MMCV_RC" "$((SECONDS - MMCV_T0))" "$MMCV_LIMIT" "mmcv ops: $MMCV_STATUS"
install_mmcv() {
  "$PY" -m pip install -q --no-index --no-deps "$WORK"/mmcv-wheel/mmcv-*-cp3*.whl \
    && "$PY" -c 'import mmcv.ops; print("mmcv", mmcv.__version__, "ops compiled for CUDA", mmcv.ops.get_compiling_cuda_version())'
}
export -f install_mmcv
export PY WORK
if [ "$MMCV_STATUS" = cuda ] || [ "$MMCV_STATUS" = cpuops ] || [ "$MMCV_STATUS" = prebuilt ] \
   && step mmcv_install 60 install_mmcv; then
  FULL_ENV=(env PYTHONPATH="$ROOT/projects/LaGS:$ROOT")
  step pytest_gpu 150 "${FULL_ENV[@]}" "$PY" -m pytest -m gpu tests -q -p no:cacheprovider \
    --junitxml="$OUT/pytest_gpu.xml"
  step bench_model_bf16 120 "${FULL_ENV[@]}" "$PY" tools/benchmark.py "$BENCH_CONFIG" --device cuda --dtype bf16 \
    --iters 3 --warmup 1
  step bench_model_bf16_train 120 "${FULL_ENV[@]}" "$PY" tools/benchmark.py "$BENCH_CONFIG" --device cuda \
    --dtype bf16 --iters 2 --warmup 1 --backward
else
  for name in pytest_gpu bench_model_bf16 bench_model_bf16_train; do
    record "$name" skip 0 0 "no mmcv wheel (build: $MMCV_STATUS, see logs/mmcv_build.log)"
  done
fi
summarize
say "done in $((SECONDS - START))s: $OUT/device_check.md"
