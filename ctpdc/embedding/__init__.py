"""Pipeline stage 3: the convex embedding (domains, sector bounds, polytopic model)."""

from .convex import ConvexModel, vertex_bits
from .domain import Domain

__all__ = ["ConvexModel", "Domain", "vertex_bits"]
