"""The wheel holds every package: pyproject's explicit package list names each folder of
safe_shield and safe_shield_envs that holds an ``__init__.py`` (tests run from the checkout, so a
package left off the list would pass them and be missing once installed)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _listed() -> set[str]:
    text = (ROOT / "pyproject.toml").read_text()
    (block,) = re.findall(r"^packages = \[(.*?)\]", text, flags=re.S | re.M)
    return set(re.findall(r'"([\w.]+)"', block))


def _on_disk() -> set[str]:
    found = set()
    for top, folder in (("safe_shield", ROOT / "safe_shield"),
                        ("safe_shield_envs", ROOT / "envs" / "safe_shield_envs")):
        for init in folder.rglob("__init__.py"):
            found.add(".".join([top, *init.parent.relative_to(folder).parts]))
    return found


def test_every_package_is_listed_for_the_wheel() -> None:
    assert "safe_shield.shield" in _on_disk()
    assert _on_disk() == _listed()


def test_the_package_says_it_is_typed_and_ships_its_licence() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    assert (ROOT / "safe_shield" / "py.typed").exists()
    assert re.search(r'^safe_shield = \["py.typed"\]', text, flags=re.M)
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert 'license-files = ["LICENSE"]' in text
