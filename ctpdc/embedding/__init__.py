"""Pipeline stage 3: the convex embedding (domains, sector bounds, polytopic model).

Affine matrix families over a box (:mod:`.family`) are the common type of the model of A(θ)
(:mod:`.convex`) and of the mass polytope (:mod:`.mass`, which also holds the mass ball). The
acceleration law's model (θ from M(q)⁻¹N1, M(q)⁻¹N2) is searched by :mod:`.acceleration`; the
disturbance of uncertain inertial parameters (a payload, scaled links; issue #18) is bounded by
:mod:`.payload`.
"""

from .acceleration import AccelerationBounds, acceleration_bounds
from .bounds import SectorBounds, convex_model, sector_bounds
from .convex import ConvexModel, ThetaMap
from .domain import Domain
from .family import AffineFamily, vertex_bits
from .mass import MassBall, MassModel, MassPolytope, mass_ball, mass_model
from .payload import (Disturbance, DisturbanceTerms, ParameterSet, Payload, disturbance_bounds, disturbance_terms,
                      fit_weight, parameter_set, payload_plant, true_plant)
from .reduction import Reduction, find_reduction, reduced_model
from .report import TableOne, table_one

__all__ = ["ConvexModel", "ThetaMap", "AffineFamily", "Domain", "vertex_bits", "SectorBounds", "sector_bounds",
           "convex_model", "MassPolytope", "MassModel", "mass_model", "MassBall", "mass_ball", "Reduction",
           "find_reduction", "reduced_model", "TableOne", "table_one", "AccelerationBounds", "acceleration_bounds",
           "Payload", "ParameterSet", "Disturbance", "DisturbanceTerms", "parameter_set", "disturbance_bounds",
           "disturbance_terms", "fit_weight", "true_plant", "payload_plant"]
