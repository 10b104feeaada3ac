"""Package discovery for the one `sgdapp` namespace (everything else is in pyproject.toml).

The repository's top-level folders are the namespace's subpackages (`app/` is `sgdapp.app`, ...).
Setuptools' own discovery cannot add that prefix, so it is added here: every package found
under a wing is installed, and a new subfolder with an `__init__.py` needs no edit anywhere.
"""

from setuptools import find_packages, setup

WINGS = ("app", "drivers", "recorder", "policy", "sim")

found = find_packages(include=[*WINGS, *(f"{w}.*" for w in WINGS)])
setup(packages=[f"sgdapp.{p}" for p in found], package_dir={f"sgdapp.{w}": w for w in WINGS})
