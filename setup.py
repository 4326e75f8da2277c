"""Which packages the wheel holds (everything else is in pyproject.toml).

    pip install .                      # the flight stack and the simulator (bench, CI)
    FLIGHTSTACK_ONLY=1 pip install .   # the flight stack alone (the companion computer)

The flight stack (``companion``) never imports the simulator (``sim_bridge``): the layer
contract in pyproject.toml, checked by import-linter, keeps it so; tests/test_layers.py
installs it alone and flies it against the bridge from another environment.
"""

import os

from setuptools import find_packages, setup

FLIGHTSTACK_ONLY = os.environ.get("FLIGHTSTACK_ONLY", "") not in ("", "0")
PACKAGES = ["companion", "companion.*"] + ([] if FLIGHTSTACK_ONLY else ["sim_bridge", "sim_bridge.*"])
SCRIPTS = ["companion = companion.cli:main"] + ([] if FLIGHTSTACK_ONLY else ["sim-bridge = sim_bridge.cli:main"])

setup(packages=find_packages(include=PACKAGES), entry_points={"console_scripts": SCRIPTS})
