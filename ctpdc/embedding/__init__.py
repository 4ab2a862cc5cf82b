"""Pipeline stage 3: the convex embedding (domains, sector bounds, polytopic model)."""

from .bounds import SectorBounds, convex_model, sector_bounds
from .convex import ConvexModel, vertex_bits
from .domain import Domain
from .mass import MassBall, MassModel, mass_ball, mass_model
from .reduction import Reduction, find_reduction, reduced_model
from .report import TableOne, table_one

__all__ = ["ConvexModel", "Domain", "vertex_bits", "SectorBounds", "sector_bounds", "convex_model",
           "MassModel", "mass_model", "MassBall", "mass_ball", "Reduction", "find_reduction", "reduced_model", "TableOne", "table_one"]
