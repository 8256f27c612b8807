"""`gatewayd calibrate ...`: show | reset | export FILE | import FILE | tumble | temperature.

``tumble`` guides a person through the multi-position calibration (4 positions about Z on an
IIS2ICLX, 6 on an ISM330DHCX): it says which position, waits for stillness, shows progress, refuses a
step in the wrong pose, and ends with residuals and quality; a GOOD or OK result is stored. For a
production fixture: ``--position NAME`` records one position per call (kept in
state_dir/tumble-session.json until all are done), ``--script FILE`` runs a list of positions
without prompts. On the emulator (``sensor.bus.kind = "emulator"``) the fixture is emulated too: the
emulated part is moved to each position (``--emulate-pose NAME`` puts it elsewhere, to try a wrong
step). The daemon reads the stored calibration at start (restart it, or SIGHUP-reload a change).

``temperature`` is the factory temperature run for a chamber (non-interactive, one call per point):
``--point`` records the still mean at the die temperature of now (``--pose NAME`` a tumble position,
for the sensitivity drift, which needs two poses or more), kept in state_dir/temperature-session.json;
``--fit`` fits per axis (two points: AN5551 eq. 11 exactly; more: the least-squares line) and writes
the coefficients into the stored calibration (eq. 12 then applies them). It fits only what the poses
can see (`TemperatureCalibration.report`): one pose gives the offset drift of the axes reading about
0 g and nothing for an axis reading +-1 g (its slope mixes offset and sensitivity drift: applying it
would make the device worse); the full procedure is the same temperatures in two poses 90 deg apart
(2-axis: ``--pose 0`` and ``--pose 90``; 3-axis: x_up, y_up, z_up), which the fit's output says.
On the emulator, ``--emulate-temperature C`` sets the die temperature (the chamber) and ``--pose``
moves the part.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

SESSION_FILE = "tumble-session.json"
TEMPERATURE_SESSION_FILE = "temperature-session.json"
STILL_STD_G = 0.002  # a step is taken once every axis' standard deviation over the dwell is below this


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="config file (default as for `run`)")
    # `calibrate show --config F` as well as `calibrate --config F show`: every action takes it too;
    # SUPPRESS keeps an action's absent --config from overwriting the one given before the action
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                        help="config file (default as for `run`)")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    sub.add_parser("show", parents=[common], help="print the stored calibration")
    sub.add_parser("reset", parents=[common], help="delete the stored calibration")
    p = sub.add_parser("export", parents=[common], help="write the stored calibration to FILE (- = stdout)")
    p.add_argument("file")
    p = sub.add_parser("import", parents=[common],
                       help="check FILE and store it as this sensor's calibration")
    p.add_argument("file")
    p = sub.add_parser("tumble", parents=[common], help="multi-position factory calibration")
    p.add_argument("--position", metavar="NAME", help="record only this position (fixture mode)")
    p.add_argument("--script", metavar="FILE", help="positions to record in order, one per line (- = stdin)")
    p.add_argument("--dwell", type=float, default=4.0, help="seconds averaged per position (default 4)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for stillness per step")
    p.add_argument("--emulate-pose", metavar="NAME", help="emulator only: put the part in this pose instead")
    p.add_argument("--restart", action="store_true", help="forget a half-done fixture session first")
    p = sub.add_parser("temperature", parents=[common],
                       help="factory temperature run: record points, then fit (chamber)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--point", action="store_true", help="record the still reading at the current temperature")
    g.add_argument("--fit", action="store_true", help="fit the recorded points and store the coefficients")
    g.add_argument("--restart", action="store_true", help="forget the recorded points")
    p.add_argument("--pose", default="fixed", help="tumble position of this point (default: fixed)")
    p.add_argument("--dwell", type=float, default=10.0, help="seconds averaged per point (default 10)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for stillness")
    p.add_argument("--emulate-temperature", type=float, metavar="C", help="emulator only: die temperature")


def main(args: argparse.Namespace) -> int:
    from gatewayd.calibration import store
    from gatewayd.cli import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, _load
    from gatewayd.config.statedir import StateDirError, resolve_state_dir

    cfg, _ = _load(args.config)
    try:
        # the directory the daemon uses: a non-root user beside a packaged install (/var/lib/gatewayd
        # root-only) finds the per-user store the daemon fell back to, not a bare [Errno 13]
        cfg = resolve_state_dir(cfg, announce=False)
    except StateDirError as exc:  # a configured directory this user cannot use: one line, exit 2
        print(f"calibrate {args.action}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    state = cfg.gateway.state_dir
    try:
        if args.action == "show":
            path = store.store_path(state)
            if not path.exists():
                print(f"no calibration stored ({path})")
                return EXIT_OK
            rec = store.load(state)
            print(store.dumps(rec) if rec else "", end="")
            return EXIT_OK
        if args.action == "reset":
            print("calibration deleted" if store.remove(state) else "no calibration stored")
            return EXIT_OK
        if args.action == "export":
            if args.file != "-" and (Path(args.file).is_dir() or not Path(args.file).parent.is_dir()):
                what = "is a directory" if Path(args.file).is_dir() else "its directory does not exist"
                print(f"calibrate export: {args.file}: {what}", file=sys.stderr)
                return EXIT_USAGE
            rec = store.load(state)
            if rec is None:
                print(f"no calibration stored ({store.store_path(state)})", file=sys.stderr)
                return EXIT_FAILURE
            text = store.dumps(rec)
            if args.file == "-":
                sys.stdout.write(text)
            else:
                Path(args.file).write_text(text, encoding="utf-8")
            return EXIT_OK
        if args.action == "import":
            source = Path(args.file)
            if source.is_dir():
                print(f"calibrate import: {source}: is a directory (expected a calibration JSON file, "
                      "as `calibrate export` writes)", file=sys.stderr)
                return EXIT_USAGE
            try:
                text = source.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                why = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
                print(f"calibrate import: {source}: cannot read: {why}", file=sys.stderr)
                return EXIT_USAGE
            try:
                rec = store.loads(text, args.file)
            except store.StoreError as exc:  # the user's file is bad input: exit 2 as for a bad config
                print(str(exc), file=sys.stderr)
                return EXIT_USAGE
            path = store.save(state, rec)
            print(f"imported {args.file}: {rec.method}, quality {rec.quality}, for {rec.sensor} -> {path}")
            return EXIT_OK
        if args.action == "tumble":
            return _tumble(cfg, args)
        if args.action == "temperature":
            return _temperature(cfg, args)
    except store.StoreError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_FAILURE
    except OSError as exc:
        print(f"calibrate {args.action}: {os_problem(exc, state)}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_USAGE


def os_problem(exc: OSError, state_dir: str) -> str:
    """One line naming the path and the problem (not a bare ``[Errno 13]``), and what to do about it."""
    where = exc.filename if exc.filename is not None else state_dir
    line = f"{where}: {exc.strerror or exc}"
    if isinstance(exc, PermissionError):
        line += (f" (gateway.state_dir = {state_dir} belongs to the service user: run as that user, "
                 "or give a config whose gateway.state_dir you may use)")
    return line


class _Sensor:
    """The configured sensor (real or emulated), plus the emulated fixture when there is one."""

    def __init__(self, cfg: Any, temperature_c: float | None = None) -> None:
        from gatewayd.sensors.open import bus_name, default_clock, make_driver, open_bus

        s = cfg.sensor
        self.fixture = None
        if s.bus.kind == "emulator":
            from gatewayd.calibration.fixture import Fixture
            from gatewayd.emulator import make_emulated_bus
            from gatewayd.emulator.errors import ErrorModel
            from gatewayd.emulator.physics import SensorPhysics
            from gatewayd.sensors.clock import ManualClock

            self.clock: Any = ManualClock()
            temp = s.emulator.temperature_c if temperature_c is None else temperature_c
            self.fixture = Fixture(temperature_c=temp)
            model = ErrorModel.from_name(s.emulator.errors, s.chip, s.emulator.seed)
            phys = SensorPhysics(self.fixture, model, seed=s.emulator.seed, lookahead_s=0.0)
            bus = make_emulated_bus(s, self.clock, phys)
        else:
            self.clock = default_clock(s)
            bus = open_bus(s, self.clock)
        self.driver = make_driver(s, bus, self.clock)
        self.info = self.driver.open()
        self.name = bus_name(s)

    def wait(self, seconds: float) -> None:
        if self.fixture is not None:
            self.clock.advance(seconds)
        else:
            time.sleep(seconds)

    def still_mean(self, dwell_s: float, timeout_s: float) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Mean of ``dwell_s`` of still samples (waiting up to ``timeout_s`` for stillness)."""
        waited = 0.0
        while True:
            batches = []
            t_end = waited + dwell_s
            while waited < t_end:
                self.wait(0.25)
                waited += 0.25
                b = self.driver.read_batch()
                if len(b):
                    batches.append(b)
            a = np.concatenate([b.accel_g for b in batches])
            k = self.info.accel_axes
            std = a[:, :k].std(axis=0)
            temps = [b.temperature_c for b in batches if math.isfinite(b.temperature_c)]
            if np.all(std < STILL_STD_G):
                return a.mean(axis=0), a.std(axis=0), a.shape[0], float(np.mean(temps)) if temps else math.nan
            if waited >= timeout_s:
                raise TimeoutError(
                    f"not still within {timeout_s:g} s (std {np.round(std * 1e3, 2).tolist()} mg)"
                )
            print(f"  waiting for stillness (std {np.round(std * 1e3, 2).tolist()} mg) ...", flush=True)


