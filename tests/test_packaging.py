"""The wheel: every subpackage and data file is in it, and eve-eval runs from a fresh venv outside the tree."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(700)  # above its subprocesses' own timeouts (600 s)
def test_every_folder_of_python_files_is_a_package():
    missing = sorted({str(p.parent.relative_to(ROOT)) for p in (ROOT / "eve_gym").rglob("*.py")
                      if "__pycache__" not in p.parts and not (p.parent / "__init__.py").is_file()})
    assert not missing, f"folders without __init__.py (left out of the wheel): {missing}"


def _source_copy(dst: Path) -> Path:
    """The tracked and untracked-but-not-ignored files, so the build never writes into the shared tree."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)
    return dst


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = _source_copy(tmp / "src")
    # --no-build-isolation: setuptools comes from this venv, nothing is downloaded
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (whl,) = (tmp / "dist").glob("eve_gym-*.whl")
    return whl


@pytest.mark.slow
def test_the_wheel_holds_every_subpackage_and_data_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in sorted({p.parent.relative_to(ROOT) for p in (ROOT / "eve_gym").rglob("__init__.py")}):
        assert f"{pkg.as_posix()}/__init__.py" in names, pkg
    for required in ("eve_gym/policies/factory.py", "eve_gym/training/train.py", "eve_gym/py.typed",
                     "eve_gym/checkpoints/PickCube-v1-diffusion/model.safetensors",
                     "eve_gym/checkpoints/PickCube-v1-diffusion/calibration.json",
                     "eve_gym/verifiers/prompts/pivot.txt"):
        assert required in names, required
    assert not any(n.startswith(("tests/", "scripts/", "benchmarks/")) for n in names)


@pytest.mark.timeout(2500)  # above its subprocesses' own timeouts (300 + 600 + 300 + 1200 s)
@pytest.mark.slow
@pytest.mark.sim
def test_eve_eval_smoke_runs_from_the_installed_wheel(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # the dependencies of this venv, without its editable eve_gym (a plain path: its .pth files do not run)
    (site / "deps_from_dev_venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    proc = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                           "--no-index", "-q", str(wheel)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run([str(py), "-c", "import eve_gym, eve_gym.policies.factory as f; print(eve_gym.__file__); "
                            "print(f.available_checkpoints())"], cwd=work, env=env, capture_output=True, text=True,
                           timeout=300, check=True).stdout
    assert where.startswith(str(site)) and "PickCube-v1-diffusion" in where, where
    proc = subprocess.run([str(venv / "bin" / "eve-eval"), "--preset", "smoke", "--episodes", "1", "--out", "run"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=1200, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Wilson 95%" in proc.stdout and (work / "run" / "summary.json").is_file()
    assert str(ROOT) not in (work / "run" / "summary.json").read_text()
