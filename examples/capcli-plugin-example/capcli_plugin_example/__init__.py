"""capcli's worked plugin example (docs/extending.md): an architecture and an environment from outside capcli."""

__version__ = "0.1.0"