def _tumble(cfg: Any, args: argparse.Namespace) -> int:
    from gatewayd.calibration import store
    from gatewayd.calibration.fixture import pose_rotation
    from gatewayd.calibration.stage import identity_of
    from gatewayd.calibration.tumble import DESCRIPTIONS, Tumble, TumbleError, canonical
    from gatewayd.calibration.windows import accel_noise_sigma_g
    from gatewayd.cli import EXIT_FAILURE, EXIT_OK, EXIT_USAGE

    script_text = None
    if args.script:  # read first: a bad script file is bad input (exit 2) before the sensor is opened
        try:
            script_text = sys.stdin.read() if args.script == "-" else Path(args.script).read_text(
                encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
            print(f"calibrate tumble: --script {args.script}: cannot read: {why}", file=sys.stderr)
            return EXIT_USAGE
    sensor = _Sensor(cfg)
    info = sensor.info
    axes = info.accel_axes
    session_path = Path(cfg.gateway.state_dir) / SESSION_FILE
    n = max(1, round(args.dwell * info.odr_hz))
    noise = accel_noise_sigma_g(info.chip, info.bandwidth_hz) / math.sqrt(n)
    tb = Tumble(axes, noise_g=noise)
    if (args.position or args.script) and session_path.exists() and not args.restart:
        tb = Tumble.from_dict(json.loads(session_path.read_text()), noise_g=noise)
    interactive = not args.position and not args.script
    if args.position:
        names = [args.position]
    elif args.script:
        text = script_text or ""
        names = [ln.split("#")[0].strip() for ln in text.splitlines() if ln.split("#")[0].strip()]
    else:
        names = tb.required
    try:
        names = [canonical(x, axes) for x in names]
    except TumbleError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    print(
        f"{axes}-axis tumble on {info.chip} at 0x{info.address:02X} ({sensor.name}): "
        f"{len(tb.required)} positions, {args.dwell:g} s each"
    )
    failed = False
    for i, name in enumerate(names, 1):
        print(f"[{i}/{len(names)}] position {name}: {DESCRIPTIONS[name]}")
        if sensor.fixture is not None:
            sensor.fixture.move_to(sensor.clock.now(), pose_rotation(args.emulate_pose or name, axes), 1.0)
            sensor.wait(1.5)
        elif interactive:
            input("  place the sensor and press Enter ")
        try:
            mean, std, count, temp = sensor.still_mean(args.dwell, args.timeout)
            tb.record(name, mean, std, count, temp)
        except (TumbleError, TimeoutError) as exc:
            print(f"  REFUSED: {exc}")
            failed = True
            if not interactive:
                break
            continue
        print(
            f"  recorded: {np.round(mean[:axes], 5).tolist()} g over {count} samples "
            f"({len(tb.steps)}/{len(tb.required)} done)"
        )
    sensor.driver.close()
    if tb.missing:
        session_path.parent.mkdir(parents=True, exist_ok=True)
        session_path.write_text(json.dumps(tb.to_dict()))
        print(f"positions still to do: {', '.join(tb.missing)} (session kept in {session_path})")
        return EXIT_FAILURE if failed else EXIT_OK
    fit, residuals = tb.fit()
    print("residuals (mg): " + ", ".join(f"{k} {v:.3f}" for k, v in residuals.items()))
    print(f"quality {fit.quality}" + (f" ({fit.reason})" if fit.reason else ""))
    session_path.unlink(missing_ok=True)
    if not fit.usable:
        print("not stored: quality below OK")
        return EXIT_FAILURE
    from gatewayd.calibration.params import mat33, vec3
    from gatewayd.calibration.store import AccelCalibration, CalibrationRecord

    rec = CalibrationRecord(
        identity_of(info),
        f"tumble{len(tb.required)}",
        fit.quality,
        fit.residual_mg,
        accel=AccelCalibration(
            bias_g=vec3(fit.bias_g),
            matrix=mat33(fit.matrix),
            reference_temp_c=fit.temperature_c if math.isfinite(fit.temperature_c) else 25.0,
        ),
        notes={"residuals_mg": residuals},
    )
    path = store.save(cfg.gateway.state_dir, rec)
    print(f"stored {path}: bias {np.round(fit.bias_g * 1e3, 3).tolist()} mg")
    return EXIT_OK


def _temperature(cfg: Any, args: argparse.Namespace) -> int:
    """One step of the factory temperature run (see the module docstring)."""
    from gatewayd.calibration import store
    from gatewayd.calibration.fixture import pose_rotation
    from gatewayd.calibration.params import vec3
    from gatewayd.calibration.stage import identity_of
    from gatewayd.calibration.store import CalibrationRecord
    from gatewayd.calibration.temperature import TemperatureCalibration
    from gatewayd.calibration.tumble import TumbleError, canonical
    from gatewayd.cli import EXIT_FAILURE, EXIT_OK, EXIT_USAGE

    state = Path(cfg.gateway.state_dir)
    session = state / TEMPERATURE_SESSION_FILE
    if args.restart:
        session.unlink(missing_ok=True)
        print("temperature points forgotten")
        return EXIT_OK
    points: list[dict[str, Any]] = json.loads(session.read_text()) if session.exists() else []
    if args.point:
        if args.emulate_temperature is not None and cfg.sensor.bus.kind != "emulator":
            print("--emulate-temperature needs sensor.bus.kind = \"emulator\"", file=sys.stderr)
            return EXIT_USAGE
        sensor = _Sensor(cfg, args.emulate_temperature)
        axes = sensor.info.accel_axes
        pose = args.pose
        if pose != "fixed":
            try:
                pose = canonical(pose, axes)
            except TumbleError as exc:
                print(str(exc), file=sys.stderr)
                return EXIT_USAGE
            if sensor.fixture is not None:
                sensor.fixture.move_to(sensor.clock.now(), pose_rotation(pose, axes), 1.0)
                sensor.wait(1.5)
        try:
            mean, _, count, temp = sensor.still_mean(args.dwell, args.timeout)
        except TimeoutError as exc:
            print(f"REFUSED: {exc}")
            return EXIT_FAILURE
        finally:
            sensor.driver.close()
        if not math.isfinite(temp):
            print("REFUSED: the sensor gave no temperature reading", file=sys.stderr)
            return EXIT_FAILURE
        points.append({"temperature_c": temp, "accel_g": [float(v) for v in mean], "pose": pose})
        state.mkdir(parents=True, exist_ok=True)
        session.write_text(json.dumps(points))
        shown = np.round(mean[:axes] * 1e3, 3).tolist()
        print(f"point {len(points)}: {temp:.2f} degC, pose {pose}: {shown} mg over {count} samples")
        temps = sorted(p["temperature_c"] for p in points)
        print(f"{len(points)} points over {temps[-1] - temps[0]:.1f} degC (session {session})")
        return EXIT_OK
    # --fit
    rec = store.load(state)
    ref = rec.accel.reference_temp_c if rec is not None else 25.0
    tc = TemperatureCalibration(reference_temp_c=ref)
    for p in points:
        tc.add(p["temperature_c"], np.asarray([np.nan if v is None else v for v in p["accel_g"]]), p["pose"])
    try:
        report = tc.report()
    except ValueError as exc:
        print(f"cannot fit: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    kb, ks = report.bias_tempco_g_per_c, report.sensitivity_tempco_per_c
    how = "AN5551 2-point (eq. 11)" if len(points) == 2 else f"{len(points)}-point least-squares line"
    print(f"{how}, about {ref:g} degC:")
    print(f"  bias slope: {np.round(kb * 1e3, 5).tolist()} mg/degC")
    print(f"  sensitivity slope: {np.round(ks * 1e6, 3).tolist()} ppm/degC")
    print("  fitted per axis: " + ", ".join(f"{n} {f}" for n, f in zip("xyz", report.fitted, strict=True)
                                            if f != "no axis"))
    for note in report.notes:
        print(f"  {note}")
    if not report.complete:
        print("  for offset and sensitivity drift on every axis: `calibrate temperature --restart`, then at "
              "each temperature one --point per pose (2-axis: --pose 0 and --pose 90; 3-axis: --pose "
              "x_up, y_up and z_up), then --fit")
    if rec is None:
        sensor = _Sensor(cfg)
        sensor.driver.close()
        rec = CalibrationRecord(identity_of(sensor.info), "none", "UNKNOWN")
    accel = dataclasses.replace(rec.accel, bias_tempco_g_per_c=vec3(kb), sensitivity_tempco_per_c=vec3(ks))
    notes = {**rec.notes, "temperature": {"points": len(points), "span_c": tc.span_c(), "method": how,
                                          "fitted": list(report.fitted), "notes": list(report.notes)}}
    rec = dataclasses.replace(rec, accel=accel, notes=notes, created="")
    try:
        store.check(rec)
    except store.StoreError as exc:
        print(f"not stored: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    path = store.save(state, rec)
    session.unlink(missing_ok=True)
    print(f"stored {path}")
    return EXIT_OK
