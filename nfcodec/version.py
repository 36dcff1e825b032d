"""The package version, in a module of its own so that every layer can name it
without importing the package (and so everything in it) from below."""

__version__ = "0.9.8"
