"""shieldkit: safety verification and control synthesis for learning controllers."""

__version__ = "0.1.0"
