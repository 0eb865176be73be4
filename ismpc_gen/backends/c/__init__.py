"""The C99 backend: library, header, test program, CMake target and vector header."""

from .config import CBackend

BACKEND = CBackend()

__all__ = ["BACKEND", "CBackend"]
