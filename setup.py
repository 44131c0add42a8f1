"""Maps the top-level ``suites/`` and ``adapters/`` folders into the ``vla_bench`` namespace."""
from setuptools import find_packages, setup

ROOTS = {"vla_bench": "vla_bench", "vla_bench.suites": "suites", "vla_bench.adapters": "adapters"}
packages = []
for pkg, folder in ROOTS.items():
    packages.append(pkg)
    packages += [f"{pkg}.{p}" for p in find_packages(folder)]

# The published reference rows (vla_bench/reference/*.csv) are package data: a non-editable install has them.
# The folder is listed as a (data-only) package, so setuptools does not warn that it would be ignored.
packages.append("vla_bench.reference")
setup(packages=packages, package_dir=ROOTS, include_package_data=True,
      package_data={"vla_bench.reference": ["*.csv", "README.md"],
                    **{f"vla_bench.suites.{s}": ["*.manifest.json"] for s in ("calvin", "simpler", "libero")}})
