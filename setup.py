"""Package list for setuptools (the rest of the metadata is in pyproject.toml).

The walkers' MJCF files stay in the top-level ``morphologies/`` of the repository and are installed as
the package data ``mtnerve/morphologies/*.xml``: the ``package_dir`` entry maps that package name onto
the folder. pyproject.toml cannot say this while it also finds the packages, hence this file.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["mtnerve", "mtnerve.*"]), "mtnerve.morphologies"],
    package_dir={"mtnerve.morphologies": "morphologies"},
)
