"""``sinusim serve``: the rig, the REST/WS API, the dashboard and the 3-D scene (uvicorn, one worker)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from sinusim.cli.commands import CliError
from sinusim.controller.params import CONTROLLER_NAMES
from sinusim.devices.factory import FORCE_SENSOR_FORMS, HAPTIC_DEVICE_FORMS, parse_force_sensor_spec, parse_haptic_spec

log = logging.getLogger("sinusim.serve")


def _port(text: str) -> int:
    """An argparse type: a TCP port 0-65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (0-65535)") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port number: use 0-65535")
    return port


def run(args: argparse.Namespace) -> int:
    try:
        parse_haptic_spec(args.device)
        parse_force_sensor_spec(args.force_sensor)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    if args.device != "sim" and args.force_sensor == "sim":
        raise CliError("--force-sensor sim needs --device sim (the simulated sensor measures the simulated hand)")
    # Imported here: `sinusim --help` and the other commands stay fast.
    import uvicorn

    from sinusim.server.app import Settings
    from sinusim.server.storage.engine import parse_store_url
    from sinusim.web.app import create_web_app

    if args.store is not None:
        try:
            parse_store_url(args.store)
        except ValueError as exc:
            raise CliError(str(exc)) from exc
    if args.station is not None and not 1 <= len(args.station) <= 100:
        raise CliError(f"--station must be 1-100 characters, got {args.station!r}")

    settings = Settings(host=args.host, port=args.port, viser_port=None if args.viser_port == 0 else args.viser_port,
                        device=args.device, force_sensor=args.force_sensor, rate=args.rate,
                        controller=args.controller, data_dir=args.data_dir, store=args.store, station=args.station,
                        public_url=args.public_url, exit_on_startup_error=True,
                        allowed_hosts=tuple(args.allowed_host), allowed_origins=tuple(args.allowed_origin))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log.info("dashboard http://%s:%d/  API docs http://%s:%d/docs  telemetry ws://%s:%d/ws/telemetry",
             args.host, args.port, args.host, args.port, args.host, args.port)
    uvicorn.run(create_web_app(settings), host=args.host, port=args.port, workers=1, log_level="info",
                ws_ping_interval=20.0, ws_per_message_deflate=False)  # frames are small; deflate per client is not
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "serve",
        help="run the rig with the web API, dashboard and telemetry",
        description="Run the control loop on a device and serve the REST/WebSocket API (docs/API.md).",
    )
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=_port, default=8000, help="HTTP port (default 8000)")
    parser.add_argument("--viser-port", type=_port, default=8080, help="3-D scene port; 0 = no scene (default 8080)")
    parser.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                        help="also serve requests for this host name (besides localhost and IP addresses); repeatable")
    parser.add_argument("--allowed-origin", action="append", default=[], metavar="URL",
                        help="also accept changes from pages of this origin (scheme://host:port); repeatable")
    parser.add_argument("--device", default="sim", help=f"haptic device: {HAPTIC_DEVICE_FORMS} (default sim)")
    parser.add_argument("--force-sensor", default="sim", help=f"force sensor: {FORCE_SENSOR_FORMS} (default sim)")
    parser.add_argument("--rate", type=int, choices=(200, 1000), default=200, help="control rate [Hz] (default 200)")
    parser.add_argument("--controller", choices=CONTROLLER_NAMES, default=None,
                        help="controller at start (default: the parameters' default, qmm-du-rt)")
    parser.add_argument("--data-dir", type=Path, default=Path("data"), help="trials database, token (default ./data)")
    parser.add_argument("--store", default=None, metavar="URL",
                        help="store: sqlite:///PATH or postgresql://USER:PASSWORD@HOST:PORT/DB "
                             "(default sqlite:///DATA_DIR/sinusim.db); migrated at start")
    parser.add_argument("--station", default=None, metavar="NAME",
                        help="this station's name in the store (default: the host name)")
    parser.add_argument("--public-url", default=None, metavar="URL",
                        help="the dashboard URL other stations link to (default http://HOST:PORT/)")
    parser.set_defaults(func=run)
