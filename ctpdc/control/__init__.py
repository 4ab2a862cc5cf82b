"""Pipeline stage 6: tracking controllers (classical computed torque and the proposed PDC law).

Sign convention: e = q_d − q, ė = v_d − v, ē = [e; ė], u = F ē (DESIGN §2–3).
"""

from .computed_torque import (PAPER_CLASSICAL_K, PAPER_CLASSICAL_POLES, ComputedTorque, Controller,
                              error_system, paper_classical_gain)
from .pdc import PDCComputedTorque, StandInDesign, cancelling_design, choose_nodes

__all__ = ["Controller", "ComputedTorque", "PDCComputedTorque", "choose_nodes", "StandInDesign", "cancelling_design", "error_system",
           "paper_classical_gain", "PAPER_CLASSICAL_K", "PAPER_CLASSICAL_POLES"]
