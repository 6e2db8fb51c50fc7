"""The configuration: the scenario schema (the only place a default or a range lives), its
loading, the service's settings and the one builder that turns a validated scenario into a
running loop on the simulator or the hardware (docs/architecture.md)."""
