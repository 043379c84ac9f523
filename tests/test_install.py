"""What a `pip install` gives: a wheel that holds the configs and pipelines (usable by name
from any folder), the declared dependencies, and one clear line when spconv is missing."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conquer.config import load_config
from conquer.errors import ConfigError
from conquer.pipeline import PipelineError
from conquer_cli.app import main
from tests.support.pipelines import load_pipeline

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "conquer", "conquer_cli", "configs", "pipelines")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources (the build writes build/ and *.egg-info
    beside them, never into the working tree)."""
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "*.so", "*.pyd"))
        else:
            shutil.copy(REPO / name, src / name)
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(src)],
                   check=True, capture_output=True, timeout=300)
    (whl,) = out.glob("conquer-*.whl")
    return whl


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_the_wheel_compiles_every_kernel(wheel):
    """The kernels are optional builds, so one that stops compiling (a missing header) would only be
    slower: the wheel built here, with a compiler, must hold each of them."""
    import tomllib

    modules = [m["name"] for m in tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
               ["ext-modules"]]
    names = zipfile.ZipFile(wheel).namelist()
    assert len(modules) >= 4
    for module in modules:
        stem = module.replace(".", "/")
        assert any(n.startswith(stem + ".") and n.endswith((".so", ".pyd")) for n in names), module


def test_the_wheel_holds_every_package_config_and_pipeline(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for folder in ("configs", "pipelines"):
        shipped = {f"conquer/{folder}/{p.name}" for p in (REPO / folder).glob("*.toml")}
        assert shipped and shipped <= names, folder
    # pyproject.toml lists the packages by hand: a new one must be added there.
    packages = {p.parent.relative_to(REPO).as_posix() for top in ("conquer", "conquer_cli")
                for p in (REPO / top).rglob("__init__.py")}
    missing = sorted(p for p in packages if f"{p}/__init__.py" not in names)
    assert not missing, f"add {missing} to [tool.setuptools] packages in pyproject.toml"


def test_the_wheel_declares_tomli_for_python_3_10_and_caps_spconv(wheel):
    meta = zipfile.ZipFile(wheel).read("conquer-0.1.0.dist-info/METADATA").decode()
    assert re.search(r"^Requires-Dist: tomli>=2; python_version < \"3.11\"$", meta, re.M)
    spconv = re.findall(r"^Requires-Dist: (spconv[\w-]*)(.*?);", meta, re.M)
    builds = [spec for name, spec in spconv if name != "spconv-triton"]
    assert len(builds) == 4 and all("<2.4" in spec for spec in builds), spconv
    assert [spec for name, spec in spconv if name == "spconv-triton"] == ["<1.1,>=1.0"]
    assert re.search(r"^Requires-Dist: torch<2\.14,>=2\.4; extra == \"triton\"$", meta, re.M), meta


def test_an_installed_wheel_finds_its_configs_by_name(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    code = ("import conquer, conquer.resources as r; from conquer.config import load_config; "
            "print(conquer.__file__); print(r.shipped_dir('pipelines')); print(load_config('conquer_tiny').name)")
    env = {**os.environ, "PYTHONPATH": str(site)}  # ahead of the editable checkout
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    assert out == [str(site / "conquer" / "__init__.py"), str(site / "conquer" / "pipelines"), "conquer_tiny"]


def test_shipped_pipelines_load_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # their `configs/...` paths are not here: they mean the shipped configs
    for spelling in ("demo", "pipelines/demo.toml"):
        meta, stages = load_pipeline(spelling)
        assert meta["name"] == "demo" and "--config" in stages[3].argv
    with pytest.raises(PipelineError, match=r"^pipeline file not found: demoo \(shipped pipelines: ablations, demo,"):
        load_pipeline("demoo")
    (tmp_path / "p.toml").write_text('[stage.t]\nkind = "prepare"\nsrc = "."\nout = "c"\nsplit = "train"\n'
                                     'config = "tiny"\n')
    with pytest.raises(PipelineError, match=r"p.toml: stage 't': config file not found: tiny \(shipped configs:"):
        load_pipeline("p.toml")


def test_a_config_named_in_a_pipeline_counts_with_its_base_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text('base = "voxel_detr_tiny.toml"\nname = "mine"\n')
    text = '[stage.t]\nkind = "prepare"\nsrc = "."\nout = "c"\nsplit = "train"\nconfig = "mine.toml"\n'
    (tmp_path / "p.toml").write_text(text)
    key = load_pipeline("p.toml")[1][0].key
    assert load_config("mine.toml").name == "mine"
    (tmp_path / "voxel_detr_tiny.toml").write_text('name = "beside"\n')  # now the base is this file
    assert load_pipeline("p.toml")[1][0].key != key


def test_conquer_configs_lists_configs_and_pipelines(capsys):
    with pytest.raises(SystemExit) as done:
        main(["configs"])
    assert done.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split()[1:3] for line in lines if line.startswith("  ") and len(line.split()) > 2}
    assert rows["voxel_detr_tiny"] == ["Voxel-DETR", "off"] and rows["conquer_wod"] == ["ConQueR", "on"]
    assert any(line.startswith("pipelines") for line in lines)
    assert any(re.match(r"  demo +The demo: the whole pipeline on CPU", line) for line in lines)


def test_an_unknown_config_name_is_one_line_from_the_cli(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as done:
        main(["prepare", ".", "c", "--split", "train", "--config", "voxel_detr_tinyy"])
    assert done.value.code == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: config file not found: voxel_detr_tinyy (shipped configs: ") and "\n" not in err
    with pytest.raises(ConfigError):
        load_config("voxel_detr_tinyy")


_NO_SPCONV = ("import sys; sys.modules['spconv'] = sys.modules['spconv_triton'] = None"
              "  # as if no sparse backend's extra were installed\n")


def _without_spconv(code: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", _NO_SPCONV + code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


HINT = ("spconv is not installed: pip install -e '.[cpu]' (CPU) or '.[cu126]' (CUDA 12.6) or '.[triton]' "
        "(CUDA / ROCm GPUs); see docs/install.md, GPU install")


def test_without_a_sparse_backend_the_backend_module_says_how_to_install_one(tmp_path):
    code = ("from conquer.errors import ConquerError\n"
            "try:\n    import conquer.ops.sparse_backend\nexcept ConquerError as exc:\n    print(exc)\n")
    run = _without_spconv(code, tmp_path)
    assert run.returncode == 0 and run.stdout.strip() == HINT, run.stderr


def test_without_spconv_conquer_train_fails_with_one_line(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    code = (f"from conquer_cli.app import main\nmain(['train', '--config', 'voxel_detr_tiny', '--cache', "
            f"{str(cache)!r}, '--name', 'x', '--runs', {str(tmp_path / 'runs')!r}, '--max-steps', '1'])\n")
    run = _without_spconv(code, tmp_path)
    assert run.returncode == 1 and run.stderr.strip() == f"error: {HINT}", run.stderr
