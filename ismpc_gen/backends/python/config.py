"""Configuration of the pure-Python backend (templates in ``templates/python/``)."""

from __future__ import annotations

import keyword
from dataclasses import dataclass

from ..base import Backend, OutputFile
from .printer import PythonPrinter

PY_KEYWORDS = frozenset(keyword.kwlist) | frozenset(getattr(keyword, "softkwlist", []))
#: Identifiers the generated module defines at top level.
GENERATED_NAMES = frozenset({"math", "Controller"})


@dataclass(frozen=True)
class PythonBackend(Backend):
    """One dependency-free module with a ``Controller`` class."""

    name: str = "python"
    label: str = "Python"
    template_folder: str = "python"
    files: tuple[OutputFile, ...] = (
        OutputFile("ismpc.py.j2", "python/{prefix}.py", states_precision=False),)
    code_suffixes: tuple[str, ...] = (".py",)
    keywords: frozenset[str] = PY_KEYWORDS
    generated_names: frozenset[str] = GENERATED_NAMES

    def printer(self, precision: str) -> PythonPrinter:
        return PythonPrinter()
