"""The house rules of imports (DESIGN.md 2.2), checked on the source: kernels are pure,
datasets is the bottom of the stack, sim and analysis meet only in datasets."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str):
    for path in sorted((ROOT / package.replace(".", "/")).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    yield path, alias.name
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                yield path, node.module


def _offending(package: str, forbidden: tuple[str, ...], allowed: tuple[str, ...] = ()):
    bad = []
    for path, name in _imports(package):
        if any(name == a or name.startswith(a + ".") for a in allowed):
            continue
        if any(name == f or name.startswith(f + ".") for f in forbidden):
            bad.append(f"{path.relative_to(ROOT)} imports {name}")
    return bad


def test_kernels_import_nothing_from_the_orchestration():
    assert _offending("sim.kernels", ("sim", "datasets", "analysis", "xarray", "netCDF4"),
                      allowed=("sim.kernels",)) == []


def test_datasets_is_the_bottom_of_the_stack():
    assert _offending("datasets", ("sim", "analysis")) == []


@pytest.mark.parametrize("package, other", [("sim", "analysis"), ("analysis", "sim")])
def test_sim_and_analysis_meet_only_in_datasets(package, other):
    assert _offending(package, (other,)) == []


def test_our_datasets_package_is_imported_not_a_namesake():
    """Hugging Face's `datasets` (and PyPI's `analysis`) share our package names."""
    import analysis
    import datasets

    assert getattr(datasets, "__chute_contract__", False)
    assert Path(datasets.__file__).resolve().parent == ROOT / "datasets"
    assert Path(analysis.__file__).resolve().parent == ROOT / "analysis"


@pytest.mark.parametrize("package", ["sim", "analysis"])
def test_a_namesake_datasets_package_is_refused(package, tmp_path):
    """With another top-level `datasets` first on the path (as Hugging Face's would be),
    importing sim or analysis fails with a message that says what is wrong."""
    import subprocess
    import sys

    fake = tmp_path / "datasets"
    fake.mkdir()
    (fake / "__init__.py").write_text("load_dataset = None  # a namesake, not the contract\n")
    env_path = f"{tmp_path}"
    res = subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {env_path!r}); "
                          f"import {package}"], capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert "not this project's run-dataset package" in res.stderr
    assert "own virtual environment" in res.stderr
