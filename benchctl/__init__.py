"""benchctl: control software for a pyramid-WFS adaptive-optics bench and its simulated twin."""

__version__ = "0.1.0"
