"""mmctl's version (a leaf module: importing it imports nothing else of mmctl)."""

__version__ = "0.1.0"
