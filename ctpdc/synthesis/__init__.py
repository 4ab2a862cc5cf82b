"""Pipeline stage 4: LMI synthesis of the PDC outer loop (shared/DESIGN.md §6, §7).

- :func:`design` runs bounds → convex model → LMIs → solve → numpy check → region of attraction;
- :class:`DesignOptions` holds every option of a design (meaning, default, unit, check: once),
  shared by :func:`design`, :func:`build_problem`, :mod:`ctpdc.config` and the CLI;
- :func:`build_problem` / :func:`solve_problem` expose the LMI problem itself
  (:meth:`LMIProblem.to_cvxpy` for another solver);
- :class:`Design` is the frozen result, saved with :meth:`Design.save` and read by :func:`load_design`.
"""

from .check import check_certificate, check_design
from .design import Design, StoredMassModel, load_design
from .lmi import LMIProblem, Scaling, SolveResult, build_problem, paper_classes, solve_problem
from .roa import error_box, region_of_attraction
from .options import DesignOptions, OptionError
from .synthesize import AUTO_VERTEX_LIMIT, design

__all__ = ["design", "DesignOptions", "OptionError", "Design", "load_design", "StoredMassModel", "build_problem", "solve_problem",
           "LMIProblem", "Scaling", "SolveResult", "paper_classes", "check_certificate", "check_design",
           "region_of_attraction", "error_box", "AUTO_VERTEX_LIMIT"]
