#!/usr/bin/env bash
# The C++ headers of one torch release, without installing it: downloads that release's wheel for
# this platform (no dependencies) into DIR, unpacks only torch/include and prints its path. For
# tools/check_cuda_compiles.sh's TORCH_INCLUDE, to compile the sources against the oldest torch
# they support (the GPU machines build against torch 2.11).
#   tools/torch_headers.sh VERSION DIR        e.g. tools/torch_headers.sh 2.11.0 /tmp/torch-2.11
set -euo pipefail
if [ $# -ne 2 ]; then echo "usage: tools/torch_headers.sh VERSION DIR" >&2; exit 2; fi
version=$1 dir=$2
mkdir -p "$dir"
if ! ls "$dir"/torch-"$version"-*.whl > /dev/null 2>&1; then
  python -m pip download -q --no-deps --only-binary=:all: "torch==$version" -d "$dir" >&2
fi
wheel=$(ls "$dir"/torch-"$version"-*.whl | head -n 1)
rm -rf "$dir/unpacked"
python - "$wheel" "$dir/unpacked" <<'PY'
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    z.extractall(sys.argv[2], [n for n in z.namelist() if n.startswith("torch/include/")])
PY
test -d "$dir/unpacked/torch/include/torch/csrc/stable" || { echo "no torch/include/torch/csrc/stable in $wheel" >&2; exit 1; }
echo "$dir/unpacked/torch/include"
