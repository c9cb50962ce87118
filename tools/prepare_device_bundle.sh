#!/usr/bin/env bash
# Collect what a bare GPU box lacks to run tools/device_check.sh: run on a machine WITH the package
# index (any OS/CPU: pip downloads for the target platform, it installs nothing here).
#
#   tools/prepare_device_bundle.sh [BUNDLE_DIR]      (default: .device_bundle, ignored by git)
#
# The target box has CPython ${TARGET_PY} (x86_64 Linux) with its own torch + CUDA and Triton and
# no package index. The bundle holds
#   wheels/        every package of requirements/lock.txt except torch (the box's own torch is
#                  kept), as cp${TARGET_PY/./} / py3 manylinux wheels; packages that publish only an
#                  sdist are built into (pure-Python) wheels here;
#   sdist/         mmcv ${MMCV_VERSION}'s sdist, built on the box with CUDA ops (MMCV_WITH_OPS=1
#                  FORCE_CUDA=1), and its build tools (setuptools / wheel of requirements/mmcv.txt);
#   nvcc/          the CUDA ${NVCC_CUDA} compiler as NVIDIA's pip wheels (nvcc, crt, cccl, nvvm,
#                  cudart headers): used only where the box has no nvcc of its own;
#   mmcv/          optional (PREBUILD_MMCV=1, see below): mmcv with CUDA ops prebuilt for the box;
#   requirements.txt  what device_check.sh installs with --no-index --no-deps;
#   MANIFEST.txt   file names and sizes.
#
# Environment: BOX_PRESENT, BUNDLE_LEAN, PREBUILD_MMCV (see below), TARGET_PY (default 3.12), TARGET_PLATFORM (default manylinux2014_x86_64; the
# manylinux_2_17 ... 2_35 tags, i.e. glibc <= 2.35, are accepted as well), NVCC_CUDA (default 13.0.3: cuda-toolkit's
# version whose compiler wheels are bundled; match the box's torch.version.cuda), PIP (default:
# .venv/bin/python -m pip, else python3 -m pip).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
BUNDLE="${1:-.device_bundle}"
TARGET_PY="${TARGET_PY:-3.12}"
TARGET_PLATFORM="${TARGET_PLATFORM:-manylinux2014_x86_64}"
NVCC_CUDA="${NVCC_CUDA:-13.0.3}"
MMCV_VERSION="$(sed -n 's/^mmcv==\([^ #]*\).*/\1/p' requirements/mmcv.txt)"
if [ -z "${PIP:-}" ]; then
  if [ -x .venv/bin/python ]; then PIP=".venv/bin/python -m pip"; else PIP="python3 -m pip"; fi
fi
read -r -a PIPCMD <<<"$PIP"

say() { printf '[device bundle] %s\n' "$*"; }
die() { printf '[device bundle] ERROR: %s\n' "$*" >&2; exit 1; }

# Left to the box: torch and what only the CUDA build of torch brings (its own torch is kept).
EXCLUDE='^(torch|triton|nvidia-[a-z0-9-]+|cuda-[a-z-]+)=='
mkdir -p "$BUNDLE/wheels" "$BUNDLE/sdist" "$BUNDLE/nvcc"
grep -E '^[A-Za-z0-9_.-]+==' requirements/lock.txt | sed 's/[[:space:]]*#.*//' | grep -v -E "$EXCLUDE" \
  > "$BUNDLE/requirements.txt"
# BOX_PRESENT: a file naming the packages the box already has (its `pip list --format=freeze`, or
# one name a line): those are left out, and the box's own versions are used. The device tool
# carries at most 64 MiB with the working tree, so a bundle for such a box should use this.
# BUNDLE_LEAN=1 also leaves out what `pytest -m gpu` and the benchmarks do not use: the lint tools,
# the visualisation extra (its tests skip) and the compiler wheels (for a box with nvcc).
if [ "${BUNDLE_LEAN:-0}" = 1 ]; then
  grep -v -E '^(ruff|codespell|rerun-sdk|pyarrow)==' "$BUNDLE/requirements.txt" >"$BUNDLE/requirements.tmp"
  mv "$BUNDLE/requirements.tmp" "$BUNDLE/requirements.txt"
