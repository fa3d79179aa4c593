"""Scenario recipes on highway-env, one module per RiskBench scenario type.

Each of :mod:`interactive`, :mod:`collision`, :mod:`obstacle` and :mod:`non_interactive` holds
``RECIPES`` (a scene per road family), ``NUM_FRAMES`` and ``annotate`` (the type's label rule);
:mod:`episode` runs one of them into an annotated clip. :mod:`roads`, :mod:`traffic`,
:mod:`script` and :mod:`simulation` are the parts they share.
"""
