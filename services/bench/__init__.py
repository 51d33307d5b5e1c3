"""Benchmark helpers (``cdc bench ...``): reference implementations we compare against.

Nothing here is imported by the simulator itself; optional dependencies (POGEMA) load lazily.
"""
