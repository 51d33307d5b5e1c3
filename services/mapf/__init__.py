"""Lifelong MAPF core: maps, environment, kernel, arbitration, heuristics, planners."""
