"""An example controller plugin for CDC-MAPF (see README.md).

Deliberately empty: an edge process imports ``my_controller.edge`` only (NumPy and the
project's map types), never the cloud side or the registry.
"""
