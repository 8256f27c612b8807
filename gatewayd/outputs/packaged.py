"""The generated device description files shipped inside the package (``gatewayd/data/``).

A gateway installed from a wheel has no ``docs/`` directory, so the CANopen EDS and the J1939 DBC a
master or a CAN tool needs are package data: `EDS_PATH` and `DBC_PATH` are where the installed copies
are (the daemon's log names the EDS path), and ``gatewayd canopen-docs --output DIR`` /
``gatewayd j1939-dbc --output FILE`` write fresh ones anywhere. Both files are generated from the one
object dictionary (`outputs.canopen.od`) and message table (`outputs.j1939.messages`); a test checks the
packaged copies are current.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

EDS_NAME = "gatewayd.eds"
DBC_NAME = "gatewayd-j1939.dbc"
DATA_DIR = Path(str(files("gatewayd") / "data"))
EDS_PATH = DATA_DIR / EDS_NAME
DBC_PATH = DATA_DIR / DBC_NAME
REGENERATE = (f"gatewayd canopen-docs --eds gatewayd/data/{EDS_NAME} && "
              f"gatewayd j1939-dbc --output gatewayd/data/{DBC_NAME}")
