"""gatewayd tests: a regular package, so an installed top-level `tests` package (eds-utils ships one)
cannot shadow it."""
