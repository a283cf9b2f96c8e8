"""Plain colour names for RGB values (for captions), by hue, saturation and value."""

from __future__ import annotations

import colorsys

import numpy as np


def colour_name(rgb: np.ndarray | tuple[int, int, int]) -> str:
    """A basic English colour name for one uint8 (3,) RGB colour, e.g. ``(120, 80, 40) -> "brown"``."""
    r, g, b = (float(c) / 255.0 for c in np.asarray(rgb).reshape(3))
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    hue = h * 360.0
    if v < 0.18:
        return "black"
    if s < 0.16 or (s < 0.25 and v < 0.35):
        if v > 0.82:
            return "white"
        if v > 0.6:
            return "light grey"
        if v > 0.35:
            return "grey"
        return "dark grey"
    if 18.0 <= hue < 50.0 and s < 0.4 and v > 0.6:
        return "beige"
    if hue < 15.0 or hue >= 345.0:
        return "dark red" if v < 0.45 else ("pink" if s < 0.45 else "red")
    if hue < 45.0:
        return "brown" if v < 0.65 else "orange"
    if hue < 70.0:
        return "olive" if v < 0.5 else "yellow"
    if hue < 165.0:
        return "dark green" if v < 0.4 else "green"
    if hue < 195.0:
        return "teal"
    if hue < 255.0:
        return "navy blue" if v < 0.4 else "blue"
    if hue < 290.0:
        return "purple"
    return "pink" if v > 0.6 else "purple"
