#!/usr/bin/env bash
# Copy the op tests out of the source tree into DEST, so that only an installed fourdrvo_ops can be
# imported there: tests/ops/ (every op's suite and its shared base class) and the top-level tests
# that import fourdrvo_ops but not the application, with their helpers and a pytest.ini.
# Used by tools/test_wheel.sh and tools/cross_torch_check.sh.
#   tools/copy_op_tests.sh DEST
set -euo pipefail
dest=${1:?usage: tools/copy_op_tests.sh DEST}
cd "$(dirname "$0")/.."
mkdir -p "$dest"
cp tests/conftest.py tests/helpers.py "$dest/"
cp -r tests/ops "$dest/ops"
find "$dest/ops" -name __pycache__ -prune -exec rm -rf {} +
for f in tests/test_*.py; do
  [ "$f" = tests/test_packaging.py ] && continue  # tests the source tree itself
  if grep -qE '^(from|import) fourdrvo_ops' "$f" && ! grep -qE '^(from|import) fourdrvo([. ]|$)' "$f"; then
    cp "$f" "$dest/"
  fi
done
printf '[pytest]\nmarkers =\n    cuda: needs a CUDA device\n    slow: longer tests\n' > "$dest/pytest.ini"
echo "op tests: $(cd "$dest" && ls test_*.py ops/test_*.py | tr '\n' ' ')"
