#!/usr/bin/env bash
# Build a wheel exactly as documented and prove it works outside the source tree, as a user gets it:
# a fresh venv installs the wheel WITH dependency resolution (under constraints.txt, torch pinned to
# exactly the torch installed here, so it can never resolve to another build, e.g. a CUDA one), then
# the op tests run there against the installed package. Checks on the way: the wheel's version
# names the kind of build (+cpu / +cu130), its metadata allows the tested torch range of the
# stable-ABI build (setup.py's torch_pin), it is an abi3 wheel, its library is stripped (at most 3 MB
# for a CPU build), the bundled model travels inside it.
set -euo pipefail
cd "$(dirname "$0")/.."
src=$(pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
start=$(date +%s)
torch_full=$(python -c "import torch; print(torch.__version__)")

# A current in-place library (tools/ext_is_current.py: an editable install of this checkout, newer
# than every source, loading into this torch) is the same compile of the same sources with the same
# flags: seeded into setuptools' build folder with FOURDRVO_PACK_PREBUILT=1 (setup.py), the wheel build
# finds the extension up to date and packs it instead of compiling it again. FOURDRVO_WHEEL_REBUILD=1 always compiles.
# A library left in that folder by an earlier build (e.g. a per-Python-version _C.cpython-*.so from
# before the stable-ABI port) would be packed beside the new one: the folder starts without any.
build_lib=$(python -c "import sys, sysconfig; print(f'build/lib.{sysconfig.get_platform()}-{sys.implementation.cache_tag}')")
rm -f "$build_lib"/fourdrvo_ops/_C*.so
if [ "${FOURDRVO_WHEEL_REBUILD:-0}" != 1 ] && python tools/ext_is_current.py; then
  mkdir -p "$build_lib/fourdrvo_ops"
  for lib in fourdrvo_ops/_C*.so; do cp "$lib" "$build_lib/fourdrvo_ops/"; done
  echo "packing the current in-place library $(ls fourdrvo_ops/_C*.so) (FOURDRVO_WHEEL_REBUILD=1 compiles)"
  export FOURDRVO_PACK_PREBUILT=1
fi
MAX_JOBS=${MAX_JOBS:-2} python -m pip wheel -q --no-build-isolation --no-deps -w "$tmp/dist" .
wheel=$(ls "$tmp"/dist/fourdrvo-*.whl)
echo "built $(basename "$wheel") in $(( $(date +%s) - start )) s"

# the wheel's own claims: local version, torch pin, stripped library
python - "$wheel" <<'PY'
import importlib.util, re, sys, zipfile
from packaging.requirements import Requirement
wheel = sys.argv[1]
spec = importlib.util.spec_from_file_location("fourdrvo_setup", "setup.py")
setup = importlib.util.module_from_spec(spec)
spec.loader.exec_module(setup)
name = wheel.rsplit("/", 1)[-1]
assert re.match(r"fourdrvo-0\.1\.0\+(cpu|cu\d+)-cp310-abi3-", name), f"not a +cpu/+cuNNN abi3 wheel: {name}"
with zipfile.ZipFile(wheel) as z:
    meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
    requires = [l for l in z.read(meta).decode().splitlines() if l.startswith("Requires-Dist: torch")]
    assert len(requires) == 1, requires
    got = Requirement(requires[0].split(":", 1)[1].strip())
    assert got.specifier == Requirement(setup.torch_pin()).specifier, (requires, setup.torch_pin())
    (lib,) = [i for i in z.infolist() if re.match(r"fourdrvo_ops/_C.*\.so$", i.filename)]
    print(f"{name}: {requires[0]}; {lib.filename} {lib.file_size / 1e6:.2f} MB")
    if "cpu" in name:
        assert lib.file_size <= 3e6, f"{lib.filename} is {lib.file_size / 1e6:.1f} MB: not stripped?"
PY

# constraints.txt with torch pinned to the exact build that is installed here (its local part too)
grep -v '^torch==' constraints.txt > "$tmp/constraints.txt"
echo "torch==$torch_full" >> "$tmp/constraints.txt"
python -m venv "$tmp/venv"
t0=$(date +%s)
# --no-compile: no .pyc for the thousands of files of torch and the rest at install time (imports
# compile what they use); the dependency resolution under test is the same
"$tmp/venv/bin/pip" install -q --no-compile -c "$tmp/constraints.txt" "$wheel" pytest hypothesis
echo "installed the wheel with its dependencies in $(( $(date +%s) - t0 )) s"
"$tmp/venv/bin/python" -c "import torch; assert torch.__version__ == '$torch_full', torch.__version__"

# the op tests, copied out of the source tree so that only the installed package can be imported
tools/copy_op_tests.sh "$tmp/tests"
(cd "$tmp" && "$tmp/venv/bin/python" - <<'PY'
import fourdrvo_ops, torch
info = fourdrvo_ops.build_info()
assert "site-packages" in fourdrvo_ops.__file__, fourdrvo_ops.__file__
# the bundled model travels inside the wheel (fourdrvo demo needs it)
from importlib.resources import files
weights = sorted(p.name for p in (files("fourdrvo") / "assets" / "weights").iterdir())
assert any(n.endswith(".safetensors") for n in weights) and any(n.endswith(".json") for n in weights), weights
print("wheel OK:", fourdrvo_ops.__file__, info)
PY
)
(cd "$tmp/tests" && "$tmp/venv/bin/python" -m pytest -q -p no:cacheprovider -x .)
echo "tools/test_wheel.sh took $(( $(date +%s) - start )) s"
