"""lift3dvla: Lift3D-VLA as a Lightning experiment framework (see README.md)."""

__version__ = "0.1.0"
