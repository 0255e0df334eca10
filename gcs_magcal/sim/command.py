"""``gcs-magcal sim``: run the simulated vehicle until Ctrl-C.

    gcs-magcal sim --autopilot px4 --listen tcp:127.0.0.1:5760 --out udp:127.0.0.1:14550 \\
                   --serial --truth truth.json --motion tumble --speed 4 --params px4.json

With no endpoint given it listens on tcp:127.0.0.1:5760, like SITL.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from gcs_magcal.errors import ExitCode, InputError, LinkError
from gcs_magcal.sim.motion import MOTIONS

DEFAULT_LISTEN = "tcp:127.0.0.1:5760"


class SimConfigError(InputError):
    """A ``gcs-magcal sim`` option that cannot be used."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--firmware-version", metavar="VERSION", default=None,
                        help="firmware generation: ArduPilot 3.2, 3.6, 4.x; PX4 1.10, 1.14, 1.16 (default: newest)")
    parser.add_argument("--listen", action="append", default=[], metavar="tcp:HOST:PORT|udp:HOST:PORT",
                        help=f"accept ground stations here (repeatable; default {DEFAULT_LISTEN})")
    parser.add_argument("--out", action="append", default=[], metavar="udp:HOST:PORT",
                        help="send to a ground station's UDP port (repeatable)")
    parser.add_argument("--serial", action="store_true", help="open a pseudo-terminal and print its device path")
    parser.add_argument("--truth", type=Path, metavar="FILE.json",
                        help="load the vehicle's true compass errors from FILE, or write them there if it is missing")
    parser.add_argument("--motion", choices=MOTIONS, default="still")
    parser.add_argument("--speed", type=float, default=1.0, help="sim-time multiplier (4 = four times real time)")
    parser.add_argument("--params", type=Path, metavar="FILE", help="persist parameters here across restarts")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generated truth and the noise")
    parser.add_argument("--silent-slot", action="store_true",
                        help="list one more calibration slot whose device never streams (as PX4 SIH's CAL_MAG1)")
    parser.add_argument("--mag-noise-mg", type=float, default=None, metavar="MG",
                        help="sensor noise σ of every compass, mG (default: each chip's own, 1.5-4.5 mG)")
    parser.add_argument("--lat", type=float, default=47.397742, help="latitude, degrees")
    parser.add_argument("--lon", type=float, default=8.545594, help="longitude, degrees")
    parser.add_argument("--alt", type=float, default=488.0, help="altitude, m")
    faults = parser.add_argument_group("faults on the wire")
    faults.add_argument("--loss", type=float, default=0.0, help="probability a frame is lost")
    faults.add_argument("--duplicate", type=float, default=0.0, help="probability a frame is sent twice")
    faults.add_argument("--reorder", type=float, default=0.0, help="probability a frame is held behind the next")
    faults.add_argument("--delay", type=float, default=0.0, metavar="SECONDS", help="latency added to every frame")
    faults.add_argument("--lose-param-echo", type=float, default=0.0, help="probability a PARAM_SET echo is lost")
    faults.add_argument("--refuse-param", action="append", default=[], metavar="NAME",
                        help="refuse PARAM_SET of NAME (repeatable)")
    parser.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                        help="stop after this many sim seconds (default: run until Ctrl-C)")


def _endpoint(url: str, allowed: tuple[str, ...]) -> tuple[str, str, int]:
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in allowed or not host or not port.isdigit():
        raise SimConfigError(f"cannot use endpoint {url!r}", hint=f"write it as {allowed[0]}:127.0.0.1:5760")
    return scheme, host, int(port)


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.sim import FaultConfig, SimVehicle
    from gcs_magcal.sim.truth import dump_truth, generate_truth

    try:
        faults = FaultConfig(loss=args.loss, duplicate=args.duplicate, reorder=args.reorder, delay_s=args.delay,
                             lose_param_echo=args.lose_param_echo, refuse_params=frozenset(args.refuse_param))
    except ValueError as err:
        raise SimConfigError(str(err), hint="probabilities are 0..1, delays ≥ 0") from None
    if not args.speed > 0:
        raise SimConfigError(f"--speed must be positive, not {args.speed}")
    listens = [_endpoint(u, ("tcp", "udp")) for u in args.listen]
    outs = [_endpoint(u, ("udp",)) for u in args.out]
    if not (listens or outs or args.serial):
        listens = [_endpoint(DEFAULT_LISTEN, ("tcp",))]
    truth = None
    if args.truth is not None and args.truth.exists():
        truth = args.truth
    try:
        if truth is None:
            generated = generate_truth(args.autopilot, args.seed, lat_deg=args.lat, lon_deg=args.lon, alt_m=args.alt,
                                       motor_interference=args.motion == "flight")
            if args.truth is not None:
                dump_truth(generated, args.truth)
                print(f"truth written to {args.truth}")
            truth = generated
        vehicle = SimVehicle(args.autopilot, seed=args.seed, truth=truth, motion=args.motion, speed=args.speed,
                             param_file=args.params, faults=faults, mag_noise_mg=args.mag_noise_mg,
                             firmware_version=args.firmware_version, silent_slot=args.silent_slot)
    except (ValueError, KeyError, OSError) as err:
        raise SimConfigError(f"cannot set up the simulated vehicle: {err}",
                             hint="check --truth and --params are files written by this tool") from None
    try:
        for scheme, host, port in listens:
            if scheme == "tcp":
                print(f"listening on tcp:{host}:{vehicle.listen_tcp(host, port)}")
            else:
                print(f"listening on udp:{host}:{vehicle.listen_udp(host, port)}")
        for _, host, port in outs:
            vehicle.add_udp_out(host, port)
            print(f"sending to udp:{host}:{port}")
        if args.serial:
            print(f"serial port {vehicle.open_pty()}")
    except OSError as err:
        vehicle.stop()
        raise LinkError(f"cannot open the simulator's endpoint: {err}",
                        hint="pick another port, or stop what is using it") from None
    print(f"simulated {args.autopilot} {vehicle.personality.version} vehicle running (sysid 1); Ctrl-C to stop",
          flush=True)
    vehicle.start()
    try:
        while args.duration is None or vehicle.sim_time_s < args.duration:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.stop()
    return int(ExitCode.OK)
