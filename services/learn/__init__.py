"""The torch side of the learned policies: network definitions and their export to NumPy.

Ground floor, beside the others: only training (``services/train``) and ``cloud_server`` import
it, never ``edge_agent`` (the edge runs the exported ``.npz`` weights with NumPy alone, see
``edge_agent/gru_net.py``).
"""
