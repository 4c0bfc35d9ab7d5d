"""``sinusim serve``: the rig, the REST/WS API, the dashboard and the 3-D scene (uvicorn, one worker)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from sinusim.cli.commands import CliError
from sinusim.controller.params import CONTROLLER_NAMES
from sinusim.devices.factory import FORCE_SENSOR_FORMS, HAPTIC_DEVICE_FORMS, parse_force_sensor_spec, parse_haptic_spec

log = logging.getLogger("sinusim.serve")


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
                        public_url=args.public_url, exit_on_startup_error=True)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log.info("dashboard http://%s:%d/  API docs http://%s:%d/docs  telemetry ws://%s:%d/ws/telemetry",
             args.host, args.port, args.host, args.port, args.host, args.port)
    if settings.viser_port is not None:
        log.info("3-D scene http://%s:%d/", args.host, settings.viser_port)
    uvicorn.run(create_web_app(settings), host=args.host, port=args.port, workers=1, log_level="info",
                ws_ping_interval=20.0)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "serve",
        help="run the rig with the web API, dashboard and telemetry",
        description="Run the control loop on a device and serve the REST/WebSocket API (docs/API.md).",
    )
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    parser.add_argument("--viser-port", type=int, default=8080, help="3-D scene port; 0 = no scene (default 8080)")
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