fi
if [ -n "${BOX_PRESENT:-}" ]; then
  [ -f "$BOX_PRESENT" ] || die "BOX_PRESENT=$BOX_PRESENT is not a file"
  norm() { tr 'A-Z_.' 'a-z--'; }
  sed 's/[=<>@ ].*//' "$BOX_PRESENT" | norm | sort -u >"$BUNDLE/box-present.txt"
  while read -r req; do
    grep -q -x -F "$(printf '%s' "${req%%==*}" | norm)" "$BUNDLE/box-present.txt" || printf '%s\n' "$req"
  done <"$BUNDLE/requirements.txt" >"$BUNDLE/requirements.tmp"
  say "left out $(($(wc -l <"$BUNDLE/requirements.txt") - $(wc -l <"$BUNDLE/requirements.tmp"))) packages the box has (BOX_PRESENT)"
  mv "$BUNDLE/requirements.tmp" "$BUNDLE/requirements.txt"
fi
say "$(wc -l <"$BUNDLE/requirements.txt") packages of requirements/lock.txt (torch excluded) for CPython $TARGET_PY, $TARGET_PLATFORM"

TARGET=(--python-version "$TARGET_PY" --implementation cp --platform "$TARGET_PLATFORM"
        --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 --platform manylinux_2_31_x86_64
        --platform manylinux_2_34_x86_64 --platform manylinux_2_35_x86_64 --only-binary=:all:)
# The visualisation extra (requirements/vis.txt) is left out, not fatal, where it has no wheel.
OPTIONAL='^(rerun-sdk|pyarrow)=='

# One package at a time, so that a package without a wheel for the target is named and built here.
missing=()
while read -r req; do
  if ! "${PIPCMD[@]}" download -q --no-deps "${TARGET[@]}" -d "$BUNDLE/wheels" "$req" >/dev/null 2>&1; then
    missing+=("$req")
  fi
done <"$BUNDLE/requirements.txt"
for req in ${missing[@]+"${missing[@]}"}; do
  if grep -q -E "$OPTIONAL" <<<"$req"; then
    say "WARNING: no wheel of the optional $req for the target: left out (its tests skip)"
    grep -v -x -F "$req" "$BUNDLE/requirements.txt" >"$BUNDLE/requirements.tmp" && mv "$BUNDLE/requirements.tmp" "$BUNDLE/requirements.txt"
    continue
  fi
  # No wheel for the target: a pure-Python sdist builds into a py3-none-any wheel on any machine.
  say "no cp${TARGET_PY/./} wheel for $req: building it from its sdist"
  "${PIPCMD[@]}" wheel -q --no-deps --no-binary=:all: -w "$BUNDLE/wheels" "$req" \
    || die "neither a wheel for CPython $TARGET_PY nor a buildable sdist was found for $req"
  built="$(ls "$BUNDLE/wheels" | grep -i -E "^${req%%==*}-" | head -n 1 || true)"
  case "$built" in
    *-none-any.whl) ;;
    *) die "$req built into '$built', which is not a pure-Python wheel: it would not install on the box" ;;
  esac
done

say "mmcv $MMCV_VERSION sdist and its build tools"
# pip prepares the metadata (runs setup.py egg_info): without build isolation, as make env does.
MMCV_WITH_OPS=1 "${PIPCMD[@]}" download -q --no-deps --no-binary=:all: --no-build-isolation -d "$BUNDLE/sdist" \
  "mmcv==$MMCV_VERSION" \
  || die "could not download the mmcv $MMCV_VERSION sdist"
grep -E '^(setuptools|wheel)==' requirements/mmcv.txt >"$BUNDLE/sdist/build-requirements.txt"
"${PIPCMD[@]}" download -q --no-deps "${TARGET[@]}" -d "$BUNDLE/sdist" -r "$BUNDLE/sdist/build-requirements.txt" \
  || die "could not download mmcv's build tools (requirements/mmcv.txt)"

say "CUDA $NVCC_CUDA compiler wheels (used only where the box lacks nvcc)"
if [ "${BUNDLE_LEAN:-0}" = 1 ]; then
  say "  left out (BUNDLE_LEAN=1): the box must have its own nvcc"
elif ! "${PIPCMD[@]}" download -q "${TARGET[@]}" -d "$BUNDLE/nvcc" "cuda-toolkit[nvcc,cudart,crt,nvvm,cccl]==$NVCC_CUDA" >/dev/null 2>&1; then
  say "WARNING: no CUDA $NVCC_CUDA compiler wheels: mmcv builds on the box only if it has nvcc"
fi

