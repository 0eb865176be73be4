"""Exceptions. Each carries the field (or LMI) it is about and, where useful, a suggestion.

Exit codes used by the CLI: 0 success, 1 ``check`` found differences, 2 bad input
(:class:`InputError` and subclasses), 3 infeasible design (:class:`InfeasibleError`).
"""

from __future__ import annotations


class IsmpcError(Exception):
    """Base class of every error the tool reports without a traceback."""

    exit_code = 2

    def __init__(self, message: str, *, field: str | None = None, hint: str | None = None):
        self.field = field
        self.hint = hint
        self.message = message
        text = f"{field}: {message}" if field else message
        if hint:
            text = f"{text}. {hint}"
        super().__init__(text)


class InputError(IsmpcError, ValueError):
    """Bad input: a spec, a design.json or a command-line argument."""


class SpecError(InputError):
    """A spec failed validation; ``field`` names the offending key, e.g. ``region.x2``."""


class DesignFileError(InputError):
    """A design.json is malformed, of another schema, or edited so it no longer holds."""


class InfeasibleError(IsmpcError):
    """An LMI problem has no certified solution.

    ``table`` is a list of ``(label, slab, max_eig)`` rows for the per-LMI report;
    ``attempts`` the design search's lines; ``fastest`` the largest closed-loop eigenvalue
    modulus of the gains when Lemma 1 held and Theorem 2 failed (the synthesis stage sets it
    to couple the two; None otherwise).
    """

    exit_code = 3

    def __init__(self, message: str, *, table=None, field: str | None = None,
                 hint: str | None = None, attempts=None, fastest: float | None = None):
        super().__init__(message, field=field, hint=hint)
        self.table = list(table or [])
        self.attempts = list(attempts or [])
        self.fastest: float | None = fastest


class ToolchainError(IsmpcError):
    """A compiler, emulator or other external tool is missing or failed."""

    exit_code = 2
