"""The commissioning page and Prometheus metrics (``[outputs.web]``): see docs/web.md."""
