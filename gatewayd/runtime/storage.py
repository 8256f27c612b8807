"""The daemon's state directory: where it is, and what happens when writing to it fails.

Where: the configured ``gateway.state_dir``; when it is the default (/var/lib/gatewayd, i.e. not
configured) and this user cannot write there (a non-root user beside a packaged install), the
per-user directory ($XDG_STATE_HOME/gatewayd or ~/.local/state/gatewayd), said once in the log. A
configured directory that cannot be used is one clear line and exit 2 (`StateDirError`).

Failures: a calibration save that fails (disk full, read-only file system) is a **storage fault**,
not a sensor fault: the record stays applied and valid, the outputs keep their data, the fault is
counted (kind ``storage``) and shown in the status (``counters.storage_fault``), logged as a WARNING
once, and the save is retried with backoff until it goes through. A save that finds the file
changed on disk (`gatewayd calibrate import` while the daemon runs) writes nothing: the daemon
re-reads the file instead (`gatewayd.calibration.store` decides, this module acts).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gatewayd.calibration import store
from gatewayd.persist import remove_orphans

if TYPE_CHECKING:
    from gatewayd.calibration.stage import CalibrationStage
    from gatewayd.calibration.store import CalibrationRecord
    from gatewayd.config.schema import Config
    from gatewayd.runtime.status import DaemonStats
    from gatewayd.runtime.systemd import Notifier
    from gatewayd.runtime.worker import Worker

log = logging.getLogger("gatewayd.daemon")

RETRY_FIRST_S = 1.0  # wall s before the first retry of a failed save, doubling
RETRY_MAX_S = 60.0


def check_state_dir(path: str) -> bool:
    """Create the state directory if it is missing (systemd's StateDirectory= does it for the unit; a
    hand-started daemon does it here); log and carry on without saved state if that is not possible."""
    p = Path(path)
    if not p.exists():
        with contextlib.suppress(OSError):
            p.mkdir(mode=0o750, parents=True)
            log.info("state directory %s (gateway.state_dir) created", path)
    if p.is_dir() and os.access(p, os.W_OK | os.X_OK):
        return True
    why = "does not exist" if not p.exists() else \
        ("is not a directory" if not p.is_dir() else "is not writable")
    log.warning("state directory %s (gateway.state_dir) %s: continuing without saved state", path, why)
    return False


class StorageFaults:
    """The daemon's part that installs the store's save hook and retries failed saves."""

    config: Config
    stats: DaemonStats
    notifier: Notifier
    storage_fault: str | None
    _worker: Worker
    _status_text: Any
    _spawn: Any
    calibration_stage: Any

    def _start_storage(self, loop: asyncio.AbstractEventLoop) -> None:
        self._storage_loop = loop
        self._pending_save: tuple[str, CalibrationRecord] | None = None
        self._retry_task: asyncio.Task[None] | None = None
        self._retry_in_s = RETRY_FIRST_S
        for orphan in remove_orphans(self.config.gateway.state_dir):
            log.info("removed %s: the temp file of a write that never finished (killed or power cut)", orphan)
        store.set_save_hook(self)

    def _stop_storage(self) -> None:
        store.set_save_hook(None)
        if self._retry_task is not None:
            self._retry_task.cancel()

    # --- the hook (any thread) ----------------------------------------------------------------------

    def save_failed(self, state_dir: str, record: CalibrationRecord, exc: OSError) -> None:
        self._storage_loop.call_soon_threadsafe(self._save_failed, state_dir, record, exc)

    def save_conflict(self, state_dir: str) -> None:
        self._storage_loop.call_soon_threadsafe(self._save_conflict, state_dir)

    def saved(self, state_dir: str) -> None:
        self._storage_loop.call_soon_threadsafe(self._saved, state_dir)

    # --- on the loop --------------------------------------------------------------------------------

    def _save_failed(self, state_dir: str, record: CalibrationRecord, exc: OSError) -> None:
        self._pending_save = (state_dir, record)
        text = f"calibration save to {store.store_path(state_dir)} failed: {exc.strerror or exc}"
        if self.storage_fault is None:
            self.stats.count_fault("storage")
            log.warning("storage fault: %s; the calibration stays applied (results valid), retrying the "
                        "save in %g s with backoff", text, self._retry_in_s)
        else:
            log.debug("storage fault goes on: %s", text)
        self.storage_fault = text
        self.notifier.status(self._status_text())
        if self._retry_task is None or self._retry_task.done():
            self._retry_task = asyncio.get_running_loop().create_task(self._retry_save(), name="save-retry")

    async def _retry_save(self) -> None:
        while self._pending_save is not None:
            await asyncio.sleep(self._retry_in_s)
            self._retry_in_s = min(self._retry_in_s * 2, RETRY_MAX_S)
            pending, self._pending_save = self._pending_save, None
            if pending is None:
                return
            with contextlib.suppress(Exception):
                await asyncio.to_thread(store.save, *pending)  # the hook reports the outcome
            await asyncio.sleep(0)  # let the hook's call_soon_threadsafe callbacks run

    def _saved(self, state_dir: str) -> None:
        if self.storage_fault is not None:
            log.info("storage fault cleared: calibration saved to %s", store.store_path(state_dir))
            self.storage_fault = None
            self.stats.recoveries += 1
            self._retry_in_s = RETRY_FIRST_S
            self.notifier.status(self._status_text())

    def _save_conflict(self, state_dir: str) -> None:
        self._pending_save = None  # the file on disk wins: it was written on purpose
        if self.storage_fault is not None:
            self.storage_fault = None
        log.warning("%s changed on disk since the daemon read it (e.g. `gatewayd calibrate import`): not "
                    "overwritten; re-reading it", store.store_path(state_dir))
        self._spawn(self._reload_calibration_store(force=True), "store-reload")

    async def _reload_calibration_store(self, force: bool = False) -> bool:
        """Re-read calibration.json into the running stage when it changed on disk (SIGHUP, a conflict)."""
        stage: CalibrationStage | None = self.calibration_stage()
        if stage is None or (not force and not store.changed_on_disk(self.config.gateway.state_dir)):
            return False
        try:
            await self._worker.call(stage.load_store, timeout=5.0)
        except Exception as exc:  # a stage that cannot re-read keeps what it has
            log.error("calibration store re-read failed: %r", exc)
            return False
        return True
