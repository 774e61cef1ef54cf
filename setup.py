"""Map the repository's four rooms under one import root.

`segments/` imports as `crguard.segments`, `supervisor/` as `crguard.supervisor`, and so on, so
nothing here shadows PyPI's `supervisor` (supervisord) or `segments`. `crguard` itself is an
implicit namespace package with no folder of its own. `configs/` is `crguard.configs`: the
shipped config files as package data, found by `crguard.configs.shipped` from anywhere. All
other metadata lives in pyproject.toml.
"""

from setuptools import find_packages, setup

ROOMS = ("segments", "estimators", "drivers", "supervisor")

packages: list[str] = []
package_dir: dict[str, str] = {}
for room in ROOMS:
    packages.append(f"crguard.{room}")
    package_dir[f"crguard.{room}"] = room
    packages += [f"crguard.{room}.{sub}" for sub in find_packages(room)]

packages.append("crguard.configs")
package_dir["crguard.configs"] = "configs"
CONFIG_FILES = ["*/*.yaml", "*/*.dbc", "*/*.md"]

setup(packages=packages, package_dir=package_dir, package_data={"crguard.configs": CONFIG_FILES})
