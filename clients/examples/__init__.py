"""Example programs using geomdet.clients."""
