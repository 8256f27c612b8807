"""`python -m gatewayd ...` is the `gatewayd` console script."""

from gatewayd.cli import main

raise SystemExit(main())
