"""A fleet's Zenoh router from a JSON5 config file (TLS, user/password, ACL as Zenoh documents them).

    python -m fleetloc.tools.secure_router --config deploy/secure/router.json5 \\
        --set CERT_DIR=/etc/fleetloc/certs --set PORT=7447 --set FLEET=demo
    python -m fleetloc.tools.secure_router --config TEMPLATE --set ... --render OUT.json5
    python -m fleetloc.tools.secure_router --print-acl --fleet demo --robots A,B,C [--bind-certs]

There is no `zenohd` binary here: a Python session opened with `mode: "router"` routes, terminates
TLS, checks user/password and applies the ACL. The process prints one line starting with
`fleetloc secure router ready` once it listens, then runs until SIGINT or SIGTERM and closes the
session. `--set NAME=VALUE` fills `${NAME}` placeholders (see fleetloc.transports.zenoh_config);
`--render OUT` writes the filled config for tools that take a config file untouched (e.g.
`fleetloc serve --zenoh-config`) and exits; `--print-acl` prints the `access_control` section for
any list of robots (paste it into the router config). See deploy/secure/README.md.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from fleetloc.factors.errors import FleetlocError
from fleetloc.transports.zenoh_config import fleet_acl, load_config, render_config
from fleetloc.tools.commands import Parser, add_command

READY_LINE = "fleetloc secure router ready"


def parse_sets(items: list[str]) -> dict[str, str]:
    """`["NAME=VALUE", ...]` -> `{NAME: VALUE}`; an item without `=` is an error naming it."""
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise FleetlocError(f"--set {item!r}: expected NAME=VALUE")
        values[name] = value
    return values


def run_router(config: zenoh.Config, stop: threading.Event) -> None:
    """Open `config` as a router session, print the ready line, block until `stop` is set, close."""
    mode = json.loads(config.get_json("mode"))
    if mode is None:
        config.insert_json5("mode", '"router"')
    elif mode != "router":
        raise FleetlocError(f"the config's mode is {mode!r}; a router config needs mode: \"router\"")
    session = zenoh.open(config)
    try:
        endpoints = json.loads(config.get_json("listen/endpoints"))
        print(f"{READY_LINE}: zid={session.info.zid()} listen={json.dumps(endpoints)}", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()


def plain_router_config(listen: str, connect: tuple[str, ...] = ()) -> dict:
    """A router config without TLS, users or ACL (loopback tests and benches, a closed site network):
    listening on `listen`, joined to the routers at `connect` (a mesh), multicast scouting off."""
    return {"mode": "router", "listen": {"endpoints": [listen]}, "connect": {"endpoints": list(connect)},
            "scouting": {"multicast": {"enabled": False}}}


def start_router(config: Path, out: Path, timeout_s: float = 60.0) -> subprocess.Popen:
    """`python -m fleetloc.tools.secure_router --config CONFIG` as a process (its output in `out`),
    returned once it printed its ready line; FleetlocError if it exits or stays silent `timeout_s` [s]."""
    proc = subprocess.Popen([sys.executable, "-m", "fleetloc.tools.secure_router", "--config", str(config)],
                            stdout=open(out, "wb"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout_s
    while READY_LINE not in out.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise FleetlocError(f"the router {config} did not start: see {out}")
        time.sleep(0.05)
    return proc


def run(args: argparse.Namespace) -> int:
    try:
        if args.print_acl:
            if not args.fleet or not args.robots:
                raise FleetlocError("--print-acl needs --fleet and --robots")
            robots = [r for r in args.robots.split(",") if r]
            print(json.dumps({"access_control": fleet_acl(args.fleet, robots, args.server_user,
                                                                    args.bind_certs)}, indent=2))
            return 0
        if not args.config:
            raise FleetlocError("--config FILE is required")
        values = parse_sets(args.set)
        if args.render:
            render_config(args.config, values, args.render)
            return 0
        config = load_config(args.config, values)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        run_router(config, stop)
        return 0
    except FleetlocError as exc:
        print(f"secure_router: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"secure_router: zenoh could not open the router: {exc}", file=sys.stderr)
        return 1


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or Parser(prog="python -m fleetloc.tools.secure_router", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="Zenoh JSON5 router config (e.g. deploy/secure/router.json5)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="fill the ${NAME} placeholder of the config (repeatable)")
    p.add_argument("--render", metavar="OUT", help="write the filled config to OUT and exit (no router)")
    p.add_argument("--print-acl", action="store_true", help="print the access_control section and exit")
    p.add_argument("--fleet", help="fleet id for --print-acl")
    p.add_argument("--robots", help="comma-separated robot ids (= their Zenoh user names) for --print-acl")
    p.add_argument("--server-user", default="server", help="Zenoh user name of the fleetloc server (--print-acl)")
    p.add_argument("--bind-certs", action="store_true",
                   help="--print-acl for mTLS: each subject also needs a client certificate whose CN is the user name")
    return p


def register(subparsers) -> None:
    add_command(subparsers, "secure-router", "run the fleet's Zenoh router from a JSON5 config (TLS, "
                "user/password, ACL)", __doc__, build_parser, run)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
