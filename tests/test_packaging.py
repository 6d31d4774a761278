"""Packaging: the wheel's torch pin and local version (setup.py), the mismatch sentence of
fourdrvo_ops._loader, the dependency files, and the README's references and drop-in example."""
import importlib.util
import os
import re
import subprocess
import sys
import tomllib

import pytest
import torch
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

from fourdrvo_ops import _loader

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _setup_module():
    spec = importlib.util.spec_from_file_location("fourdrvo_setup", os.path.join(ROOT, "setup.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # defines the helpers; main() runs only as a script
    return mod


def _read(name):
    with open(os.path.join(ROOT, name)) as f:
        return f.read()


def _requirement_lines(text):
    return [Requirement(line.split("#", 1)[0].strip()) for line in text.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


# ---- the torch pin and the local version ---------------------------------------------------------


def test_torch_pin_spans_the_stable_abi_target_to_the_tested_release():
    setup = _setup_module()
    assert setup.torch_pin() == (f"torch>={setup.STABLE_ABI_MIN[0]}.{setup.STABLE_ABI_MIN[1]},"
                                 f"<{setup.TESTED_MAX[0]}.{setup.TESTED_MAX[1] + 1}")
    # the compiled library reports the same target: the loader's lower bound is the pin's
    assert _loader.build_info()["abi"] == "%d.%d" % setup.STABLE_ABI_MIN
    assert setup.STABLE_ABI_TARGET == "0x%02x%02x000000000000" % setup.STABLE_ABI_MIN
    assert setup.local_tag(None) == "cpu" and setup.local_tag("13.0") == "cu130"


@pytest.mark.parametrize("installed", ["2.10.2", "2.11.0", "2.12.1", "2.13.0+cpu", "2.13.4+cu130", "2.14.1",
                                       "2.14.0rc1", "2.15.0", "3.13.0"])
def test_pin_and_loader_agree_on_the_lower_bound(installed):
    """The wheel's metadata and the import-time check agree that the stable-ABI target is the oldest
    torch that fits; above the tested range the loader still loads (the stable ABI only grows) while
    the metadata does not promise it."""
    setup = _setup_module()
    pin = Requirement(setup.torch_pin()).specifier
    version = Version(installed)
    pin_ok = pin.contains(version.base_version if version.is_prerelease else installed)
    loader_ok = _loader.mismatch_message(_loader.build_info()["abi"], installed, from_source_tree=False) is None
    above = version.release[:2] > setup.TESTED_MAX
    assert loader_ok == (version.release[:2] >= setup.STABLE_ABI_MIN), installed
    assert pin_ok == (loader_ok and not above), (installed, pin_ok, loader_ok)


def test_setup_version_names_the_kind_of_build_unless_asked_not_to():
    env = dict(os.environ, FOURDRVO_CPU_ONLY="1")
    out = subprocess.run([sys.executable, "setup.py", "--version"], cwd=ROOT, env=env, capture_output=True,
                         text=True, check=True).stdout.strip().splitlines()[-1]
    assert out == "0.1.0+cpu"
    env["FOURDRVO_NO_LOCAL_VERSION"] = "1"
    out = subprocess.run([sys.executable, "setup.py", "--version"], cwd=ROOT, env=env, capture_output=True,
                         text=True, check=True).stdout.strip().splitlines()[-1]
    assert out == "0.1.0"


# ---- the mismatch sentence ------------------------------------------------------------------------


def test_wheel_user_is_told_which_torch_to_install():
    msg = _loader.mismatch_message("2.11", "2.10.2", from_source_tree=False)
    assert msg.startswith("fourdrvo_ops needs torch >= 2.11 (the LibTorch stable ABI it is built on); "
                          "this is torch 2.10.2:")
    assert "pip install 'torch>=2.11'" in msg and "\n" not in msg


def test_source_tree_user_is_told_the_same_torch():
    msg = _loader.mismatch_message("2.11", "2.10.2", from_source_tree=True)
    assert "pip install 'torch>=2.11'" in msg and "source tree" in msg


def test_later_torch_fits_and_unknown_build_does_not():
    assert _loader.mismatch_message("2.11", "2.11.0", from_source_tree=False) is None
    assert _loader.mismatch_message("2.11", "2.14.1+cu130", from_source_tree=False) is None
    unknown = _loader.mismatch_message("unknown", "2.14.1", from_source_tree=False)
    assert unknown.startswith("fourdrvo_ops' compiled ops do not name the torch they target")


def test_load_extension_raises_the_sentence_on_a_fake_mismatch(monkeypatch):
    """The import-time path: a binary reporting a newer stable-ABI target than this torch raises
    BuildMismatchError with the sentence (simulated: build_info reports a fake target)."""
    fake = dict(_loader.build_info(), abi="9.0")
    monkeypatch.setattr(_loader, "build_info", lambda: fake)
    with pytest.raises(_loader.BuildMismatchError, match=r"needs torch >= 9\.0 \(the LibTorch stable ABI"):
        _loader.load_extension()


# ---- dependency files -----------------------------------------------------------------------------


def test_requirements_bounded_and_constraints_inside_them():
    reqs = _requirement_lines(_read("requirements.txt"))
    pins = {r.name.lower().replace("_", "-"): r for r in _requirement_lines(_read("constraints.txt"))}
    assert reqs
    for r in reqs:
        assert any(s.operator == "<" for s in r.specifier), f"requirements.txt: {r} has no upper bound"
        pin = pins.get(r.name.lower().replace("_", "-"))
        assert pin is not None, f"constraints.txt: no pin for {r.name}"
        (exact,) = [s.version for s in pin.specifier if s.operator == "=="]
        assert r.specifier.contains(exact), f"constraints.txt pins {pin} outside requirements.txt's {r}"
    for name in ("torch", "pytest", "hypothesis", "import-linter", "setuptools"):
        assert name in pins, f"constraints.txt: no pin for {name}"
    assert str(pins["torch"].specifier) == "==2.13.0"


def test_pyproject_leaves_torch_and_version_to_the_build():
    py = tomllib.loads(_read("pyproject.toml"))
    project = py["project"]
    assert "dependencies" not in project and "version" not in project
    assert {"dependencies", "version", "optional-dependencies"} <= set(project["dynamic"])
    assert project["license"] == "MIT" and os.path.isfile(os.path.join(ROOT, "LICENSE"))
    assert "fourdrvo contributors" in _read("LICENSE")
    (st,) = [Requirement(r) for r in py["build-system"]["requires"] if r.startswith("setuptools")]
    # PEP 639's SPDX license string needs setuptools >= 77
    assert not st.specifier.contains("76.9") and st.specifier.contains("77.0")
    sections = _setup_module()._requirements()
    assert not any(r.startswith("torch") for r in sections["runtime"])
    assert "hypothesis" in " ".join(sections["test"])


# ---- README ---------------------------------------------------------------------------------------


def test_readme_paths_exist():
    """Every repository path the README names exists (outputs under results/, data/, runs/ and
    paths with placeholders are not repository files)."""
    text = _read("README.md")
    tops = {p for p in os.listdir(ROOT) if not p.startswith(".")} - {"results", "data", "runs"}
    missing = []
    for path in set(re.findall(r"`([^`\s]+)`|\(([^()\s]+\.md)\)", text)):
        path = next(p for p in path if p)
        path = path.rstrip(",.:;")
        head = path.split("/", 1)[0]
        if "/" not in path or head not in tops or re.search(r"[<>*{}]", path):
            continue
        if not os.path.exists(os.path.join(ROOT, path)):
            missing.append(path)
    assert not missing, f"README.md names paths that do not exist: {missing}"


def test_readme_drop_in_example_runs():
    text = _read("README.md")
    m = re.search(r"<!-- readme-example: drop-in[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md: the drop-in example block (marker 'readme-example: drop-in') is missing"
    ns = {}
    exec(compile(m.group(1), "README.md:drop-in", "exec"), ns)
    nbr, lengths = ns["nbr"], ns["lengths"]
    assert nbr.shape == (8, 128, 16)
    for b in range(8):
        n_centres = min(128, int(lengths[b]))
        assert (nbr[b, :n_centres] >= 0).all() and (nbr[b, :n_centres] < lengths[b]).all()
        assert (nbr[b, n_centres:] == -1).all()


def _ext_check(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("ext_is_current", os.path.join(os.path.dirname(__file__), "..",
                                                                                  "tools", "ext_is_current.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    (tmp_path / "csrc").mkdir()
    (tmp_path / "fourdrvo_ops").mkdir()
    (tmp_path / "setup.py").write_text("")
    (tmp_path / "csrc" / "knn.cpp").write_text("")
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    return mod


def test_make_build_skips_the_compile_only_when_the_library_is_current(tmp_path, monkeypatch):
    """`make build` (tools/ext_is_current.py) compiles when the library is missing, older than a
    source, or not this checkout's; the real checkout's verdict is whatever it is, but never a crash."""
    mod = _ext_check(tmp_path, monkeypatch)
    assert mod.reason_stale() == "no compiled library in fourdrvo_ops/"
    lib = tmp_path / "fourdrvo_ops" / "_C.cpython-311-x86_64-linux-gnu.so"
    lib.write_text("")
    os.utime(lib, (1_000_000, 1_000_000))
    assert "newer than the compiled library" in mod.reason_stale()
    os.utime(lib, None)
    for p in [tmp_path / "setup.py", tmp_path / "csrc" / "knn.cpp"]:
        os.utime(p, (1_000_000, 1_000_000))
    # sources older than the library, but the installed fourdrvo is not this (temporary) checkout
    assert mod.reason_stale() == "fourdrvo is not installed from this checkout"
    assert subprocess.run([sys.executable, os.path.join(os.path.dirname(__file__), "..", "tools", "ext_is_current.py")],
                          capture_output=True).returncode in (0, 1)
    makefile = open(os.path.join(os.path.dirname(__file__), "..", "Makefile")).read()
    assert "tools/ext_is_current.py -v || $(MAKE) rebuild" in makefile


def test_make_build_rebuilds_a_cpu_library_under_a_cuda_torch(tmp_path, monkeypatch):
    mod = _ext_check(tmp_path, monkeypatch)
    assert "CPU only" in mod.kind_mismatch({"cuda": False, "abi": "2.11"}, "13.0")
    assert mod.kind_mismatch({"cuda": True, "abi": "2.11"}, "13.0") == ""
    assert mod.kind_mismatch({"cuda": False, "abi": "2.11"}, None) == ""


def test_an_old_library_beside_the_abi3_one_is_named(tmp_path):
    """A per-version library left from a build before the stable-ABI port would shadow _C.abi3.so."""
    (tmp_path / "_C.abi3.so").write_bytes(b"")
    assert _loader.stale_libraries(tmp_path) == []
    (tmp_path / "_C.cpython-311-x86_64-linux-gnu.so").write_bytes(b"")
    assert _loader.stale_libraries(tmp_path) == ["_C.cpython-311-x86_64-linux-gnu.so"]


def _build_ext_command(monkeypatch, pack_prebuilt):
    import torch.utils.cpp_extension as cpp_extension
    from setuptools import Distribution

    # torch forces the build only on its ninja path: take that path whether ninja is installed or not
    monkeypatch.setattr(cpp_extension, "is_ninja_available", lambda: True)

    if pack_prebuilt:
        monkeypatch.setenv("FOURDRVO_PACK_PREBUILT", "1")
    else:
        monkeypatch.delenv("FOURDRVO_PACK_PREBUILT", raising=False)
    cmd = _setup_module()._BuildExt.with_options(use_ninja=True)(Distribution())
    cmd.ensure_finalized()
    return cmd


def test_a_prebuilt_library_is_packed_only_when_asked(monkeypatch):
    # torch's ninja build forces every extension to build; a library seeded by tools/test_wheel.sh
    # has no object files beside it, so only setuptools' own up-to-date rule can keep it
    assert _build_ext_command(monkeypatch, pack_prebuilt=False).force
    assert not _build_ext_command(monkeypatch, pack_prebuilt=True).force


def test_the_extension_depends_on_every_header(monkeypatch):
    # setuptools' up-to-date rule (FOURDRVO_PACK_PREBUILT) looks at sources + depends only: a header
    # missing there would let a stale library be packed after that header changed
    mod = _setup_module()
    seen = {}
    monkeypatch.setattr(mod, "setup", lambda **kw: seen.update(kw))
    monkeypatch.chdir(ROOT)
    mod.main()
    (ext,) = seen["ext_modules"]
    headers = {os.path.relpath(os.path.join(d, f), ROOT) for d, _, fs in os.walk(os.path.join(ROOT, "csrc"))
               for f in fs if f.endswith((".h", ".cuh"))}
    assert len(headers) > 5 and set(ext.depends) == headers


def test_setup_constants_prints_what_setup_py_defines():
    setup = _setup_module()
    tool = os.path.join(ROOT, "tools", "setup_constants.py")
    out = subprocess.run([sys.executable, tool, "STABLE_ABI_TARGET", "STABLE_ABI_MIN", "PY_LIMITED_API"],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [setup.STABLE_ABI_TARGET, ".".join(map(str, setup.STABLE_ABI_MIN)), setup.PY_LIMITED_API]
    bad = subprocess.run([sys.executable, tool, "NO_SUCH_NAME"], capture_output=True, text=True)
    assert bad.returncode != 0 and bad.stderr.strip() == "setup.py defines no NO_SUCH_NAME"
