"""The layering contract: filter/ installs light, policies/ never reaches into sim/."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules(package: str) -> list[str]:
    names = [m.name for m in pkgutil.iter_modules([str(ROOT / package)])]
    return [f"{package}.{name}" for name in names if name != "__main__"]


def _imported_after(modules: list[str]) -> set[str]:
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_filter_imports_no_heavy_dependency_and_nothing_of_ours():
    loaded = _imported_after(["filter", *_modules("filter")])
    for forbidden in ("torch", "pybullet", "lerobot", "gymnasium", "matplotlib", "policies", "sim"):
        assert forbidden not in loaded, f"filter/ pulls in {forbidden}"


@pytest.mark.slow
def test_policies_never_import_sim():
    loaded = _imported_after(["policies", *_modules("policies")])
    assert "sim" not in loaded
