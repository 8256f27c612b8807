"""gatewayd tests (a regular package: an installed top-level `tests` package, e.g. from eds-utils, must not shadow it)."""
