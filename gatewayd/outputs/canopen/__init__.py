"""CANopen CiA 410 inclinometer device: object dictionary (`od`), EDS (`eds`), device (`node`).

Kept import-light: the schema imports `settings` from here, and python-can/canopen load only when
the output is enabled.
"""
