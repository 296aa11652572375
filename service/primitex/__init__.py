"""Primitex: markerless facial motion capture by projecting plates into a rig's texture space."""

__version__ = "0.1.0"
