"""The pinned environment (requirements/dev.txt, made by scripts/lock.sh) against pyproject.toml's ranges.

The library declares ranges, as SB3 does; the lock is one tested point inside them. If a range in
pyproject.toml is edited, or a requirement added, without running ``bash scripts/lock.sh``, these fail.
"""

import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "dev.txt"
STUDY_PINS = ROOT / "requirements" / "study-pins.txt"
# Installed by scripts/setup.sh before the lock (torch==2.13.0 where none is present), so not in it.
NOT_LOCKED = {"torch"}


def pins(path: Path) -> dict[str, str]:
    """``name==version`` lines of a requirements file, by canonical name."""
    found = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            requirement = Requirement(line)
            (specifier,) = requirement.specifier
            assert specifier.operator == "==", f"{path.name}: {line!r} is not an exact pin"
            found[canonicalize_name(requirement.name)] = specifier.version
    return found


def declared_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        lines += extra
    return [Requirement(line) for line in lines]


def test_every_declared_requirement_is_locked_inside_its_range():
    locked = pins(LOCK)
    outside = []
    for requirement in declared_requirements():
        name = canonicalize_name(requirement.name)
        if name in NOT_LOCKED or (requirement.marker is not None and not requirement.marker.evaluate()):
            continue
        if name not in locked:
            outside.append(f"{requirement} is not in the lock")
        elif not requirement.specifier.contains(locked[name], prereleases=True):
            outside.append(f"{requirement} does not admit the locked {name}=={locked[name]}")
    assert not outside, "run `bash scripts/lock.sh`: " + "; ".join(outside)


def test_the_lock_holds_the_versions_the_study_ran_on():
    locked = pins(LOCK)
    for name, version in pins(STUDY_PINS).items():
        assert locked.get(name) == version, f"the lock has {name}=={locked.get(name)}, the study ran on {version}"


def test_torch_is_left_to_the_setup_script():
    assert not NOT_LOCKED & set(pins(LOCK)), "torch is installed by scripts/setup.sh, not from the lock"
