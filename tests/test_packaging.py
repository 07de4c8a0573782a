"""The installed package: one top-level name (``evsim``); the repository's conf/, mechanisms/ and
studies/ inside it as evsim.conf, evsim.mechanisms, evsim.studies, with their data files."""

import subprocess
import sys
import zipfile

import pytest

from tests.conftest import ROOT

# building the wheel with build isolation fetches setuptools from the package index
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    # with build isolation, as pip installs it (pyproject's build-system; setuptools from the index)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (path,) = out.glob("evsim-*.whl")
    return zipfile.ZipFile(path).namelist()


def test_the_wheel_installs_one_top_level_name(wheel):
    tops = {name.split("/")[0] for name in wheel}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"evsim"}


def test_the_wheel_holds_configs_plugins_studies_and_data(wheel):
    names = set(wheel)
    for mech in (ROOT / "conf" / "mechanism").glob("*.yaml"):
        assert f"evsim/conf/mechanism/{mech.name}" in names
    for f in (ROOT / "mechanisms").glob("*.py"):
        assert f"evsim/mechanisms/{f.name}" in names
    for f in (ROOT / "studies" / "templates").glob("*.md"):
        assert f"evsim/studies/templates/{f.name}" in names
    assert {"evsim/conf/config.yaml", "evsim/data/jpl_2019-05-01_2019-08-31.csv.gz",
            "evsim/data/nl_day_ahead_2023.csv", "evsim/studies/paper_figures.py"} <= names


def test_every_module_config_and_template_of_the_tree_is_in_the_wheel(wheel):
    """The package list is found (setup.py), so a new folder cannot be left out of the wheel."""
    names = set(wheel)
    roots = {"evsim": "evsim", "conf": "evsim/conf", "mechanisms": "evsim/mechanisms", "studies": "evsim/studies"}
    missing = []
    for folder, package in roots.items():
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".yaml", ".md", ".csv") and "__pycache__" not in path.parts:
                name = f"{package}/{path.relative_to(ROOT / folder).as_posix()}"
                if name not in names:
                    missing.append(name)
    assert missing == []

