"""The ``rig`` command line: emulate, capture, status, home, estop, verify.

User errors (a bad configuration, a session folder that does not fit) print one line
``rig <command>: error: ...`` and exit with status 2; device failures exit with status 1.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time

from torchsss._cli_errors import report_error

from .errors import ConfigError, DeviceError, EmergencyStop, RigError, RigValueError

#: Signals that stop the program like Ctrl-C: the laser is switched off, then it exits (130).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, SIGHUP or SIGQUIT, turned into an exception so every ``finally`` (laser off)
    runs."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def _parse_faults(spec: str) -> dict:
    from .emulators import FAULT_KINDS

    rates = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        kind, sep, rate = item.partition("=")
        if not sep:
            raise RigValueError(f"--faults must read kind=rate[,kind=rate...]; got {item!r}")
        if kind not in FAULT_KINDS:
            raise RigValueError(f"--faults: kind must be one of {', '.join(FAULT_KINDS)}; "
                                f"got {kind!r}")
        try:
            rates[kind] = float(rate)
        except ValueError:
            msg = f"--faults: rate of {kind} must be a number; got {rate!r}"
            raise RigValueError(msg) from None
        if not 0.0 <= rates[kind] <= 1.0:
            raise RigValueError(f"--faults: rate of {kind} must be in [0, 1]; got {rate}")
    return rates


EXAMPLE_PLAN = """
# A small example: 2 angles x (3 dark frames + 3 wavelengths x 2 points x 3 exposures) = 42
# frames, up to 52 MB at 640x480 (about 15 MB with zip). `rig capture --dry-run` prints the count,
# duration and size of any plan. To scale it up, raise angle_count (e.g. 36) and the grids' counts
# (e.g. grid_x = [512, 3584, 8] and grid_y = [512, 3584, 8], 64 points): frames = angles x
# (darks + wavelengths x points x exposures), so 36 x (3 + 3 x 64 x 3) = 20,844 frames (25 GB).
[plan]
angle_count = 2
wavelengths_nm = [635, 532, 476]
grid_x = [1024, 3072, 2]
grid_y = [2048, 2048, 1]
exposures_ms = [1.0, 8.0, 64.0]
power_mw = 5.0
dark_frames = true

