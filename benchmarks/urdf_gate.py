"""Why the URDF gate bounds the number of moving joints, and what the gate costs.

Prints, for serial chains of nv revolute joints, the memory Pinocchio's Data takes
(max RSS growth of a fresh process, which builds the model from XML and calls
createData) and the time of ctpdc.load_robot at the gate's bound, against the
time to refuse a chain one joint beyond it.

    python benchmarks/urdf_gate.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

_CHILD = r"""
import resource, sys, pinocchio as pin
n = int(sys.argv[1])
parts = ['<robot name="c"><link name="l0"/>']
for i in range(1, n + 1):
    parts.append(f'<link name="l{i}"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>'
                 '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>'
                 f'<joint name="j{i}" type="revolute"><parent link="l{i-1}"/><child link="l{i}"/>'
                 '<origin xyz="0.1 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>')
parts.append('</robot>')
m = pin.buildModelFromXML("".join(parts))
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
d = m.createData()
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - r0) / 1024)
"""


def main() -> None:
    print("nv   Pinocchio Data [MB]")
    for nv in (16, 32, 64, 128, 256):
        out = subprocess.run([sys.executable, "-c", _CHILD, str(nv)], capture_output=True, text=True, timeout=300)
        print(f"{nv:<4d} {float(out.stdout.strip()):8.1f}" if out.returncode == 0 else f"{nv:<4d} failed")

    import ctpdc
    from ctpdc.errors import URDFError
    from ctpdc.robot.urdf import MAX_DOF

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_urdf_gate import chain  # the same generator the tests use

    with tempfile.TemporaryDirectory() as tmp:
        at = Path(tmp) / "at.urdf"
        at.write_text(chain(MAX_DOF)(Path(tmp)))
        beyond = Path(tmp) / "beyond.urdf"
        beyond.write_text(chain(MAX_DOF + 1)(Path(tmp)))
        t0 = time.perf_counter()
        robot = ctpdc.load_robot(at)
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            ctpdc.load_robot(beyond)
        except URDFError:
            pass
        t_refuse = time.perf_counter() - t0
    print(f"load_robot, chain of {robot.n} joints (the bound): {t_load * 1e3:.1f} ms")
    print(f"refusal of a chain of {MAX_DOF + 1} joints: {t_refuse * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
