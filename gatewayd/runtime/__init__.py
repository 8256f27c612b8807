"""The runtime: the daemon that wires sensor -> pipeline -> outputs and supervises them.

`daemon` (lifecycle, sensor task, reload), `worker` (the blocking driver thread), `fanout` (one
mailbox and task per output), `faults` (fault episodes), `status` (counters, pushed status, the
`gatewayd status` socket, watchdog), `logs`, `systemd` (sd_notify).
"""
