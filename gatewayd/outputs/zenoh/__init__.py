"""The zenoh output: `settings` (``[outputs.zenoh]`` and its rules), `codec` (payloads, no zenoh
import), `session` (config and what one open session declares), `output` (the `Output`: tilt,
status, calibration and alarm keys), `queries` (queryables and commands), `cli` (`gatewayd zenoh`).

Importing the package does not import zenoh; `session`, `output` and `queries` do.
"""
