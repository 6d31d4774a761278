#!/usr/bin/env bash
# One build, every torch: build ONE CPU wheel against the torch installed here, then install that
# same wheel into a fresh venv per torch release (TORCHES, default 2.11.0 2.12.1 2.14.1, plus the
# building torch itself) and run the op tests there against the installed package, as
# tools/test_wheel.sh does for the building torch; and compile every source against each release's
# headers (tools/check_cuda_compiles.sh with TORCH_INCLUDE): what a build on that torch, such as
# the CUDA build on a GPU machine, compiles. The venvs are made one at a time and deleted
# after use (a CUDA torch from PyPI with its nvidia-* wheels is several GB). A release that cannot
# be installed here is reported as such and counted as not checked; the script fails unless every
# release passed.
#   tools/cross_torch_check.sh [OUT_FILE]   (default docs/benchmarks/cross-torch-check.txt)
# The output file is the log of the run, written when the run ends (atomically).
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-docs/benchmarks/cross-torch-check.txt}
torches=${TORCHES:-2.11.0 2.12.1 2.14.1}
min_free_gb=${MIN_FREE_GB:-12}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
log="$tmp/log.txt"
say() { echo "$*" | tee -a "$log"; }

torch_built=$(python -c "import torch; print(torch.__version__)")
say "tools/cross_torch_check.sh on $(date -u +%Y-%m-%dT%H:%MZ), $(uname -m), $(python --version 2>&1)"
say "building one CPU wheel against torch $torch_built"
if ! FOURDRVO_CPU_ONLY=1 MAX_JOBS=${MAX_JOBS:-2} python -m pip wheel -q --no-build-isolation --no-deps \
    -w "$tmp/dist" . >>"$log" 2>&1; then
  say "FAILED: the wheel did not build"; cp "$log" "$out.tmp" && mv "$out.tmp" "$out"; exit 1
fi
wheel=$(ls "$tmp"/dist/fourdrvo-*.whl)
say "wheel: $(basename "$wheel") ($(python -c "import zipfile, sys; z = zipfile.ZipFile(sys.argv[1]); \
print(next(l for l in z.read(next(n for n in z.namelist() if n.endswith('METADATA'))).decode().splitlines() \
if l.startswith('Requires-Dist: torch')))" "$wheel"))"
tools/copy_op_tests.sh "$tmp/tests" | tee -a "$log"

declare -A result
for v in $torches $torch_built; do
  say ""
  say "=== torch $v"
  free_gb=$(df -Pk "$tmp" | awk 'NR == 2 {print int($4 / 1048576)}')
  if (( free_gb < min_free_gb )); then
    say "NOT CHECKED: only ${free_gb} GB free in $tmp (need ${min_free_gb} GB for a torch venv)"
    result[$v]="not checked (disk)"; continue
  fi
  venv="$tmp/venv-$v"
  python -m venv "$venv"
  # constraints.txt with torch pinned to v; without its setuptools pin (a build tool only: torch
  # 2.11 and 2.12 require setuptools<82, which constraints.txt's newer pin contradicts)
  grep -v -e '^torch==' -e '^setuptools==' constraints.txt > "$tmp/constraints.txt"
  echo "torch==$v" >> "$tmp/constraints.txt"
  t0=$(date +%s)
  if ! "$venv/bin/pip" install -q -c "$tmp/constraints.txt" "torch==$v" >>"$log" 2>&1; then
    say "NOT CHECKED: pip could not install torch==$v here (see the pip output above)"
    result[$v]="not checked (install)"; rm -rf "$venv"; continue
  fi
  if ! "$venv/bin/pip" install -q -c "$tmp/constraints.txt" "$wheel" pytest hypothesis >>"$log" 2>&1; then
    say "FAILED: the wheel did not install beside torch $v"
    result[$v]="FAILED (wheel install)"; rm -rf "$venv"; continue
  fi
  say "installed torch $("$venv/bin/python" -c 'import torch; print(torch.__version__)') and the wheel in $(( $(date +%s) - t0 )) s ($(du -sh "$venv" | cut -f1))"
  if (cd "$tmp" && "$venv/bin/python" -c "import fourdrvo_ops, torch; print('loaded', fourdrvo_ops.__file__, fourdrvo_ops.build_info())" \
        && cd "$tmp/tests" && "$venv/bin/python" -m pytest -q -p no:cacheprovider .) 2>&1 | tail -n 25 | tee -a "$log"; then
    result[$v]="passed"
  else
    result[$v]="FAILED (tests)"
  fi
  # The sources too must build against this release (a CUDA build compiles them against the
  # installed torch's headers): every CUDA and C++ source against torch v's headers, no GPU needed.
  inc=$("$venv/bin/python" -c "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'include'))")
  if command -v nvcc >/dev/null 2>&1; then
    if TORCH_INCLUDE="$inc" OUT_DIR="$tmp/compile-$v" tools/check_cuda_compiles.sh 2>&1 | tail -n 25 | tee -a "$log" \
        | grep -q "^CUDA compile check: all"; then
      say "the sources compile against torch $v's headers"
    else
      say "FAILED: the sources do not compile against torch $v's headers"
      result[$v]="FAILED (sources against its headers)"
    fi
  else
    say "NOT CHECKED: no nvcc here, the sources were not compiled against torch $v's headers"
    result[$v]="${result[$v]}, sources not compiled (no nvcc)"
  fi
  rm -rf "$venv"
done

say ""
say "=== summary: one wheel ($(basename "$wheel")), built against torch $torch_built"
status=0
for v in $torches $torch_built; do
  say "torch $v: ${result[$v]}"
  [ "${result[$v]}" = passed ] || status=1
done
mkdir -p "$(dirname "$out")"
cp "$log" "$out.tmp" && mv "$out.tmp" "$out"
exit $status
