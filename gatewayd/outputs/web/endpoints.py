"""Re-export: every output's endpoint is described once, in `gatewayd.outputs.endpoints`."""

from gatewayd.outputs.endpoints import endpoints as endpoints  # the web server imports it from here
