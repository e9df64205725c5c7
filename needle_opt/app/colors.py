"""One colour per role, for every figure and the 3D viewer.

A reader who learnt "the smoothed plan is blue" on one figure must find it blue on the next, so the
matplotlib figures (:mod:`needle_opt.app.plotting`, the studies) and the HTML viewer
(:mod:`needle_opt.app.view`) take their colours from here and nowhere else.
"""

from __future__ import annotations

__all__ = ["ROLE", "OBSTACLE_SHADES", "obstacle_color", "controller_color", "CONTROLLER"]

#: Colour of each thing a figure draws (hex, colour-blind-safe Okabe–Ito hues where it matters).
ROLE: dict[str, str] = {
    "seed": "#e69f00",  # the RRT seed: orange
    "plan": "#0072b2",  # the smoothed (or followed) plan: blue
    "planned": "#000000",  # the reference a closed-loop trial follows: black (dashed)
    "true": "#d55e00",  # the true needle tip: vermilion
    "estimated": "#009e73",  # the filter's estimate: bluish green
    "measured": "#7f7f7f",  # measured tip positions: grey
    "obstacle": "#9a7fb0",  # obstacles when drawn in one colour (faded context)
    "entry_zone": "#2ca02c",  # where the insertion may start: green
    "target": "#cc0000",  # the target point: red
    "target_region": "#555555",  # the region random targets are drawn from
    "workspace": "#bbbbbb",
}

#: Muted shades for telling obstacles apart (none of them is a role colour above).
OBSTACLE_SHADES: tuple[str, ...] = (
    "#a6761d",
    "#b07aa1",
    "#9c9ede",
    "#8c6d31",
    "#bcbd22",
    "#e7969c",
    "#7b4173",
    "#6b6ecf",
    "#d6616b",
    "#637939",
    "#ce6dbd",
    "#843c39",
)

#: Colour of each controller in comparisons (the same in every study figure; none is a role colour).
CONTROLLER: dict[str, str] = {
    "lookahead": "#56b4e9",  # look-ahead law (L > 0): sky blue
    "lookdown": "#999999",  # look-ahead law with L = 0 ("look-down"): grey
    "literal": "#8c564b",  # the paper's Alg. 2 taken literally: brown
    "mpc": "#cc79a7",  # receding-horizon controller: reddish purple
    "paper": "#cccccc",  # published numbers
}


def obstacle_color(index: int) -> str:
    """Shade of the ``index``-th obstacle of a scene (cycles)."""
    return OBSTACLE_SHADES[index % len(OBSTACLE_SHADES)]


def controller_color(name: str) -> str:
    """Colour of a controller by its display name (``"MPC N=10"``, ``"look-ahead L=0"``, ...)."""
    key = name.lower().replace(" ", "")
    if "mpc" in key or "receding" in key:
        return CONTROLLER["mpc"]
    if "literal" in key:
        return CONTROLLER["literal"]
    if "paper" in key:
        return CONTROLLER["paper"]
    if key.endswith("l=0") or "l=0." in key or "l=0mm" in key:
        return CONTROLLER["lookdown"]
    return CONTROLLER["lookahead"]
