"""pide: control of a first-order PIDE with spatially-varying state delay.

The shared, middleware-free core lives here: the problem definition
(:mod:`pide.problem`), scenarios (:mod:`pide.scenario`), the safe expression
language used in scenario files (:mod:`pide.expr`), the paper's random
families (:mod:`pide.families`) and the in-process closed loop
(:mod:`pide.closed_loop`).
"""

__version__ = "0.1.0"
