"""The version of gaft, recorded in every exported probe and detector bundle."""

__version__ = "0.1.0"
