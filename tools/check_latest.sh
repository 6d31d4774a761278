#!/usr/bin/env bash
# Drift check (not part of CI): a throw-away venv gets the NEWEST release of every dependency that
# requirements.txt allows (not the pins of constraints.txt), the package is built there from a
# copy of the tracked files, and the whole test suite runs. A new release that breaks us fails here
# before a user's fresh install meets it; then fix the code, or bound the dependency, and update
# constraints.txt.
#
#   tools/check_latest.sh              newest within requirements.txt's ranges (what users get)
#   tools/check_latest.sh --unbounded  newest ignoring the upper bounds (a preview of next majors)
#
# torch stays the one installed here (exact version, local part included, e.g. 2.13.0+cpu): the
# torch versions across the tested range are tools/cross_torch_check.sh's job, and a CPU machine
# must never pull a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
unbounded=0
case "${1:-}" in
  "") ;;
  --unbounded) unbounded=1 ;;
  *) echo "usage: tools/check_latest.sh [--unbounded]" >&2; exit 2 ;;
esac
start=$(date +%s)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
torch_full=${TORCH_VERSION:-$(python -c "import torch; print(torch.__version__)")}

mkdir "$tmp/src"
git ls-files -z | tar --null -T - -cf - | tar -xf - -C "$tmp/src"
if [ "$unbounded" = 1 ]; then  # drop every "<..." bound, keep the lower ones and the sections
  sed -E 's/,<[^,#[:space:]]+//; s/^([^#][^<]*)<[^,#[:space:]]+,/\1/' requirements.txt > "$tmp/src/requirements.txt"
fi

python -m venv "$tmp/venv"
pip="$tmp/venv/bin/pip"
"$pip" install -q --upgrade pip setuptools
"$pip" install -q "torch==$torch_full"
"$pip" install -q --upgrade --upgrade-strategy eager -r "$tmp/src/requirements.txt" "torch==$torch_full"
echo "newest versions installed:"
"$pip" freeze | grep -iE '^(numpy|opencv-python-headless|matplotlib|kiss-icp|small[-_]gicp|safetensors|tqdm|pyyaml|ninja|pytest|scipy|evo|hypothesis|setuptools|torch)==' | sed 's/^/  /'
echo "differences from constraints.txt:"
# the freeze goes through a file: the script itself is python's stdin (the here-document)
"$pip" freeze > "$tmp/freeze.txt"
python - constraints.txt "$tmp/freeze.txt" <<'PY'
import sys
norm = lambda n: n.lower().replace("_", "-")
pins = dict(norm(l.strip()).split("==", 1) for l in open(sys.argv[1]) if "==" in l and not l.startswith("#"))
for line in open(sys.argv[2]):
    if "==" in line:
        name, ver = line.strip().split("==", 1)
        if norm(name) in pins and pins[norm(name)] != ver.split("+")[0]:  # torch's "+cpu" is no drift
            print(f"  {name}: tested {pins[norm(name)]}, newest {ver}")
PY
(cd "$tmp/src" && MAX_JOBS=${MAX_JOBS:-2} "$pip" install -q --no-build-isolation --no-deps -e .)
(cd "$tmp/src" && "$tmp/venv/bin/python" -m pytest -q -p no:cacheprovider)
echo "tools/check_latest.sh took $(( $(date +%s) - start )) s"
