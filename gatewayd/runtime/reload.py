"""SIGHUP and protocol writes: re-read the config file (on a thread), refuse an invalid one, apply a
valid one, rebuilding only what its changed sections need. `Reloads` is the daemon's part that does
it; `gatewayd.runtime.daemon.Daemon` is its only user (it provides the attributes declared below).

Every RELOADING=1 is answered by READY=1 (refused or applied, even when the reload raised); a reload
re-reads the calibration store when the file changed on disk (`gatewayd calibrate import`); a reload
whose new ``[sensor]`` does not open goes back to the sensor that ran (`_keep_previous_sensor`).
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gatewayd.config.load import ConfigError, load_config
from gatewayd.config.schema import Config
from gatewayd.config.statedir import StateDirError, resolve_state_dir
from gatewayd.outputs import REGISTRY, build_outputs
from gatewayd.runtime.logs import LogAggregator, set_log_level
from gatewayd.runtime.storage import check_state_dir

if TYPE_CHECKING:
    from gatewayd.commands import CommandLayer
    from gatewayd.pipeline import Pipeline
    from gatewayd.profiles.stage import ProfileStage
    from gatewayd.runtime.fanout import OutputRunner
    from gatewayd.runtime.status import DaemonStats
    from gatewayd.runtime.systemd import Notifier

log = logging.getLogger("gatewayd.daemon")
_REFUSALS = LogAggregator(log, window_s=10.0)

# profiles: the daemon's own stage, reconfigured in place (alarm states and latches kept)
_NOT_PIPELINE = frozenset({"gateway", "outputs", "daemon", "profiles"})


def pipeline_changes(old: Config, new: Config) -> list[str]:
    """Changed sections the pipeline depends on (all but identity, outputs and supervision)."""
    return [f.name for f in fields(Config)
            if f.name not in _NOT_PIPELINE and getattr(old, f.name) != getattr(new, f.name)]


class Reloads:
    """The daemon's reload part (see the module docstring)."""

    config: Config
    config_path: Path | None
    stats: DaemonStats
    notifier: Notifier
    commands: CommandLayer
    profiles: ProfileStage
    pipeline: Pipeline | None
    driver: Any
    runners: list[OutputRunner]
    _previous_sensor: Any
    _restart_sensor: bool
    _reload_lock: asyncio.Lock
    _fixed_outputs: Any
    _status_text: Any
    _wake_up: Any
    _spawn: Any
    _start_outputs: Any
    _reload_calibration_store: Any

    async def reload(self) -> bool:
        """SIGHUP: re-read the config file; refuse an invalid one, apply a valid one. True if applied."""
        async with self._reload_lock:
            if self.config_path is None:
                log.info("SIGHUP: running on the embedded default configuration (no file): nothing to reload")
                return False
            self.notifier.reloading()
            try:
                return await self._reload_file(self.config_path)
            except Exception as exc:  # never a crash, never RELOADING=1 without READY=1
                self.stats.reloads_refused += 1
                log.error("reload refused, the running configuration stays: %s: %s", type(exc).__name__, exc)
                return False
            finally:
                self._reload_done()

    async def _reload_file(self, path: Path) -> bool:
        try:
            # parsed on a thread: a big or deeply nested file must not stall the loop (Modbus, CAN)
            loaded = await asyncio.to_thread(load_config, path)
            loaded = resolve_state_dir(loaded, announce=False)
        except (ConfigError, StateDirError) as exc:
            self.stats.reloads_refused += 1
            problems = "; ".join(str(p) for p in getattr(exc, "problems", ())) or str(exc)
            # a SIGHUP storm on the same bad file: the first refusal logged, the repeats summed up
            _REFUSALS.log(logging.ERROR, problems, "reload refused, the running configuration stays: %s",
                          problems)
            return False
        new = self.commands.rebase(loaded)
        changed = self.apply(new)
        self.stats.reloads += 1
        reloaded_store = await self._reload_calibration_store()
        log.info("reloaded %s: %s%s", path, ", ".join(changed) + " changed" if changed else "no change",
                 "; calibration store re-read" if reloaded_store else "")
        return True

    def _reload_done(self) -> None:
        """READY=1 ends every reload for systemd (RELOADING=1 without it leaves the unit 'reloading')."""
        self.notifier.ready(self._status_text())

    def apply(self, new: Config) -> list[str]:
        """Switch to ``new``, rebuilding only what its changed sections need; returns their names."""
        old = self.config
        changed = [f.name for f in fields(Config) if getattr(old, f.name) != getattr(new, f.name)]
        self.config = new
        if "gateway" in changed:
            set_log_level(new.gateway.log_level)
            if new.gateway.state_dir != old.gateway.state_dir:
                check_state_dir(new.gateway.state_dir)
        if "profiles" in changed or "slope" in changed:
            self.profiles.reconfigure(new.profiles, new.slope)
        if "sensor" in changed:
            if self._previous_sensor is None and self.driver is not None:
                self._previous_sensor = old.sensor  # kept if the new one does not open
            self._restart_sensor = True  # the sensor task closes and re-opens, with a new pipeline
            self._wake_up()
        elif pipeline_changes(old, new) and self.pipeline is not None:
            # keeps a runtime calibration in progress and the learnt gyro bias across slope writes
            self.pipeline.reconfigure(new)
        if "outputs" in changed and self._fixed_outputs is None:
            self._spawn(self._rebuild_outputs(old, new), "outputs-rebuild")
        return changed

    async def _rebuild_outputs(self, old: Config, new: Config) -> None:
        """Restart the outputs whose table changed; the others keep running untouched."""
        changed = {n for n in REGISTRY if getattr(old.outputs, n, None) != getattr(new.outputs, n, None)}
        for r in [r for r in self.runners if r.name in changed]:
            await r.stop()
        self.runners = [r for r in self.runners if r.name not in changed]
        self._start_outputs(build_outputs(new.outputs, only=changed))

    def _keep_previous_sensor(self, exc: BaseException) -> None:
        """A reload's new [sensor] does not open: back to the one that ran (opened at the next turn)."""
        prev, self._previous_sensor = self._previous_sensor, None
        self.stats.reloads_refused += 1
        log.error("reload refused for [sensor]: the new sensor does not open (%s); the previous sensor "
                  "(%s on %s) stays", exc, prev.chip, prev.bus.kind)
        self.config = replace(self.config, sensor=prev)
        self.commands.base = replace(self.commands.base, sensor=prev)
