"""pide: control of a first-order PIDE with spatially-varying state delay.

This package is the problem definition that every other layer builds on: the safe
expression language of scenario files (:mod:`pide.expr`), delay profiles and their
classes D1/D2 (:mod:`pide.delay`), the problem (:mod:`pide.problem`), scenarios and presets
(:mod:`pide.scenario`), the paper's random families (:mod:`pide.families`), grid norms
(:mod:`pide.norms`); the scenario flags of the command line are :mod:`pide_cli.scenario_args`.
It imports no middleware, no logging format and no other pide package.
"""

__version__ = "0.1.0"
