"""An installed copy (`pip install .`, not only the editable one) carries every file the code reads at run time: the
weights and their score calibrations, the robot's description and calibrations, the console's page."""

from __future__ import annotations

import fnmatch
import subprocess
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
DOCS_ONLY = {"sim/README.md"}
"""Files in a package folder that only people read."""


def test_every_tracked_data_file_in_a_package_folder_is_declared_as_package_data() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = sorted(config["packages"], key=len, reverse=True)  # the innermost package owns a file
    data = config["package-data"]
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    missing, shipped = [], []
    for name in tracked:
        if name.endswith(".py") or name in DOCS_ONLY:
            continue
        owner = next((p for p in packages if name.startswith(p.replace(".", "/") + "/")), None)
        if owner is None:
            continue  # not inside a package (tests/, docs/, bench/)
        rel = name[len(owner.replace(".", "/")) + 1 :]
        if any(fnmatch.fnmatch(rel, pattern) for pattern in data.get(owner, [])):
            shipped.append(name)
        else:
            missing.append(name)
    assert not missing, f"not in pyproject's [tool.setuptools.package-data], so `pip install .` leaves out: {missing}"
    assert "perception/weights/berrynet.calibration.json" in shipped  # the one that was left out until 2026-12-24
    assert "perception/weights/berrynet.pt" in shipped and "frontend_assets/index.html" in shipped
