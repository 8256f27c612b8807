"""`python -m gatewayd ...` is the `gatewayd` console script."""

from gatewayd.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
