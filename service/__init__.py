"""The zenoh perception service (`geomdet serve`)."""
