"""``sinusim devices``: list the Novint Falcons and serial ports this machine can see."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

from serial.tools import list_ports

from sinusim.devices.falcon import list_falcons
from sinusim.devices.falcon.errors import FalconUsbBackendError


def _collect() -> dict[str, Any]:
    usb_error = ""
    try:
        falcons = [dataclasses.asdict(info) for info in list_falcons()]
    except FalconUsbBackendError as exc:
        falcons, usb_error = [], str(exc)
    ports = [
        {"device": p.device, "description": p.description, "hwid": p.hwid}
        for p in sorted(list_ports.comports(), key=lambda p: p.device)
    ]
    return {"falcons": falcons, "usb_error": usb_error, "serial_ports": ports}


def _print_text(found: dict[str, Any]) -> None:
    print("Novint Falcons (USB 0403:cb48):")
    if found["usb_error"]:
        print(f"  cannot search USB: {found['usb_error']}")
    elif not found["falcons"]:
        print("  none found (plug one in; see docs/FALCON.md for the udev rule)")
    for f in found["falcons"]:
        line = f"  [{f['index']}] serial {f['serial'] or '?'}  bus {f['bus']} addr {f['address']}  {f['state']}"
        print(line + (f"  ({f['detail']})" if f["detail"] else ""))
    print("Serial ports:")
    if not found["serial_ports"]:
        print("  none found")
    for p in found["serial_ports"]:
        print(f"  {p['device']}  {p['description']}  [{p['hwid']}]")


def run(args: argparse.Namespace) -> int:
    found = _collect()
    if args.json:
        print(json.dumps(found, indent=2))
    else:
        _print_text(found)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "devices",
        help="list Novint Falcons and serial ports",
        description="List the Novint Falcons on USB (index, serial, whether they can be opened) and the serial ports.",
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")
    parser.set_defaults(func=run)
