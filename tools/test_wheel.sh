#!/usr/bin/env bash
# Build a wheel exactly as documented and prove it works outside the source tree: a fresh venv gets
# torch (the same version) and the wheel, then imports the ops and runs them.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
torch_version=$(python -c "import torch; print(torch.__version__.split('+')[0])")
MAX_JOBS=${MAX_JOBS:-2} python -m pip wheel -q --no-build-isolation --no-deps -w "$tmp/dist" .
python -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install -q "torch==$torch_version" numpy
"$tmp/venv/bin/pip" install -q --no-deps "$tmp"/dist/*.whl
(cd "$tmp" && "$tmp/venv/bin/python" - <<'PY'
import torch, fourdrvo_ops
info = fourdrvo_ops.build_info()
assert info["torch_built"] == torch.__version__, info
p = torch.randn(2, 100, 3)
assert fourdrvo_ops.furthest_point_sample(p, 5).shape == (2, 5)
assert fourdrvo_ops.knn(p, p, 4)[1].shape == (2, 100, 4)
# the bundled model travels inside the wheel (fourdrvo demo needs it)
from fourdrvo.cli.demo import BUNDLED
assert BUNDLED.is_file() and BUNDLED.with_suffix(".json").is_file() and "site-packages" in str(BUNDLED), BUNDLED
print("wheel OK:", fourdrvo_ops.__file__, info)
PY
)
