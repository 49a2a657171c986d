"""The conda environment, the package metadata and the Makefile must not drift apart."""
import re
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent


def test_environment_yml_installs_the_package_with_course_and_test_extras():
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    deps = env["dependencies"]
    pip = next(d["pip"] for d in deps if isinstance(d, dict) and "pip" in d)
    assert "pip" in deps
    py = next(d for d in deps if isinstance(d, str) and d.startswith("python"))
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert py.replace("python", "") == meta["requires-python"]
    editable = [p for p in pip if p.startswith("-e ")]
    assert editable == ["-e .[course,test]"], pip
    extras = set(re.search(r"\[(.*)\]", editable[0]).group(1).split(","))
    assert extras <= set(meta["optional-dependencies"])
    # anything else listed for pip must be a requirement the metadata also declares
    declared = {re.split(r"[<>=\[ ]", r)[0].lower() for r in meta["dependencies"]}
    for group in meta["optional-dependencies"].values():
        declared |= {re.split(r"[<>=\[ ]", r)[0].lower() for r in group}
    for p in pip:
        if not p.startswith("-e "):
            assert re.split(r"[<>=\[ ]", p)[0].lower() in declared, p


def test_extras_exist_and_runtime_requirements_stay_loose():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert {"course", "test", "assets", "compat"} <= set(meta["optional-dependencies"])
    assert not any("==" in r for r in meta["dependencies"]), "pins belong in the Makefile, not the metadata"
    assert any(r.startswith("torch") for r in meta["dependencies"])
    assert any(r.startswith("anny") for r in meta["optional-dependencies"]["assets"])
    assert any(r.startswith("smplx") for r in meta["optional-dependencies"]["compat"])
    assert not any(r.startswith("smplx") for r in meta["dependencies"]), "smplx is never a runtime dependency"


def test_makefile_pins_torch_through_a_variable():
    mk = (ROOT / "Makefile").read_text()
    assert re.search(r"^TORCH_SPEC\s*\?=\s*torch==2\.13\.0", mk, re.M)
    for target in ("setup", "course", "demo", "test", "notebooks", "bench"):
        assert re.search(rf"^{target}:", mk, re.M), target


def test_readme_starts_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:bash|sh)?\n(.*?)```", text, re.S)
    assert blocks and "make demo" in blocks[0] and "make test" in blocks[0]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci and "CAPE_LITE_PROFILE=ci" in ci


@pytest.mark.slow
def test_installed_wheel_finds_the_shipped_data(tmp_path):
    """A wheel built from the repository, installed outside it, loads the open bodies, the
    SynthCAPE sample and the shipped model (package data), and names CAPE_LITE_DATA when the
    data is missing."""
    import subprocess
    import sys
    import shutil
    wheels, site, elsewhere, src = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere", tmp_path / "src"
    elsewhere.mkdir()
    # build from a copy of what the wheel is made of: setuptools' build/ folder in the checkout
    # would otherwise keep files of earlier builds
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("cape_lite", "data_samples"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(wheels)], check=True, cwd=tmp_path, capture_output=True)
    wheel = next(wheels.glob("cape_lite-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    probe = ("import cape_lite, torch; from cape_lite.data.synthcape import load_sample; "
             "b = cape_lite.load_body('openbody-2k'); d = load_sample(); m, info = cape_lite.load_pretrained(); "
             "print(cape_lite.__file__); print(cape_lite.shipped_bodies(), len(d), info['body_name'])")
    env = {k: v for k, v in __import__("os").environ.items() if k != "CAPE_LITE_DATA"}
    env.update(PYTHONPATH=str(site), OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", probe], cwd=elsewhere, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    file_line, data_line = out.stdout.strip().splitlines()[-2:]
    assert file_line.startswith(str(site)), file_line  # the installed copy, not the repository
    from cape_lite.data.synthcape import load_sample
    assert "openbody-2k" in data_line and "openbody-7k" in data_line and f" {len(load_sample())} " in data_line
    # a CAPE_LITE_DATA that points nowhere is named in the error
    env["CAPE_LITE_DATA"] = str(tmp_path / "nowhere")
    bad = subprocess.run([sys.executable, "-c", "import cape_lite; cape_lite.load_body('openbody-2k')"],
                         cwd=elsewhere, env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and "CAPE_LITE_DATA" in bad.stderr