# --- optional: mmcv prebuilt for the box (its ~300 sources do not build within the box's budget) -
# PREBUILD_MMCV=1 builds mmcv with CUDA ops here, against the box's torch (BOX_TORCH, default
# 2.11.0: PyPI's build of it is for CUDA 13.0) on CPython $TARGET_PY, for TORCH_CUDA_ARCH_LIST
# (default 9.0: H100/H200), with this machine's nvcc (CUDA_HOME or PATH; the CUDA major must be
# torch's). It needs that interpreter here (PYTHON_TARGET, default python$TARGET_PY), about 5 GB
# of disk for torch's CUDA wheels, and about an hour on 2 cores (MAX_JOBS: default nproc).
# device_check.sh takes it from $BUNDLE/mmcv/ when its ops import with the box's torch.
if [ "${PREBUILD_MMCV:-0}" = 1 ]; then
  BOX_TORCH="${BOX_TORCH:-2.11.0}"
  PYTHON_TARGET="${PYTHON_TARGET:-python$TARGET_PY}"
  command -v "$PYTHON_TARGET" >/dev/null 2>&1 || die "PREBUILD_MMCV=1 needs Python $TARGET_PY here (set PYTHON_TARGET)"
  if [ -z "${CUDA_HOME:-}" ] && command -v nvcc >/dev/null 2>&1; then CUDA_HOME="$(dirname "$(dirname "$(command -v nvcc)")")"; fi
  [ -n "${CUDA_HOME:-}" ] && [ -x "$CUDA_HOME/bin/nvcc" ] || die "PREBUILD_MMCV=1 needs nvcc (a CUDA 13 toolkit; set CUDA_HOME)"
  PREBUILD="$(mktemp -d "${TMPDIR:-/tmp}/lags-mmcv-prebuild.XXXXXX")"
  say "prebuilding mmcv $MMCV_VERSION for torch $BOX_TORCH, CPython $TARGET_PY, arch ${TORCH_CUDA_ARCH_LIST:-9.0} (log: $PREBUILD/build.log)"
  "$PYTHON_TARGET" -m venv "$PREBUILD/venv"
  # torch with its own CUDA runtime wheels: they bring the headers (cusparse.h, cublas_v2.h, ...)
  # that torch's CUDA headers include and that a minimal toolkit may lack.
  "$PREBUILD/venv/bin/python" -m pip install -q --only-binary=:all: "torch==$BOX_TORCH" \
    || die "could not install torch $BOX_TORCH for the mmcv prebuild"
  "$PREBUILD/venv/bin/python" -m pip install -q --no-deps "$BUNDLE"/sdist/setuptools-*.whl "$BUNDLE"/sdist/wheel-*.whl \
    "$BUNDLE"/wheels/ninja-*.whl || die "could not install mmcv's build tools for the prebuild"
  NV_INCLUDE="$("$PREBUILD/venv/bin/python" -c 'import glob, os, sysconfig; print(":".join(sorted(glob.glob(os.path.join(sysconfig.get_paths()["purelib"], "nvidia", "*", "include")))))')"
  mkdir -p "$BUNDLE/mmcv"
  rc=0
  env MMCV_WITH_OPS=1 FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}" MAX_JOBS="${MAX_JOBS:-$(nproc)}" \
       CUDA_HOME="$CUDA_HOME" PATH="$CUDA_HOME/bin:$PATH" CPATH="$NV_INCLUDE${CPATH:+:$CPATH}" \
       timeout "${PREBUILD_TIMEOUT_S:-10800}" "$PREBUILD/venv/bin/python" -m pip wheel -v --no-deps --no-build-isolation \
       -w "$BUNDLE/mmcv" "$BUNDLE"/sdist/mmcv-*.tar.gz >"$PREBUILD/build.log" 2>&1 || rc=$?
  if [ "$rc" != 0 ]; then
    tail -n 30 "$PREBUILD/build.log" >&2
    [ "$rc" != 124 ] || say "the prebuild ran past PREBUILD_TIMEOUT_S=${PREBUILD_TIMEOUT_S:-10800}s"
    die "the mmcv prebuild failed (rc $rc, log: $PREBUILD/build.log); the bundle works without it (the box then builds mmcv itself)"
  fi
  say "prebuilt $(ls "$BUNDLE"/mmcv/)"
  rm -rf "$PREBUILD"
fi

( cd "$BUNDLE" && find . -type f -name '*.*' ! -name MANIFEST.txt -printf '%s\t%p\n' | sort -k2 >MANIFEST.txt )
say "done: $BUNDLE ($(du -sh "$BUNDLE" | cut -f1), $(ls "$BUNDLE/wheels" | wc -l) wheels); copy it with the working tree to the GPU box and run tools/device_check.sh OUTDIR"
