"""How each method looks in figures and tables: its colour and its label."""

from __future__ import annotations

import hashlib

METHOD_COLORS: dict[str, str] = {"sac": "#0072B2", "slack": "#D55E00", "fixed": "#555555", "sb3-sac": "#009E73"}
"""Okabe–Ito blue for SAC, vermillion for the proposal (colour-blind safe, distinct in greyscale); grey for the
fixed-impedance baseline of the variable-impedance task; bluish green for an imported Stable-Baselines3 SAC."""
METHOD_LABELS: dict[str, str] = {"sac": "SAC", "slack": "Slack (proposal)", "fixed": "Fixed",
                                  "sb3-sac": "SB3 SAC (imported)"}
EXTRA_COLORS = ("#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#F0E442")
REFERENCE_COLOR = "#555555"


def method_color(method: str) -> str:
    """The method's fixed colour (an unknown method gets a stable one from its name)."""
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    return EXTRA_COLORS[int(hashlib.sha1(method.encode()).hexdigest(), 16) % len(EXTRA_COLORS)]


def method_label(method: str) -> str:
    """The method's display label."""
    return METHOD_LABELS.get(method, method)
