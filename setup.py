"""The package list, found rather than kept by hand (the metadata is in pyproject.toml).

The repository's conf/, mechanisms/ and studies/ install inside the one top-level name as
evsim.conf, evsim.mechanisms and evsim.studies; every folder below the four roots (other than
caches) is a package, with its data files (configs, templates, data sets).
"""

from pathlib import Path

from setuptools import setup

ROOTS = {"evsim": "evsim", "evsim.conf": "conf", "evsim.mechanisms": "mechanisms", "evsim.studies": "studies"}
DATA = ["*.yaml", "*.md", "*.csv", "*.csv.gz"]


def _packages() -> dict[str, str]:
    """Each package's name and folder."""
    found = {}
    for name, folder in ROOTS.items():
        for path in sorted(p for p in [Path(folder), *Path(folder).rglob("*")] if p.is_dir()):
            if path.name == "__pycache__" or any(part.startswith(".") for part in path.parts):
                continue
            rel = path.relative_to(folder).parts
            found[".".join((name, *rel))] = path.as_posix()
    return found


PACKAGES = _packages()
setup(packages=list(PACKAGES), package_dir={name: PACKAGES[name] for name in ROOTS},
      package_data={name: DATA for name in PACKAGES})
