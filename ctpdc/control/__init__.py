"""Pipeline stage 6: tracking controllers (classical computed torque and the proposed PDC law).

Sign convention: e = q_d − q, ė = v_d − v, ē = [e; ė], u = F ē (DESIGN §2–3).

- :mod:`~ctpdc.control.computed_torque`: the controller interface and classical CT;
- :mod:`~ctpdc.control.pdc`: the scheduled controller's step (PDCComputedTorque);
- :mod:`~ctpdc.control.law`: the inner loop, how u enters τ (a new control law is a class there);
- :mod:`~ctpdc.control.standin`: stand-in designs without LMIs (tests, benchmarks).
"""

from .computed_torque import (PAPER_CLASSICAL_K, PAPER_CLASSICAL_POLES, ComputedTorque, Controller,
                              error_system, paper_classical_gain)
from .law import LAWS, AccelerationLaw, InnerLaw, TorqueLaw, inner_law
from .pdc import PDCComputedTorque, choose_nodes
from .standin import StandInDesign, cancelling_design

__all__ = ["Controller", "ComputedTorque", "PDCComputedTorque", "choose_nodes", "InnerLaw", "TorqueLaw",
           "AccelerationLaw", "LAWS", "inner_law", "StandInDesign", "cancelling_design", "error_system",
           "paper_classical_gain", "PAPER_CLASSICAL_K", "PAPER_CLASSICAL_POLES"]
