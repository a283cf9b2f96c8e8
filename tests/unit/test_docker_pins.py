"""docker/Dockerfile pins what it installs by hand to the versions pyproject.toml pins."""

from __future__ import annotations

import re
import tomllib

from shared_data import REPO


def _pins() -> dict[str, str]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"]) + [r for extra in project["optional-dependencies"].values() for r in extra]
    return {m.group(1).lower(): m.group(2) for r in reqs if (m := re.match(r"\s*([A-Za-z0-9_.-]+)==([^;\s]+)", r))}


def test_the_dockerfile_installs_the_pinned_torch_and_fpsample():
    pins = _pins()
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    for name in ("torch", "fpsample"):
        found = set(re.findall(rf"\b{name}==([0-9][^\s'\"]*)", dockerfile))
        assert found == {pins[name]}, f"docker/Dockerfile installs {name} {sorted(found)}, pyproject.toml pins {pins[name]}"
