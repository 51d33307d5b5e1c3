"""The on-board runtime: local controllers (NumPy only; never imports torch) and the edge process."""
