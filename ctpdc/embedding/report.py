"""A report of sector bounds in the style of the paper's Table I (variable, lower, upper).

For the RR arm on the paper's domain, ``table_one(bounds, paper=True)`` puts
the paper's Table I values (shared/DESIGN.md §8) beside ours, in the paper's
order z1..z7, and says where the paper's interval excludes values the arm
reaches (our refined bounds are attained values: each is an entry evaluated
at a state of the domain, where N1, N2 equal the Jacobians) and where it is
wider than needed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass


from ..errors import InputError

__all__ = ["TableOne", "table_one", "PAPER_TABLE_ONE"]

#: The paper's Table I: (name, our entry name, lower, upper). 1-based (i, j) in the paper.
PAPER_TABLE_ONE = (
    ("z1", "-N1[0,0]", -59.6034, 59.6034),
    ("z2", "-N1[0,1]", -23.6525, 47.2481),
    ("z3", "-N2[0,0]", -5.0220, 5.0220),
    ("z4", "-N2[0,1]", -10.0447, 10.0447),
    ("z5", "-N1[1,0]", -19.9195, 19.9195),
    ("z6", "-N1[1,1]", -22.3544, 19.9195),
    ("z7", "-N2[1,0]", -5.0228, 5.0228),
)


@dataclass(frozen=True)
class TableOne:
    """Rows (dicts: variable, entry, reached_lower/upper, lower, upper, [paper_lower/upper, note]),
    and summary lines. ``text`` for people, ``to_dict``/``to_json`` for files."""

    title: str
    rows: tuple
    notes: tuple
    paper: bool

    @property
    def text(self) -> str:
        head = f"{'var':<4} {'entry':<10} {'reached lo':>11} {'reached hi':>11} {'lower':>11} {'upper':>11}"
        if self.paper:
            head += f" | {'paper lo':>10} {'paper hi':>10} | note"
        lines = [self.title, head, "-" * len(head)]
        for r in self.rows:
            s = (f"{r['variable']:<4} {r['entry']:<10} {r['reached_lower']:>11.4f} {r['reached_upper']:>11.4f} "
                 f"{r['lower']:>11.4f} {r['upper']:>11.4f}")
            if self.paper:
                s += f" | {r['paper_lower']:>10.4f} {r['paper_upper']:>10.4f} | {r['note']}"
            lines.append(s)
        lines.extend(self.notes)
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.text

    def to_dict(self) -> dict:
        return {"title": self.title, "rows": [dict(r) for r in self.rows], "notes": list(self.notes),
                "paper": self.paper}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def write(self, path) -> None:
        """Write the table: JSON when ``path`` ends in .json, text otherwise (atomic)."""
        from .._io import atomic_write_text
        path = str(path)
        atomic_write_text(path, self.to_json() + "\n" if path.endswith(".json") else self.text + "\n")


def _paper_note(lo, hi, plo, phi) -> str:
    """Compare the paper's [plo, phi] with the reached range [lo, hi]."""
    parts = []
    if plo > lo:
        parts.append(f"paper excludes reached [{lo:.4f}, {plo:.4f})")
    if phi < hi:
        parts.append(f"paper excludes reached ({phi:.4f}, {hi:.4f}]")
    ratio = (phi - plo) / (hi - lo)
    if plo <= lo and phi >= hi:
        parts.append("paper contains the range" + (f", {ratio:.3f}x wider than needed" if ratio > 1.0005 else ""))
    elif ratio > 1.001:
        parts.append(f"and is {ratio:.2f}x as wide")
    return "; ".join(parts)


def table_one(bounds, paper: bool = False) -> TableOne:
    """Table I of ``bounds`` (:class:`SectorBounds`). ``paper=True``: add the paper's
    values; only for the RR arm's 7 scheduled entries (raises InputError otherwise)."""
    from .bounds import SectorBounds
    if not isinstance(bounds, SectorBounds):
        raise InputError(f"table_one: bounds must be SectorBounds, got {type(bounds).__name__}")
    idx = {nm: k for k, nm in enumerate(bounds.names)}
    if paper:
        if set(idx) != {e for _, e, _, _ in PAPER_TABLE_ONE}:
            raise InputError("table_one: paper=True needs the RR arm's 7 scheduled entries "
                             f"({', '.join(e for _, e, _, _ in PAPER_TABLE_ONE)}); got {', '.join(bounds.names)}")
        order = [(v, idx[e], plo, phi) for v, e, plo, phi in PAPER_TABLE_ONE]
    else:
        order = [(f"z{k + 1}", k, None, None) for k in range(bounds.p)]
    rows, excl, wider = [], [], []
    for var, k, plo, phi in order:
        lo, hi = float(bounds.refined_lower[k]), float(bounds.refined_upper[k])
        row = {"variable": var, "entry": bounds.names[k], "reached_lower": lo, "reached_upper": hi,
               "lower": float(bounds.lower[k]), "upper": float(bounds.upper[k]),
               "sampled_lower": float(bounds.sampled_lower[k]), "sampled_upper": float(bounds.sampled_upper[k])}
        if paper:
            row.update(paper_lower=plo, paper_upper=phi, note=_paper_note(lo, hi, plo, phi),
                       paper_excludes_reached=bool(plo > lo or phi < hi),
                       paper_width_ratio=float((phi - plo) / (hi - lo)))
            if row["paper_excludes_reached"]:
                excl.append(var)
            if row["paper_width_ratio"] > 1.5:
                wider.append(f"{var} ({row['paper_width_ratio']:.2f}x)")
        rows.append(row)
    how = ("proven: enclosures, no margin" if bounds.proven else
           f"searched: margin {100 * bounds.margin:.3g}% of span")
    title = (f"Table I: sector bounds of -N1, -N2 for {bounds.robot_name or 'the robot'} "
             f"({bounds.samples} samples, seed {bounds.seed}, {how})")
    if bounds.proven:
        notes = ["reached = refined extremes (attained in the domain); lower/upper = the proof's enclosure "
                 f"({bounds.proof})"]
    else:
        notes = ["reached = refined extremes (attained in the domain); lower/upper include the margin "
                 f"max(floor {100 * (bounds.margin_floor or 0):g}%, {bounds.margin_factor or 0:g} x the largest "
                 f"adversarial excess {100 * bounds.largest_excess:.3g}%) of the span; {bounds.proof}"]
    if len(bounds.const_entries):
        cs = ", ".join(f"-N{m + 1}[{i},{j}] = {v:.6g}" for (m, i, j), v in zip(bounds.const_entries,
                                                                              bounds.const_values))
        notes.append(f"constant (not scheduled): {cs}")
    if bounds.validate:
        notes.append(f"validation: {bounds.validation_outside} of {bounds.validate} held-out samples outside "
                     f"the bounds ({bounds.validation_outside_refined} outside the reached range)")
    notes.append(f"refinement widened the sampled bounds by a median {100 * bounds.widening_median:.2f}% "
                 f"(max {100 * bounds.widening_max:.2f}%) of the span")
    if bounds.adversarial_rounds:
        notes.append(f"adversarial pass ({bounds.adversarial_starts} random starts per bound, "
                     f"{bounds.adversarial_rounds} round(s)): largest excess beyond the refinement "
                     f"{100 * bounds.largest_excess:.3g}% of the span")
    if paper:
        notes.append("paper's Table I excludes values the arm reaches for: " + (", ".join(excl) or "none"))
        notes.append("paper's Table I is much wider than needed for: " + (", ".join(wider) or "none"))
    return TableOne(title=title, rows=tuple(rows), notes=tuple(notes), paper=bool(paper))
