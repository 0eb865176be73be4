"""Exceptions. Each carries the field (or LMI) it is about and, where useful, a suggestion.

Exit codes of the command line (:data:`EXIT_CODES`; a script may rely on them):

====  ==========================================================================================
code  meaning
====  ==========================================================================================
0     success (``certify``: certified for the plant)
1     a check failed: ``check`` found differences, ``verify`` a failing step, ``montecarlo`` a
      start of the certified set that left X x U or did not converge, ``simulate`` a trajectory
      that left X x U (or an integrator failure)
2     bad input: a spec, a design.json, a bounds file or an argument (:class:`InputError` and
      subclasses), an output path that cannot be written, a missing tool
      (:class:`ToolchainError`); ``certify``: not certified
3     infeasible design: no certified solution of the LMIs (:class:`InfeasibleError`)
4     ``certify``: certified for the given eps only (the eps are not proved for the plant)
70    internal error: a bug of the tool (please report it with the ``--debug`` traceback)
130   interrupted (Ctrl-C); nothing was written
====  ==========================================================================================

No traceback is printed unless ``--debug`` (which keeps the exit code).
"""

from __future__ import annotations

#: Exit code -> meaning (the table above), for the documentation and ``ismpc-gen -h``.
EXIT_CODES: dict[int, str] = {
    0: "success (certify: certified for the plant)",
    1: "a check failed (check: differences; verify: a failing step; montecarlo: unsound; "
       "simulate: left X x U)",
    2: "bad input (spec, design.json, bounds file, argument, output path; certify: not "
       "certified)",
    3: "infeasible design (no certified LMI solution)",
    4: "certify: certified for the given eps only",
    70: "internal error (a bug: rerun with --debug and report the traceback)",
    130: "interrupted; nothing was written",
}
EXIT_OK, EXIT_FAILED_CHECK, EXIT_BAD_INPUT, EXIT_INFEASIBLE = 0, 1, 2, 3
EXIT_INTERNAL, EXIT_INTERRUPTED = 70, 130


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
    to couple the two; None otherwise); ``eps_margin`` the design search's closest miss: the
    largest k in [0, 1] with Theorem 2 feasible at k times its eps (None when not measured),
    and ``eps_margin_hi`` where it was found infeasible (:func:`tolerated` words the two);
    ``attempt_rows`` the same attempts as records (``ismpc_gen.synthesis.Attempt``).
    """

    exit_code = 3

    def __init__(self, message: str, *, table=None, field: str | None = None,
                 hint: str | None = None, attempts=None, fastest: float | None = None,
                 eps_margin: float | None = None, attempt_rows=None,
                 eps_margin_hi: float | None = None):
        super().__init__(message, field=field, hint=hint)
        self.table = list(table or [])
        self.attempts = list(attempts or [])
        self.attempt_rows = tuple(attempt_rows or ())
        self.fastest: float | None = fastest
        self.eps_margin: float | None = eps_margin
        self.eps_margin_hi: float | None = eps_margin_hi


def tolerated(k: float, k_hi: float | None) -> str:
    """What the eps-margin bisection measured, as words: ``"tolerates 9.77% of its eps
    (infeasible at 19.5%)"``, or, when no tried fraction was feasible, ``"tolerates less than
    0.0244% of its eps (below the search's resolution)"`` -- never the resolution's floor read
    as a measurement."""
    if k_hi is None or k >= k_hi:
        return f"tolerates {100 * k:.3g}% of its eps"
    if k <= 0.0:
        return (f"tolerates less than {100 * k_hi:.3g}% of its eps (below the search's "
                "resolution)")
    return f"tolerates {100 * k:.3g}% of its eps (infeasible at {100 * k_hi:.3g}%)"


class ToolchainError(IsmpcError):
    """A compiler, emulator or other external tool is missing or failed."""

    exit_code = 2


def did_you_mean(word: object, choices, *, known: str = "Known") -> str:
    """A hint for an unknown ``word``: ``"Did you mean 'x'? Known: a, b, c"``.

    Parameters
    ----------
    word
        What the user wrote.
    choices
        The valid words (any iterable of str).
    known
        The label of the list of valid words (``"Known keys"``, ``"Valid names"``...).

    Returns
    -------
    str
        The closest valid words (:func:`difflib.get_close_matches`), if any, then all of them.
    """
    import difflib

    valid = sorted({str(c) for c in choices})
    close = difflib.get_close_matches(str(word), valid, n=3, cutoff=0.6)
    lead = ""
    if close:
        lead = "Did you mean " + " or ".join(repr(c) for c in close) + "? "
    return f"{lead}{known}: {', '.join(valid)}"
