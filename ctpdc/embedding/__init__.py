"""Pipeline stage 3: the convex embedding (domains, sector bounds, polytopic model)."""

from .convex import ConvexModel, vertex_bits

__all__ = ["ConvexModel", "vertex_bits"]
