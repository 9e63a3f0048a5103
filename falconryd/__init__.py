"""falconryd — palm landing of a flapping-wing drone, as a real-time service."""

from falconryd.errors import FalconrydError

__all__ = ["FalconrydError", "__version__"]
__version__ = "0.1.0"
