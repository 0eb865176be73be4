"""The pure-Python backend: one module, always in double precision."""

from .config import PythonBackend

BACKEND = PythonBackend()

__all__ = ["BACKEND", "PythonBackend"]
