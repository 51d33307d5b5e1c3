"""CDC-MAPF services: the shared domain core (ground floor) and the composing services (top floor)."""