[session]
compression = "zip"
fsync = true
min_free_mb = 256
"""


def cmd_emulate(args) -> int:
    from .emulators import EmulatorSet

    emu = EmulatorSet(args.dir, rates=_parse_faults(args.faults), seed=args.seed,
                      steps_per_rev=args.steps_per_rev, speed_deg_s=args.speed_deg_s,
                      watchdog_ms=args.watchdog_ms)
    with emu:
        print(f"projector: {emu.projector.port} -> {emu.projector.pts}")
        print(f"turntable: {emu.turntable.port} -> {emu.turntable.pts}")
        print(f"scene:     {emu.scene.path}")
        if args.write_config:
            from torchsss.io.files import write_text

            write_text(args.write_config, emu.config_text() + EXAMPLE_PLAN)
            print(f"config:    {args.write_config}")
        print("emulating; Ctrl-C to stop", flush=True)
        t_end = time.monotonic() + args.seconds if args.seconds else None
        try:
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        trips = emu.projector.watchdog_trips
        faults = dict(emu.projector.faults.applied + emu.turntable.faults.applied)
        print(f"stopped; watchdog trips {trips}, faults injected {faults}")
    return 0


def cmd_capture(args) -> int:
    from .config import load_config
    from .plan import Plan
    from .session import Session

    cfg = load_config(args.config)
    if args.dry_run:
        plan = Plan(cfg.plan)
        print(plan.describe(cfg.camera, cfg.turntable))
        n = len(plan)
        show = list(range(min(n, 4))) + ([n - 1] if n > 4 else [])
        for i in show:
            s = plan.spec(i)
            print(f"  frame {s.index}: {s.kind} angle {s.angle_deg:g} deg, "
                  + (f"{s.wavelength_nm} nm at ({s.x}, {s.y}), " if s.kind == "light" else "")
                  + f"exposure {s.exposure_ms:g} ms")
        return 0
    if args.out is None:
        raise RigValueError("--out SESSION is needed (except with --dry-run)")
    if args.no_read and not args.resume:
        raise RigValueError("--no-read applies to --resume only")
    session = Session(args.out, cfg, resume=args.resume, progress=not args.no_progress,
                      read_back=not args.no_read)
    summary = session.run()
    recovered = summary["resent"] + summary["faults"]
    print(f"rig capture: {summary['captured']} frames captured "
          f"({summary['done_before']} were already done"
          + (f", {summary['retaken']} retaken" if summary["retaken"] else "")
          + f") in {summary['elapsed_s']:.1f} s, {summary['fps']:.1f} fps; {recovered} faults "
          f"recovered ({summary['resent']} by resending a command, {summary['faults']} by "
          f"reconnecting; each in events.jsonl), {summary['pauses']} pauses")
    return 0


def _devices(args, *, turntable: bool = True):
    from .config import load_config
    from .projector import LaserProjector
    from .turntable import Turntable

    cfg = load_config(args.config)
    p, t = cfg.projector, cfg.turntable
    try:
        proj = LaserProjector.open_serial(p.port, p.baudrate, timeout_s=p.timeout_s,
                                          retries=p.retries, watchdog_ms=p.watchdog_ms)
        tt = None
        if turntable:
            tt = Turntable.open_serial(t.port, t.baudrate, steps_per_rev=t.steps_per_rev,
                                       timeout_s=t.timeout_s, retries=t.retries,
                                       poll_interval_s=t.poll_interval_s,
                                       move_timeout_s=t.move_timeout_s)
    except OSError as exc:
        raise DeviceError(str(exc)) from None
    return proj, tt


def cmd_status(args) -> int:
    proj, tt = _devices(args)
    try:  # read-only: VER, STATUS, VER, SPR?, POS? (no laser-off on exit; the watchdog guards it)
        ver = proj.identify()  # a latched watchdog warning stays visible
        st = proj.status()
        tver = tt.connect()
        device_spr = tt.device_steps_per_rev()
        steps, busy = tt.position_steps()
        out = {"projector": {"version": ver, **st.__dict__},
               "turntable": {"version": tver, "steps": steps,
                             "angle_deg": tt.steps_to_deg(steps), "busy": busy,
                             "homed": bool(tt.homed), "steps_per_rev": tt.steps_per_rev,
                             "device_steps_per_rev": device_spr}}
    finally:
        proj.close(make_safe=False)
        tt.close()
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        print()
    else:
        p, t = out["projector"], out["turntable"]
        print(f"projector  {p['version']}: laser {'ON' if p['emitting'] else 'off'}, "
              f"{p['wavelength_nm']} nm, {p['power_mw']:.2f} mW, shutter "
              f"{'open' if p['shutter_open'] else 'closed'}, galvo ({p['x']}, {p['y']}), "
              f"watchdog {p['watchdog_ms']} ms, e-stop {'LATCHED' if p['estop'] else 'clear'}, "
              f"warning {p['warn']}")
        spr, dev = t["steps_per_rev"], t["device_steps_per_rev"]
        print(f"turntable  {t['version']}: {t['angle_deg']:.3f} deg ({t['steps']} of "
              f"{spr} steps), {'busy' if t['busy'] else 'idle'}, "
              f"{'homed' if t['homed'] else 'NOT homed'}"
              + ("" if dev in (None, spr) else f"; MISMATCH: the device reports {dev} steps per "
                 f"revolution, rig.toml says {spr} (angles above are wrong; rig capture refuses)")
              + ("; steps per revolution not reported by the device" if dev is None else ""))
    return 0


def cmd_home(args) -> int:
    proj, tt = _devices(args)
    with proj, tt:
        proj.connect()  # laser off, shutter closed while the table turns
        tt.connect()
        tt.home()
        print(f"turntable homed: {tt.position_deg():.3f} deg")
    return 0


def _stop_capture(port: str, wait_s: float = 10.0) -> bool | None:
    """If a capture holds ``port``, signal it to send ESTOP and stop; wait until it let go.
    Returns None (no capture), True (it stopped) or False (it did not within ``wait_s``)."""
    from ._runfile import find_capture

    info = find_capture(port)
    if info is None:
        return None
    pid = info["pid"]
    try:
        os.kill(pid, signal.SIGUSR1)
    except ProcessLookupError:
        return True
    print(f"rig estop: signalled the running capture (pid {pid}) to send ESTOP", flush=True)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if find_capture(port) is None:
            return True
        time.sleep(0.02)
    return False


def cmd_estop(args) -> int:
    from ._runfile import find_capture
    from .config import load_config

    port = load_config(args.config).projector.port
    info = find_capture(port)
    if args.reset and info is not None:
        raise RigError(f"a capture (pid {info['pid']}) is running on {port}; stop it first "
                       "(rig estop)")
    if not args.reset and _stop_capture(port) is False:
        print(f"rig estop: error: the capture holding {port} did not stop within 10 s; the laser "
              "state is unknown: use the hardware emergency stop", file=sys.stderr)
        return 1
    try:
        proj, _ = _devices(args, turntable=False)  # the port is free now: send ESTOP (again)
    except DeviceError as exc:
        raise DeviceError(f"{exc} (held by a program that is not a rig capture? use the "
                          "hardware emergency stop)") from None
    with proj:
        if args.reset:
            proj.client.resync()
            proj.reset_estop()
            proj.connect()
            print("emergency stop cleared; laser off, shutter closed")
        else:
            proj.emergency_stop()
            if not proj.status().estop:
                raise DeviceError("ESTOP was acknowledged but the status shows no latch",
                                  device="projector")
            print("EMERGENCY STOP: laser off, shutter closed, latched (clear: rig estop --reset)")
    return 0


def cmd_verify(args) -> int:
    from .session import verify_session

    rep = verify_session(args.session, read_frames=not args.no_read)
    if args.json:
        json.dump(rep, sys.stdout, indent=2)
        print()
    else:
        print(f"{args.session}: {rep['frames']} planned, {rep['manifest_lines']} in the manifest, "
              f"{rep['missing']} missing, {rep['duplicated']} duplicated, "
              f"{len(rep['bad_files'])} bad files" + ("" if args.no_read else " (all read back)"))
        for b in rep["bad_files"][:20]:
            print(f"  bad: {b}")
    return 0 if rep["ok"] else 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rig", description="Drive the acquisition rig (laser "
                                 "projector, turntable, HDR camera) and record capture sessions.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("emulate", help="run emulated devices on pseudo-terminals")
    p.add_argument("--dir", default="rig-emulators", help="folder for the port links and scene")
    p.add_argument("--faults", default="", help="random faults, e.g. garble=0.01,late=0.005 "
                   "(lose, drop_bytes, garble, late, refuse, silent, disconnect)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps-per-rev", type=int, default=36000)
    p.add_argument("--speed-deg-s", type=float, default=90.0)
    p.add_argument("--watchdog-ms", type=int, default=5000, help="power-up watchdog")
    p.add_argument("--write-config", metavar="PATH", help="write a ready rig.toml for these ports")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: never)")
    p.set_defaults(func=cmd_emulate)

    p = sub.add_parser("capture", help="run (or resume) a capture session")
    p.add_argument("--config", required=True, help="rig.toml")
    p.add_argument("--out", help="session folder")
    p.add_argument("--dry-run", action="store_true", help="print the plan, frame count, duration")
    p.add_argument("--resume", action="store_true", help="continue an existing session; frames "
                   "whose file is missing or fails its checksum are taken again")
    p.add_argument("--no-read", action="store_true", help="with --resume: check only that each "
                   "finished frame's file exists (do not read every frame back)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_capture)

    for name, fn, text in (("status", cmd_status, "print the projector's and turntable's state"),
                           ("home", cmd_home, "home the turntable (laser off)")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--config", required=True)
        if name == "status":
            p.add_argument("--json", action="store_true")
        p.set_defaults(func=fn)

    p = sub.add_parser("estop", help="emergency stop (or clear it with --reset)")
    p.add_argument("--config", required=True)
    p.add_argument("--reset", action="store_true")
    p.set_defaults(func=cmd_estop)

    p = sub.add_parser("verify", help="check a session: manifest complete, every EXR reads back")
    p.add_argument("session")
    p.add_argument("--no-read", action="store_true", help="check the manifest only")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_verify)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help(sys.stderr)
        return 2
    old = {sig: signal.signal(sig, _on_sigterm) for sig in STOP_SIGNALS}
    try:
        return int(args.func(args) or 0)
    except (ConfigError, RigValueError, FileNotFoundError) as exc:
        return report_error("rig", args.command, exc, code=2)
    except DeviceError as exc:
        return report_error("rig", args.command, exc, label="device error", code=1)
    except RigError as exc:
        return report_error("rig", args.command, exc, code=2)
    except OSError as exc:
        return report_error("rig", args.command, exc, code=1)
    except EmergencyStop as exc:
        print(f"\nrig {args.command}: EMERGENCY STOP from rig estop: "
              + ("ESTOP sent and acknowledged" if exc.confirmed else "ESTOP not acknowledged")
              + "; laser off. Clear with rig estop --reset, then continue with --resume",
              file=sys.stderr)
        return 130
    except KeyboardInterrupt as exc:
        # a capture says what it knows about the laser (confirmed off, or not); the other
        # commands switch it off in their own finally
        laser = getattr(exc, "laser", "laser off")
        print(f"\nrig {args.command}: stopped; {laser}"
              + ("; continue with --resume" if args.command == "capture" else ""),
              file=sys.stderr)
        return 130
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
