"""Client library for the geomdet service: numpy + zenoh only."""
