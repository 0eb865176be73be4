"""ismpc-gen: certified integral sliding-mode parallel controllers from nonlinear plant models.

The pipeline (the paper's Algorithm 2), one module per stage, each a function from one frozen
record to the next:

    spec -> model -> bounds -> synthesis -> design -> simulate -> render -> verify

No stage imports a later one; :mod:`ismpc_gen.cli` imports them all.
"""

__version__ = "0.1.0"
