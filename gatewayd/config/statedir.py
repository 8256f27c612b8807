"""Which state directory a run uses: the configured ``gateway.state_dir``, or, when that is the default
(/var/lib/gatewayd) and this user cannot write there (a non-root user beside a packaged install), the
per-user one ($XDG_STATE_HOME/gatewayd or ~/.local/state/gatewayd). One rule for the daemon, the CLI
and `gatewayd replay` (which reads the calibration store of the configured part)."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import TYPE_CHECKING

from gatewayd.config.schema import GatewaySettings
from gatewayd.persist import usable_dir, user_state_dir

if TYPE_CHECKING:
    from gatewayd.config.schema import Config

log = logging.getLogger("gatewayd.daemon")

DEFAULT_STATE_DIR = GatewaySettings().state_dir


class StateDirError(Exception):
    """A configured state directory that cannot be used (exit 2)."""


def resolve_state_dir(cfg: Config, *, announce: bool = True) -> Config:
    """``cfg`` with the state directory it can use (see the module docstring); StateDirError otherwise."""
    configured = cfg.gateway.state_dir
    why = usable_dir(configured)
    if why is None:
        return cfg
    if configured != DEFAULT_STATE_DIR:
        raise StateDirError(f"gateway.state_dir = {configured!r} {why}: set a directory this user "
                            "(or the service's StateDirectory=) can write")
    fallback = user_state_dir()
    why_user = usable_dir(fallback)
    if why_user is not None:
        raise StateDirError(f"state directory {configured} (default) {why}, and the per-user {fallback} "
                            f"{why_user}: set gateway.state_dir")
    if announce:
        log.warning("state directory %s (default) %s: using the per-user %s (set gateway.state_dir to "
                    "choose)", configured, why, fallback)
    return replace(cfg, gateway=replace(cfg.gateway, state_dir=str(fallback)))
