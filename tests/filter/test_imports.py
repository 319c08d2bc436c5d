"""What an import pulls in: the core stays light, the sidecar needs no cryptography for the plain profile."""

import json
import subprocess
import sys

from tests.conftest import ROOT

_MODULES = """
import json, sys
import {module}
heavy = ("zenoh", "cryptography", "torch", "pybullet", "lerobot", "gymnasium", "matplotlib", "pinocchio")
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & set(heavy))))
"""


def _imported(module: str) -> list[str]:
    code = _MODULES.format(module=module)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_import_filter_pulls_in_no_transport_and_no_simulator():
    assert _imported("filter") == []


def test_the_rigid_body_model_loads_pinocchio_only_when_an_arm_is_built():
    assert _imported("filter.dynamics") == []
    assert _imported("filter.design") == []
    built = "filter.dynamics; filter.dynamics.RigidBodyArm('configs/kuka_iiwa.urdf')"
    assert _imported(built) == ["pinocchio"]


def test_the_console_script_and_the_plain_sidecar_need_no_cryptography():
    assert _imported("filter.sidecar.cli") == ["zenoh"]
    assert _imported("filter.sidecar.ping") == ["zenoh"]
